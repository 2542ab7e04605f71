"""Plain numpy mesh containers and checks (no gmsh needed).

A :class:`SurfaceMesh` is what the DEM uses as a wall: points [m], triangles
(indices into points) and an integer ``part`` per triangle (stud 0, 1, 2, ...).
A :class:`VolumeMesh` is what the FEM uses: linear tetrahedra with a region
id per element and named boundary-triangle groups that keep the volume mesh's
own node numbers (so the DEM wall of a deformable part *is* the FEM boundary).
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np


@dataclass
class SurfaceMesh:
    """Triangle surface: ``points`` (n, 3) [m], ``triangles`` (m, 3) int, ``part`` (m,) int."""

    points: np.ndarray
    triangles: np.ndarray
    part: np.ndarray | None = None
    part_names: list[str] = field(default_factory=list)

    def __post_init__(self):
        self.points = np.ascontiguousarray(self.points, dtype=np.float64)
        self.triangles = np.ascontiguousarray(self.triangles, dtype=np.int64)
        if self.part is None:
            self.part = np.zeros(len(self.triangles), dtype=np.int64)
        self.part = np.ascontiguousarray(self.part, dtype=np.int64)

    def select(self, part: int) -> "SurfaceMesh":
        """The triangles of one part, with unused points dropped."""
        keep = self.part == part
        return compact(self.points, self.triangles[keep])

    def transformed(self, rotation: np.ndarray | None = None, shift=None) -> "SurfaceMesh":
        """Copy with points mapped x -> R x + shift."""
        p = self.points if rotation is None else self.points @ np.asarray(rotation).T
        if shift is not None:
            p = p + np.asarray(shift, dtype=float)
        return SurfaceMesh(p, self.triangles.copy(), self.part.copy(), list(self.part_names))

    def to_meshio(self):
        import meshio
        return meshio.Mesh(self.points, [("triangle", self.triangles)],
                           cell_data={"part": [self.part]})


@dataclass
class VolumeMesh:
    """Linear tetrahedral mesh with regions and boundary groups.

    ``points`` (n, 3) [m]; ``tets`` (m, 4) positively oriented; ``region`` (m,)
    int with names in ``region_names``; ``surfaces``: name -> (k, 3) triangles
    using the volume's node numbers, oriented outward.
    """

    points: np.ndarray
    tets: np.ndarray
    region: np.ndarray
    region_names: dict[int, str]
    surfaces: dict[str, np.ndarray] = field(default_factory=dict)

    def region_volume_m3(self, name: str | None = None) -> float:
        v = tet_volumes(self.points, self.tets)
        if name is None:
            return float(v.sum())
        ids = [k for k, n in self.region_names.items() if n == name or n.startswith(name + "_")]
        return float(v[np.isin(self.region, ids)].sum())

    def surface_mesh(self, name: str) -> SurfaceMesh:
        """Boundary group ``name`` as a SurfaceMesh over the *full* node array."""
        return SurfaceMesh(self.points, self.surfaces[name])

    def to_meshio(self):
        import meshio
        return meshio.Mesh(self.points, [("tetra", self.tets)],
                           cell_data={"region": [self.region]})


def compact(points: np.ndarray, triangles: np.ndarray) -> SurfaceMesh:
    """Drop unreferenced points and renumber."""
    used, inv = np.unique(triangles.ravel(), return_inverse=True)
    return SurfaceMesh(points[used], inv.reshape(-1, 3))


def merge(meshes: list[SurfaceMesh], names: list[str] | None = None) -> SurfaceMesh:
    """Concatenate surfaces; part k of the result is mesh k."""
    pts, tris, part, off = [], [], [], 0
    for k, m in enumerate(meshes):
        pts.append(m.points)
        tris.append(m.triangles + off)
        part.append(np.full(len(m.triangles), k))
        off += len(m.points)
    return SurfaceMesh(np.vstack(pts), np.vstack(tris), np.concatenate(part), list(names or []))


def triangle_normals(points, triangles, unit=True):
    a, b, c = (points[triangles[:, k]] for k in range(3))
    n = np.cross(b - a, c - a)
    if unit:
        n /= np.linalg.norm(n, axis=1)[:, None]
    return n


def triangle_areas(points, triangles):
    return 0.5 * np.linalg.norm(triangle_normals(points, triangles, unit=False), axis=1)


def enclosed_volume(points, triangles) -> float:
    """Signed volume enclosed by a closed triangle surface (divergence theorem) [m^3].

    V = 1/6 sum_t a . (b x c); positive for outward-oriented triangles.
    """
    a, b, c = (points[triangles[:, k]] for k in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def tet_volumes(points, tets):
    """Signed volumes of tetrahedra [m^3]; positive when (b-a, c-a, d-a) is right-handed."""
    a, b, c, d = (points[tets[:, k]] for k in range(4))
    return np.einsum("ij,ij->i", b - a, np.cross(c - a, d - a)) / 6.0


def _directed_edges(triangles):
    t = triangles
    return np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])


def is_closed_manifold(triangles) -> bool:
    """Every undirected edge is shared by exactly two triangles."""
    e = np.sort(_directed_edges(triangles), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    return bool(np.all(counts == 2))


def is_consistently_oriented(triangles) -> bool:
    """Every directed edge occurs once and its reverse once (closed, coherent surface)."""
    d = _directed_edges(triangles)
    _, counts = np.unique(d, axis=0, return_counts=True)
    if np.any(counts != 1):
        return False
    fwd = {tuple(x) for x in d.tolist()}
    return all((b, a) in fwd for a, b in fwd)


def orient_outward(points, triangles) -> np.ndarray:
    """Make a closed surface's triangles coherent and outward; returns a new array.

    Breadth-first walk over shared edges flipping neighbours so each edge is
    used once in each direction, per connected component; then each component
    is flipped if its enclosed volume is negative.
    """
    tris = np.array(triangles, dtype=np.int64, copy=True)
    m = len(tris)
    edge_tris: dict[tuple[int, int], list[int]] = {}
    for t in range(m):
        for k in range(3):
            a, b = int(tris[t, k]), int(tris[t, (k + 1) % 3])
            edge_tris.setdefault((min(a, b), max(a, b)), []).append(t)
    seen = np.zeros(m, dtype=bool)
    for start in range(m):
        if seen[start]:
            continue
        comp = [start]
        seen[start] = True
        queue = deque([start])
        while queue:
            t = queue.popleft()
            for k in range(3):
                a, b = int(tris[t, k]), int(tris[t, (k + 1) % 3])
                for u in edge_tris[(min(a, b), max(a, b))]:
                    if u == t or seen[u]:
                        continue
                    # u must traverse the edge as b -> a
                    row = tris[u].tolist()
                    i = row.index(a)
                    if row[(i + 1) % 3] == b:  # same direction: flip u
                        tris[u] = tris[u][::-1]
                    seen[u] = True
                    comp.append(u)
                    queue.append(u)
        if enclosed_volume(points, tris[comp]) < 0:
            tris[comp] = tris[comp][:, ::-1]
    return tris


def boundary_triangles(tets: np.ndarray) -> np.ndarray:
    """Faces of a tet mesh that belong to one tet only, oriented outward (for positive tets)."""
    f = np.concatenate([tets[:, [1, 2, 3]], tets[:, [0, 3, 2]], tets[:, [0, 1, 3]], tets[:, [0, 2, 1]]])
    key = np.sort(f, axis=1)
    _, idx, counts = np.unique(key, axis=0, return_index=True, return_counts=True)
    return f[idx[counts == 1]]


def _segment_distance2(p, a, b):
    """Squared distance of points p (n, 1, 3) to segments a b (1, m, 3): (n, m)."""
    ab = b - a
    t = np.einsum("nmk,nmk->nm", p - a, np.broadcast_to(ab, np.broadcast_shapes(p.shape, ab.shape)))
    ll = np.einsum("nmk,nmk->nm", ab, ab)
    t = np.clip(t / np.where(ll > 0, ll, 1.0), 0.0, 1.0)
    d = p - (a + t[..., None] * ab)
    return np.einsum("nmk,nmk->nm", d, d)


def point_mesh_distance(points, mesh_points, triangles, chunk: int = 256) -> np.ndarray:
    """Distance [m] of each point to the nearest triangle of a mesh (exact: the triangle's
    plane where the foot of the perpendicular falls inside it, else its nearest edge)."""
    q = np.asarray(points, dtype=float).reshape(-1, 3)
    P = np.asarray(mesh_points, dtype=float)
    T = np.asarray(triangles, dtype=np.int64)
    out = np.full(len(q), np.inf)
    if len(T) == 0:
        return out
    a, b, c = P[T[:, 0]][None], P[T[:, 1]][None], P[T[:, 2]][None]
    n = np.cross(b - a, c - a)
    nn = np.einsum("nmk,nmk->nm", n, n)
    for s in range(0, len(q), chunk):
        p = q[s:s + chunk, None, :]
        d2 = np.minimum(np.minimum(_segment_distance2(p, a, b), _segment_distance2(p, b, c)),
                        _segment_distance2(p, c, a))
        # the foot of the perpendicular, where it lies inside (same side of every edge)
        h = np.einsum("nmk,nmk->nm", p - a, np.broadcast_to(n, (len(p),) + n.shape[1:]))
        inside = np.ones(h.shape, dtype=bool)
        for u, v in ((a, b), (b, c), (c, a)):
            inside &= np.einsum("nmk,nmk->nm", np.cross(v - u, p - u), np.broadcast_to(n, (len(p),) + n.shape[1:])) >= 0
        ok = inside & (nn > 0)
        plane2 = np.where(ok, h * h / np.where(nn > 0, nn, 1.0), np.inf)
        out[s:s + chunk] = np.sqrt(np.minimum(d2, plane2).min(axis=1))
    return out


def winding_numbers(points, mesh_points, triangles, chunk: int = 256) -> np.ndarray:
    """Generalised winding number of a triangle surface about each point (the solid angles
    of its triangles over 4 pi; Van Oosterom and Strackee 1983, IEEE Trans. Biomed. Eng.
    30:125): 1 inside a closed outward surface, 0 outside, -1 inside an inward one."""
    q = np.asarray(points, dtype=float).reshape(-1, 3)
    P = np.asarray(mesh_points, dtype=float)
    T = np.asarray(triangles, dtype=np.int64)
    out = np.zeros(len(q))
    if len(T) == 0:
        return out
    for s in range(0, len(q), chunk):
        p = q[s:s + chunk, None, :]
        a, b, c = P[T[:, 0]][None] - p, P[T[:, 1]][None] - p, P[T[:, 2]][None] - p
        la, lb, lc = (np.linalg.norm(x, axis=2) for x in (a, b, c))
        num = np.einsum("nmk,nmk->nm", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("nmk,nmk->nm", a, b) * lc + np.einsum("nmk,nmk->nm", b, c) * la
               + np.einsum("nmk,nmk->nm", c, a) * lb)
        out[s:s + chunk] = 2.0 * np.arctan2(num, den).sum(axis=1) / (4.0 * np.pi)
    return out


def connected_components(triangles) -> tuple[int, np.ndarray]:
    """(count, label per triangle) of a triangle surface's edge-connected components."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components as cc
    t = np.asarray(triangles, dtype=np.int64)
    m = len(t)
    if m == 0:
        return 0, np.zeros(0, dtype=np.int64)
    e = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    owner = np.tile(np.arange(m), 3)
    _, inv = np.unique(e, axis=0, return_inverse=True)
    inv = inv.ravel()
    # triangle - edge incidence; two triangles are joined where they share an edge
    g = coo_matrix((np.ones(3 * m), (owner, m + inv)), shape=(m + inv.max() + 1,) * 2)
    n, lab = cc(g, directed=False)
    lab = lab[:m]
    _, lab = np.unique(lab, return_inverse=True)
    return int(lab.max()) + 1, lab.astype(np.int64)


def canonical_triangles(triangles) -> np.ndarray:
    """The same oriented triangles in a canonical order: each triangle turned cyclically (its
    winding kept) to start at its lowest vertex id, the triangles sorted.  Two files that
    describe one surface with welded points in one numbering (an STL exported with inward
    normals and reoriented, facets in another order) then give one array, so the contact
    arithmetic, and with it a chaotic run, does not depend on how the file was written."""
    t = np.asarray(triangles, dtype=np.int64)
    if len(t) == 0:
        return t.copy()
    k = np.argmin(t, axis=1)
    idx = (k[:, None] + np.arange(3)[None, :]) % 3
    t = np.take_along_axis(t, idx, axis=1)
    return t[np.lexsort((t[:, 2], t[:, 1], t[:, 0]))]
