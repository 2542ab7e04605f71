"""Images of a scene under the box's symmetries (mirrors, quarter turns), for the engine's
symmetry invariants.

Newton's laws, the contact law and Cundall's damping are covariant under an orthogonal
map x -> Q x: a mapped scene must evolve into the image of the original one.  Positions,
velocities and forces map as vectors (v -> Q v); angular velocities and torques as
pseudo-vectors (w -> det(Q) Q w), so a mirror in x or y changes the sign of the z torque
and a quarter turn about z keeps it.  A wall mesh maps vertex by vertex; under a mirror
each triangle's winding is reversed so that its normals stay outward.

Only signed permutations are used (a mirror across a coordinate plane, a quarter turn
about a coordinate axis): each coordinate of the image is one coordinate of the original
with its sign, exactly, so the image runs through the same floating-point operations as
the original where the engine is covariant (:mod:`tests.test_mirror_symmetry`).

:func:`transformed` builds the image of a scene's present state without contact history
(the identity gives a copy in the same state without history, so that a run and its image
start alike); :func:`reflected` is the mirror.
"""
from __future__ import annotations

import numpy as np

from .scene import Scene

#: the quarter turn about z: (x, y, z) -> (-y, x, z)
QUARTER_TURN_Z = ((1, 0, 2), (-1.0, 1.0, 1.0))


class SignedPermutation:
    """x -> Q x with (Q x)_i = sign_i x_{perm_i}: ``perm`` a permutation of (0, 1, 2),
    ``sign`` entries +-1."""

    def __init__(self, perm=(0, 1, 2), sign=(1.0, 1.0, 1.0)):
        self.perm = tuple(int(p) for p in perm)
        self.sign = np.asarray(sign, dtype=np.float64)
        if sorted(self.perm) != [0, 1, 2] or not np.all(np.abs(self.sign) == 1.0):
            raise ValueError(f"not a signed permutation: perm {perm}, sign {sign}")
        q = np.zeros((3, 3))
        q[np.arange(3), self.perm] = self.sign
        self.matrix = q
        self.det = float(round(np.linalg.det(q)))

    @classmethod
    def mirror(cls, axis: int | None) -> "SignedPermutation":
        """The reflection across the plane normal to ``axis`` (0 x, 1 y, 2 z); None: identity."""
        s = [1.0, 1.0, 1.0]
        if axis is not None:
            if axis not in (0, 1, 2):
                raise ValueError(f"mirror axis must be 0, 1 or 2, got {axis}")
            s[axis] = -1.0
        return cls((0, 1, 2), s)

    def vectors(self, v) -> np.ndarray:
        v = np.asarray(v, dtype=np.float64)
        return np.ascontiguousarray(v[..., list(self.perm)] * self.sign)

    def pseudovectors(self, w) -> np.ndarray:
        return self.vectors(w) * self.det


def _as_map(q) -> SignedPermutation:
    if isinstance(q, SignedPermutation):
        return q
    return SignedPermutation.mirror(q)


def mirror_vectors(v, axis: int | None) -> np.ndarray:
    """Vectors (positions, velocities, forces) mirrored across the plane normal to ``axis``."""
    return SignedPermutation.mirror(axis).vectors(v)


def mirror_pseudovectors(w, axis: int | None) -> np.ndarray:
    """Pseudo-vectors (angular velocities, torques) mirrored: w -> det(M) M w."""
    return SignedPermutation.mirror(axis).pseudovectors(w)


def mirror_mesh(points, triangles, axis, reverse_windings: bool = True):
    """A triangle mesh mapped (``axis``: a mirror axis, None, or a :class:`SignedPermutation`):
    vertices mapped, windings reversed under a reflection (normals stay outward) unless
    ``reverse_windings`` is False (the contact kernels do not read windings, so a mesh
    mapped without reversing them runs through the same arithmetic as the original, sign
    for sign)."""
    q = _as_map(axis)
    p = q.vectors(points)
    t = np.array(triangles, dtype=np.int64, copy=True)
    if q.det < 0 and reverse_windings:
        t = t[:, [0, 2, 1]]
    return p, t


class _Mesh:
    def __init__(self, points, triangles):
        self.points, self.triangles = points, triangles


def transformed(scene: Scene, q=None, reverse_windings: bool = True, walls: bool = True) -> Scene:
    """A new scene holding the image of ``scene``'s present state under ``q`` (a
    :class:`SignedPermutation`, a mirror axis 0/1/2, or None for the identity): spheres
    (positions, velocities, spins, radii, materials, DOF masks), walls at their present
    vertex positions (their poses and elastic offsets folded into the mesh) with their
    pivots and prescribed motions, gravity, damping, materials, the time step and the
    domain.  Contact histories are not carried: the image starts without them, as the
    identity's copy does.  ``walls=False`` maps the spheres only and keeps the walls as they
    are (for a set-up that should be symmetric itself: its result on a mapped bed is then the
    image of its result on the bed).  Scenes with grass are refused (the fibres' state is
    not mapped here)."""
    if scene.fibres is not None:
        raise ValueError("transformed(): scenes with fibres are not supported")
    q = _as_map(q)
    ident = SignedPermutation()
    out = Scene(gravity_m_s2=q.vectors(scene.gravity), damping=scene.damping, skin_fraction=scene.skin_fraction)
    for m in scene.materials:
        out.add_material(m)
    out.pair_friction_deg = dict(scene.pair_friction_deg)
    for w, name in enumerate(scene.wall_names):
        wq = q if walls else ident
        p, t = mirror_mesh(scene.wall_vertices(w), scene.wall_triangles(w), wq, reverse_windings)
        k = out.add_wall(_Mesh(p, t), int(scene.wall_mat[w]), name=name, pivot=wq.vectors(scene.wall_p[w]))
        out.set_wall_motion(k, wq.vectors(scene.wall_v[w]), wq.pseudovectors(scene.wall_w[w]))
    if scene.n_spheres:
        out.pos = q.vectors(scene.pos)
        out.vel = q.vectors(scene.vel)
        out.angvel = q.pseudovectors(scene.angvel)
        out.radius = scene.radius.copy()
        out.mat = scene.mat.copy()
        out.blocked = scene.blocked.copy()
        out.lost = np.asarray(scene.lost, dtype=bool).copy()
    if scene.domain is not None:
        lo, hi = (q.vectors(a) for a in scene.domain)
        out.domain = (np.minimum(lo, hi), np.maximum(lo, hi))
    out.time_s = scene.time_s
    if scene.dt is not None:
        out.set_time_step(scene.dt)
    return out


def reflected(scene: Scene, axis: int | None = 0, reverse_windings: bool = True, walls: bool = True) -> Scene:
    """The mirror image of ``scene`` across the plane normal to ``axis`` (None: a copy without
    contact history); see :func:`transformed`."""
    return transformed(scene, SignedPermutation.mirror(axis), reverse_windings, walls)
