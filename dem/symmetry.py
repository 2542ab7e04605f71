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

from .contact_geometry import closest_point_triangle
from .jit import kernel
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


def transformed(scene: Scene, q=None, reverse_windings: bool = True, walls: bool = True,
                history: str = "none") -> Scene:
    """A new scene holding the image of ``scene``'s present state under ``q`` (a
    :class:`SignedPermutation`, a mirror axis 0/1/2, or None for the identity): spheres
    (positions, velocities, spins, radii, materials, DOF masks), walls at their present
    vertex positions (their poses and elastic offsets folded into the mesh) with their
    pivots and prescribed motions, gravity, damping, materials, the time step and the
    domain.  ``history``: the contact histories carried into the image, mapped (shear forces
    and contact normals as vectors, rolling moments as pseudo-vectors): ``"none"`` (the image
    starts without them, as the identity's copy does), ``"pairs"`` (the sphere pairs' only:
    a settled bed's internal shear history) or ``"all"`` (the sphere-wall contacts' too).
    ``walls=False`` maps the spheres only and keeps the walls as they are (for a set-up that
    should be symmetric itself: its result on a mapped bed is then the image of its result on
    the bed); with ``"all"`` each wall contact's history then moves onto the triangle of the
    same wall that lies under the mapped contact point (the walls' triangles do not map onto
    one another, but their surface does if the set-up is symmetric: a contact point farther
    than 1e-6 of the sphere's radius from the wall raises ValueError).  Scenes with grass
    are refused (the fibres' state is not mapped here)."""
    if history not in ("none", "pairs", "all"):
        raise ValueError(f"history must be none, pairs or all, got {history!r}")
    if scene.fibres is not None:
        raise ValueError("transformed(): scenes with fibres are not supported")
    q = _as_map(q)
    ident = SignedPermutation()
    out = Scene(gravity_m_s2=q.vectors(scene.gravity), damping=scene.damping, skin_fraction=scene.skin_fraction)
    for m in scene.materials:
        out.add_material(m)
    out.pair_friction_deg = dict(scene.pair_friction_deg)
    offsets = []
    for w, name in enumerate(scene.wall_names):
        # the body-frame mesh, pose and elastic offsets mapped (R -> Q R Q^T, t -> Q t), so that
        # the image places its vertices through the same operations as the original
        wq = q if walls else ident
        p, t = mirror_mesh(scene.wall_reference_points(w), scene.wall_triangles(w), wq, reverse_windings)
        R, tr, piv = scene.wall_pose(w)
        k = out.add_wall(_Mesh(p, t), int(scene.wall_mat[w]), name=name)
        out.wall_R[k] = wq.vectors(wq.vectors(R).T).T  # Q R Q^T: rows, then columns, mapped
        out.wall_t[k] = wq.vectors(tr)
        out.wall_p[k] = wq.vectors(piv)
        out.set_wall_motion(k, wq.vectors(scene.wall_v[w]), wq.pseudovectors(scene.wall_w[w]))
        u, du = scene.wall_elastic_offsets(w)
        offsets.append((k, wq.vectors(u), wq.vectors(du)))
    for k, u, du in offsets:
        out.set_wall_displacement(k, u, du)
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
    if history != "none" and scene.n_spheres:
        st = _mapped_state(scene.to_state(), out, q, history)
        if history == "all" and not walls and len(st["slots_tri"]):
            st.update(_wall_history_moved(scene, out, q, st))
        out.from_state(st)
    return out


def _mapped_state(st: dict, out: Scene, q: SignedPermutation, history: str) -> dict:
    """A :meth:`Scene.to_state` dict mapped by ``q`` onto the scene ``out`` (its walls as
    built, at rest in their frames)."""
    m = dict(st)
    for k in ("pos", "vel"):
        m[k] = q.vectors(st[k])
    m["angvel"] = q.pseudovectors(st["angvel"])
    for k in ("wall_R", "wall_t", "wall_p", "wall_v", "wall_w", "u", "du"):
        m[k] = getattr(out, k).copy()
    c = np.array(st["pairs_c"], dtype=np.float64, copy=True)
    c[:, 0:3] = q.vectors(c[:, 0:3])
    c[:, 3:6] = q.vectors(c[:, 3:6])
    m["pairs_c"] = c
    m["pairs_mr"] = q.pseudovectors(st["pairs_mr"])
    if history == "all":
        m["slots_fs"] = q.vectors(st["slots_fs"])
        m["slots_n"] = q.vectors(st["slots_n"])
        m["slots_mr"] = q.pseudovectors(st["slots_mr"])
    else:  # no wall contact history: every sphere's slot row empty
        n = len(st["pos"])
        m["slots_start"] = np.zeros(n + 1, dtype=np.int64)
        m["slots_tri"] = np.zeros(0, dtype=np.int64)
        for k in ("fs", "mr", "n"):
            m[f"slots_{k}"] = np.zeros((0, 3))
        m["slots_on"] = np.zeros(0, dtype=np.uint8)
    return m


def surface_asymmetry_m(points, triangles, q=0) -> float:
    """How far a triangle mesh is from mapping onto itself under ``q`` (a mirror axis, a
    :class:`SignedPermutation`) as a surface: the largest distance [m] from the mesh of the
    images of its vertices, triangle centroids and edge midpoints (0 to round-off for a
    symmetric surface, whatever its triangulation)."""
    P = np.ascontiguousarray(points, dtype=np.float64)
    T = np.ascontiguousarray(triangles, dtype=np.int64)
    pts = np.vstack([P, P[T].mean(axis=1), 0.5 * (P[T[:, 0]] + P[T[:, 1]]), 0.5 * (P[T[:, 1]] + P[T[:, 2]]),
                     0.5 * (P[T[:, 2]] + P[T[:, 0]])])
    img = np.ascontiguousarray(_as_map(q).vectors(pts))
    tri = np.empty(len(img), dtype=np.int64)
    dist = np.empty(len(img))
    _nearest_triangles(img, np.zeros(len(img), np.int64), P, T, np.zeros(len(T), np.int64), tri, dist)
    return float(dist.max()) if len(dist) else 0.0


def _wall_history_moved(scene: Scene, out: Scene, q: SignedPermutation, st: dict) -> dict:
    """The wall contacts' history of ``st`` (already mapped by ``q``) moved onto the triangles of
    ``out``'s walls (the unmapped walls) that lie under the mapped contact points: the slot
    arrays (start, tri, fs, mr, n, on), each sphere's row in increasing triangle order."""
    scene.place_wall_vertices()
    out.place_wall_vertices()
    start = np.asarray(st["slots_start"], dtype=np.int64)
    tri = np.asarray(st["slots_tri"], dtype=np.int64)
    on = np.asarray(st["slots_on"]).astype(bool)
    sph = np.repeat(np.arange(len(start) - 1), np.diff(start))
    keep = np.flatnonzero(on)
    # the contact point of each kept slot on the original wall, mapped
    pts = np.empty((len(keep), 3))
    _closest_points(scene.pos[sph[keep]], scene.xv, scene.tris, tri[keep], pts)
    mapped = q.vectors(pts)
    new_tri = np.empty(len(keep), dtype=np.int64)
    dist = np.empty(len(keep))
    _nearest_triangles(mapped, scene.twall[tri[keep]], out.xv, out.tris, out.twall, new_tri, dist)
    r = scene.radius[sph[keep]]
    bad = np.flatnonzero(dist > 1e-6 * r)
    if len(bad):
        k = bad[0]
        raise ValueError(f"the wall history of sphere {sph[keep][k]} does not map onto wall "
                         f"{scene.wall_names[scene.twall[tri[keep][k]]]!r}: its mapped contact point lies "
                         f"{dist[k]:.3g} m from it (the wall is not symmetric under the map)")
    # per sphere, in increasing triangle order, one history per triangle (the first)
    order = np.lexsort((new_tri, sph[keep]))
    s_sph, s_tri = sph[keep][order], new_tri[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = (s_sph[1:] != s_sph[:-1]) | (s_tri[1:] != s_tri[:-1])
    sel = keep[order[first]]
    n = len(start) - 1
    counts = np.bincount(s_sph[first], minlength=n)
    new = {"slots_start": np.concatenate(([0], np.cumsum(counts))).astype(np.int64),
           "slots_tri": s_tri[first].astype(np.int64),
           "slots_on": np.ones(len(sel), dtype=np.asarray(st["slots_on"]).dtype)}
    for k in ("fs", "mr", "n"):
        new[f"slots_{k}"] = np.ascontiguousarray(np.asarray(st[f"slots_{k}"])[sel])
    return new


@kernel
def _closest_points(p, xv, tris, tri, out):
    """The closest point of triangle ``tri[k]`` to ``p[k]``, into ``out[k]``."""
    for k in range(len(tri)):
        a, b, c = tris[tri[k], 0], tris[tri[k], 1], tris[tri[k], 2]
        qx, qy, qz, _, _, _, _ = closest_point_triangle(
            p[k, 0], p[k, 1], p[k, 2], xv[a, 0], xv[a, 1], xv[a, 2], xv[b, 0], xv[b, 1], xv[b, 2],
            xv[c, 0], xv[c, 1], xv[c, 2])
        out[k, 0], out[k, 1], out[k, 2] = qx, qy, qz


@kernel
def _nearest_triangles(pts, wall, xv, tris, twall, out_tri, out_dist):
    """For each point the triangle of wall ``wall[k]`` nearest to it and its distance (a scan of
    the wall's triangles: for the few thousand wall contacts of a settled bed)."""
    for k in range(len(pts)):
        best, bestd = -1, 1e300
        for t in range(len(tris)):
            if twall[t] != wall[k]:
                continue
            a, b, c = tris[t, 0], tris[t, 1], tris[t, 2]
            qx, qy, qz, _, _, _, _ = closest_point_triangle(
                pts[k, 0], pts[k, 1], pts[k, 2], xv[a, 0], xv[a, 1], xv[a, 2], xv[b, 0], xv[b, 1], xv[b, 2],
                xv[c, 0], xv[c, 1], xv[c, 2])
            d = (qx - pts[k, 0]) ** 2 + (qy - pts[k, 1]) ** 2 + (qz - pts[k, 2]) ** 2
            if d < bestd:
                best, bestd = t, d
        out_tri[k] = best
        out_dist[k] = bestd ** 0.5


def reflected(scene: Scene, axis: int | None = 0, reverse_windings: bool = True, walls: bool = True,
              history: str = "none") -> Scene:
    """The mirror image of ``scene`` across the plane normal to ``axis`` (None: a copy); see
    :func:`transformed`."""
    return transformed(scene, SignedPermutation.mirror(axis), reverse_windings, walls, history)
