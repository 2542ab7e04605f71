"""Studs from CAD files: a user's stud design as a closed triangle surface in the stud's own
frame (tip at z = 0, axis on the z axis, the body above the tip), as the built-in shapes
of :mod:`geometry.studs` are.

Formats: STL, OBJ, PLY, OFF, VTK/VTU (through meshio: the file's triangles as they are)
and STEP, IGES, BREP (through gmsh's OpenCASCADE importer, meshed at ``mesh_size_m``).
CAD tools export in millimetres, so the length unit is an argument (``studs.mesh_unit``).
The tip end is found (``tip = "auto"``: the end whose cross-section is the smaller) or
stated (``"-z"``: the tip is the file's lowest point; ``"+z"``: its highest, as a stud
modelled standing on its base).  The stud's axis is put through the centroid of its
volume.

A file that cannot be a stud raises :class:`StudFileError` with one line: no triangles,
an open or non-manifold surface (boundary edges counted), zero volume, or a size that
says the unit is wrong (a stud is 2-60 mm tall and at most 60 mm across).
"""
from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

from .mesh import (SurfaceMesh, canonical_triangles, connected_components, enclosed_volume, is_closed_manifold,
                   orient_outward, triangle_areas, triangle_normals)

#: what a stud's height and width may be [m]: outside this, the unit is likely wrong
HEIGHT_RANGE_M = (2e-3, 60e-3)
MAX_WIDTH_M = 60e-3
UNITS_M = {"mm": 1e-3, "cm": 1e-2, "m": 1.0, "in": 25.4e-3}
MESHIO_SUFFIXES = (".stl", ".obj", ".ply", ".off", ".vtk", ".vtu")
OCC_SUFFIXES = (".step", ".stp", ".iges", ".igs", ".brep")


class StudFileError(ValueError):
    """A stud file that does not give a stud (the message is the one line to show)."""


def read_surface(path: Path, mesh_size_m: float = 1.0e-3) -> tuple[np.ndarray, np.ndarray]:
    """(points, triangles) of the file, in the file's own units (CAD files: meshed by gmsh at
    ``mesh_size_m`` given in those units too)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix in MESHIO_SUFFIXES:
        import warnings

        import meshio
        try:
            with warnings.catch_warnings():
                # meshio's STL reader first tries the ASCII format, whose size guess overflows
                # in numpy on every binary file ("overflow encountered in scalar multiply"),
                # then reads it as binary: the warning says nothing about the file
                warnings.filterwarnings("ignore", message="overflow encountered", category=RuntimeWarning)
                m = meshio.read(path)
        except Exception as e:  # meshio raises many kinds for a damaged file
            raise StudFileError(f"{path.name}: does not read as {suffix[1:].upper()} ({type(e).__name__}: {e})") \
                from None
        tris = [c.data for c in m.cells if c.type == "triangle"]
        if not tris:
            raise StudFileError(f"{path.name}: holds no triangles")
        return np.asarray(m.points[:, :3], float), np.vstack(tris).astype(np.int64)
    if suffix in OCC_SUFFIXES:
        from .gmsh_tools import gmsh_session, node_table, surface_triangles
        with gmsh_session() as gmsh:
            try:
                gmsh.model.occ.importShapes(str(path))
                gmsh.model.occ.synchronize()
            except Exception as e:
                raise StudFileError(f"{path.name}: OpenCASCADE cannot import it ({e})") from None
            vols = gmsh.model.getEntities(3)
            if not vols:
                raise StudFileError(f"{path.name}: holds no solid (a stud must be a closed volume)")
            gmsh.option.setNumber("Mesh.MeshSizeMax", mesh_size_m)
            gmsh.option.setNumber("Mesh.MeshSizeMin", mesh_size_m / 4)
            gmsh.option.setNumber("Mesh.MeshSizeFromCurvature", 32)
            gmsh.model.mesh.generate(2)
            pts, lut = node_table(gmsh)
            surf = gmsh.model.getBoundary(vols, oriented=False, combined=True)
            tris = surface_triangles(gmsh, [abs(tag) for _, tag in surf], lut)
        if not len(tris):
            raise StudFileError(f"{path.name}: gmsh made no surface triangles")
        return pts, np.asarray(tris, dtype=np.int64)
    raise StudFileError(f"{path.name}: unknown format {suffix!r} (STL, OBJ, PLY, OFF, VTK, VTU; STEP, IGES, BREP)")


def _weld(points, triangles, tol):
    """Merge points closer than ``tol`` (an STL repeats every vertex per facet)."""
    key = np.round(points / tol).astype(np.int64)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    tri = inv.ravel()[triangles]
    keep = (tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])
    return points[first], tri[keep]


def _section_area(points, z0, z1) -> float:
    """Area of the convex hull of the points with z0 <= z <= z1, projected on xy."""
    from scipy.spatial import ConvexHull, QhullError
    sel = points[(points[:, 2] >= z0) & (points[:, 2] <= z1), :2]
    if len(sel) < 3:
        return 0.0
    try:
        return float(ConvexHull(sel).volume)
    except QhullError:
        return 0.0


def load_stud(path, unit: str = "mm", tip: str = "auto", mesh_size_m: float = 1.0e-3) -> SurfaceMesh:
    """The stud of ``path`` in the stud frame [m] (tip at z = 0, axis on z, body above),
    closed and oriented outward; :class:`StudFileError` when it cannot be a stud.  A file is
    read (and a CAD file meshed) once per content: the config check, the bracket and the
    summary ask for the same stud."""
    path = Path(path)
    try:
        st = path.stat()
    except OSError as e:
        raise StudFileError(f"{path.name}: cannot read it ({e.strerror})") from None
    m = _load_stud(str(path.resolve()), st.st_mtime_ns, st.st_size, unit, tip, float(mesh_size_m))
    return SurfaceMesh(m.points.copy(), m.triangles.copy())  # the cached one stays as read


@functools.lru_cache(maxsize=16)
def _load_stud(path_s: str, mtime_ns: int, size: int, unit: str, tip: str, mesh_size_m: float) -> SurfaceMesh:
    path = Path(path_s)
    if unit not in UNITS_M:
        raise StudFileError(f"unit {unit!r}: choose one of {', '.join(UNITS_M)}")
    scale = UNITS_M[unit]
    pts, tris = read_surface(path, mesh_size_m / scale)
    pts = pts * scale
    if not np.all(np.isfinite(pts)):
        raise StudFileError(f"{path.name}: holds non-finite coordinates")
    size = float(np.ptp(pts, axis=0).max()) if len(pts) else 0.0
    if size <= 0:
        raise StudFileError(f"{path.name}: all its points coincide")
    pts, tris = _weld(pts, tris, 1e-7 * size)
    if len(tris) < 4:
        raise StudFileError(f"{path.name}: {len(tris)} triangles do not close a volume")
    if not is_closed_manifold(tris):
        edges = np.sort(np.vstack([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), axis=1)
        _, counts = np.unique(edges, axis=0, return_counts=True)
        raise StudFileError(f"{path.name}: not a closed surface ({int(np.sum(counts == 1))} open edges, "
                            f"{int(np.sum(counts > 2))} shared by more than two triangles); export the stud as "
                            "one watertight solid")
    n_bodies, _ = connected_components(tris)
    if n_bodies > 1:
        raise StudFileError(f"{path.name}: holds {n_bodies} separate bodies; a stud file holds one stud (export "
                            "one stud per file and place copies of it with studs.layout)")
    # outward normals, then one canonical triangle order: how the file orders its facets and
    # vertices (inward normals, another export order) cannot change the contact arithmetic
    tris = canonical_triangles(orient_outward(pts, tris))
    vol = enclosed_volume(pts, tris)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    if not vol > 1e-6 * float(np.prod(np.maximum(hi - lo, 1e-12))):
        raise StudFileError(f"{path.name}: encloses no volume ({vol:.3g} m3)")
    h = float(hi[2] - lo[2])
    width = float(max(hi[0] - lo[0], hi[1] - lo[1]))
    if not (HEIGHT_RANGE_M[0] <= h <= HEIGHT_RANGE_M[1]) or width > MAX_WIDTH_M:
        raise StudFileError(f"{path.name}: {h * 1e3:.4g} mm tall and {width * 1e3:.4g} mm across with unit {unit!r}; "
                            f"a stud is {HEIGHT_RANGE_M[0] * 1e3:g}-{HEIGHT_RANGE_M[1] * 1e3:g} mm tall and at most "
                            f"{MAX_WIDTH_M * 1e3:g} mm across (is the unit wrong?)")
    if tip == "auto":
        band = 0.1 * h
        low, high = _section_area(pts, lo[2], lo[2] + band), _section_area(pts, hi[2] - band, hi[2])
        tip = "-z" if low <= high else "+z"
    if tip == "+z":  # half a turn about x: the highest point becomes the lowest (a rotation, orientation kept)
        pts = pts * np.array([1.0, -1.0, -1.0])
    elif tip != "-z":
        raise StudFileError(f"tip {tip!r}: choose auto, -z or +z")
    m = SurfaceMesh(pts, tris)
    c = volume_centroid(m.points, m.triangles)
    return m.transformed(shift=(-c[0], -c[1], -float(m.points[:, 2].min())))


def volume_centroid(points, triangles) -> np.ndarray:
    """Centroid of the volume a closed, outward surface encloses [m]."""
    a, b, c = points[triangles[:, 0]], points[triangles[:, 1]], points[triangles[:, 2]]
    v = np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0
    return (v[:, None] * (a + b + c) / 4.0).sum(axis=0) / v.sum()


def stud_metrics(mesh: SurfaceMesh) -> dict:
    """What designs are compared by: volume [mm3], height [mm], flat tip area [mm2] (the
    downward faces at the tip), base footprint area [mm2] (the section's convex hull at the
    top), largest distance of the surface from the stud's axis [mm]."""
    p, t = mesh.points, mesh.triangles
    z0, z1 = float(p[:, 2].min()), float(p[:, 2].max())
    h = z1 - z0
    n = triangle_normals(p, t)
    low = np.all(p[t, 2] <= z0 + 1e-6 * h, axis=1) & (n[:, 2] < -0.99)
    return {"volume_mm3": enclosed_volume(p, t) * 1e9, "height_mm": h * 1e3,
            "tip_area_mm2": float(triangle_areas(p, t[low]).sum()) * 1e6,
            "base_area_mm2": _section_area(p, z1 - 1e-3 * h, z1) * 1e6,
            "reach_mm": float(np.linalg.norm(p[:, :2], axis=1).max()) * 1e3}
