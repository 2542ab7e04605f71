"""Mirror images of a scene, for the engine's mirror-symmetry invariant.

Newton's laws, the contact law and Cundall's damping are covariant under a reflection
x -> M x (M = diag(-1, 1, 1) for a mirror across the y-z plane): a mirrored scene must
evolve into the mirror image of the original one.  Positions, velocities and forces map
as vectors (v -> M v); angular velocities and torques as pseudo-vectors
(w -> det(M) M w = -M w), so the z torque of a mirror in x or y changes sign.  A wall
mesh maps vertex by vertex, with each triangle's winding reversed so that its normals
stay outward.

:func:`reflected` builds the image of a scene's present state without contact history
(and, with ``axis=None``, a copy of the scene in the same state without history, so that a
run and its mirror start alike).  What an engine that breaks the symmetry does then shows
as a mirror run that is not the image of the run: ``tests/test_mirror_symmetry.py``.
"""
from __future__ import annotations

import numpy as np

from .scene import Scene


def mirror_matrix(axis: int | None) -> np.ndarray:
    """The reflection across the plane normal to ``axis`` (0 x, 1 y, 2 z); None: identity."""
    m = np.eye(3)
    if axis is not None:
        if axis not in (0, 1, 2):
            raise ValueError(f"mirror axis must be 0, 1 or 2, got {axis}")
        m[axis, axis] = -1.0
    return m


def mirror_vectors(v, axis: int | None) -> np.ndarray:
    """Vectors (positions, velocities, forces) mirrored across the plane normal to ``axis``."""
    out = np.array(v, dtype=np.float64, copy=True)
    if axis is not None:
        out[..., axis] *= -1.0
    return out


def mirror_pseudovectors(w, axis: int | None) -> np.ndarray:
    """Pseudo-vectors (angular velocities, torques) mirrored: w -> det(M) M w."""
    out = np.array(w, dtype=np.float64, copy=True)
    if axis is not None:
        out *= -1.0
        out[..., axis] *= -1.0
    return out


def mirror_mesh(points, triangles, axis: int | None, reverse_windings: bool = True):
    """A triangle mesh mirrored: vertices mirrored, windings reversed (normals stay outward)
    unless ``reverse_windings`` is False (the contact kernels do not read windings, so a
    mesh mirrored without reversing them runs through the same arithmetic as the original,
    sign for sign)."""
    p = mirror_vectors(points, axis)
    t = np.array(triangles, dtype=np.int64, copy=True)
    if axis is not None and reverse_windings:
        t = t[:, [0, 2, 1]]
    return p, t


class _Mesh:
    def __init__(self, points, triangles):
        self.points, self.triangles = points, triangles


def reflected(scene: Scene, axis: int | None = 0, reverse_windings: bool = True, walls: bool = True) -> Scene:
    """A new scene holding the mirror image of ``scene``'s present state: spheres (positions,
    velocities, spins, radii, materials, DOF masks), walls at their present vertex positions
    (their poses and elastic offsets folded into the mesh) with their pivots and prescribed
    motions, gravity, damping, materials, the time step and the domain.  Contact histories
    are not carried: the image starts without them, as ``reflected(scene, None)`` does.
    ``walls=False`` mirrors the spheres only and keeps the walls as they are (for a set-up
    that should be mirror-symmetric itself: its result on a mirrored bed is then the mirror
    image of its result on the bed).  Scenes with grass are refused (the fibres' state is
    not mirrored here)."""
    if scene.fibres is not None:
        raise ValueError("reflected(): scenes with fibres are not supported")
    out = Scene(gravity_m_s2=mirror_vectors(scene.gravity, axis), damping=scene.damping,
                skin_fraction=scene.skin_fraction)
    for m in scene.materials:
        out.add_material(m)
    out.pair_friction_deg = dict(scene.pair_friction_deg)
    if len(scene.wall_names):
        if scene._walls_dirty:
            scene._build_walls()
        scene.place_wall_vertices()
    for w, name in enumerate(scene.wall_names):
        sl = scene.vwall == w
        tris = scene._wall_meshes[w][1]
        wax = axis if walls else None
        p, t = mirror_mesh(scene.xv[sl], tris, wax, reverse_windings)
        k = out.add_wall(_Mesh(p, t), int(scene.wall_mat[w]), name=name,
                         pivot=mirror_vectors(scene.wall_p[w], wax))
        out.set_wall_motion(k, mirror_vectors(scene.wall_v[w], wax), mirror_pseudovectors(scene.wall_w[w], wax))
    if scene.n_spheres:
        out.pos = mirror_vectors(scene.pos, axis)
        out.vel = mirror_vectors(scene.vel, axis)
        out.angvel = mirror_pseudovectors(scene.angvel, axis)
        out.radius = scene.radius.copy()
        out.mat = scene.mat.copy()
        out.blocked = scene.blocked.copy()
        out.lost = np.asarray(scene.lost, dtype=bool).copy()
    if scene.domain is not None:
        lo, hi = (np.asarray(a, dtype=np.float64) for a in scene.domain)
        lo2, hi2 = mirror_vectors(lo, axis), mirror_vectors(hi, axis)
        out.domain = (np.minimum(lo2, hi2), np.maximum(lo2, hi2))
    out.time_s = scene.time_s
    if scene.dt is not None:
        out.set_time_step(scene.dt)
    return out
