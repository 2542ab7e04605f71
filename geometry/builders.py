"""gmsh builders: parameters in, gmsh OCC model with named physical groups, numpy meshes out.

SI units (metres), z up.  Every builder opens its own gmsh session
(:func:`gmsh_session`), so builders can be called one after another from one
process; gmsh itself is not thread-safe, so do not call them from threads.

The reference bracket (thesis section 3.3, Figs 2.3, 3.6; ring radius ours,
see :data:`DEFAULT_RING_RADIUS_M`): three studs whose axes stand on a circle
of radius ``ring_radius`` about the z axis, at 90, 210 and 330 degrees from +x
(one stud on +y), tips in the plane z = 0, hanging below a steel disc
(radius 35 mm, 6.35 mm thick) whose underside is the plane z = h.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .gmsh_tools import gmsh_session, node_table, surface_triangles  # noqa: F401 (gmsh_session: API)
from .mesh import SurfaceMesh, VolumeMesh, compact, merge, orient_outward, tet_volumes
from .studs import HEIGHT_M, stud_dims

#: Ring radius of the reference bracket [m].  The thesis gives none; 20 mm puts the studs
#: 34.6 mm apart, a boot forefoot's spacing (the ring-radius sensitivity of the torque is in
#: docs/validation-thesis.md).  Library default; a case's comes from studsim/defaults.toml.
DEFAULT_RING_RADIUS_M = 20e-3
#: Angular positions of the three studs [deg from +x], one stud on +y.
STUD_ANGLES_DEG = (90.0, 210.0, 330.0)
#: Bracket plate: steel disc radius and thickness [m] (a 1/4 inch plate).
PLATE_RADIUS_M = 35e-3
PLATE_THICKNESS_M = 6.35e-3
#: Box inside length [m]: 112.5 + 112.5 - 6.35 - 6.35 mm (Appendix C); wall height ours.
BOX_INSIDE_M = 212.3e-3
BOX_WALL_HEIGHT_M = 50e-3
#: Deformable assembly defaults [m]: sole plate 70 x 70 x 4 mm, foot proxy 20 mm thick.
SOLE_SIZE_M = (70e-3, 70e-3, 4e-3)
FOOT_THICKNESS_M = 20e-3


def stud_positions(ring_radius_m: float = DEFAULT_RING_RADIUS_M,
                   angles_deg=STUD_ANGLES_DEG) -> np.ndarray:
    """(3, 2) xy positions of the stud axes [m]."""
    a = np.radians(np.asarray(angles_deg, dtype=float))
    return ring_radius_m * np.column_stack([np.cos(a), np.sin(a)])


def _turns(turn_deg, n=3) -> list[float]:
    if np.isscalar(turn_deg):
        return [float(turn_deg)] * n
    t = [float(x) for x in turn_deg]
    if len(t) != n:
        raise ValueError(f"turn_deg needs 1 or {n} values, got {len(t)}")
    return t


def _occ_polyhedron(occ, bottom: np.ndarray, top: np.ndarray, z0: float, z1: float) -> int:
    """Solid between polygon ``bottom`` at z0 and ``top`` at z1 (same vertex count, or a
    2-point edge on top as for the wedge), built face by face."""
    def pts(poly, z):
        return [occ.addPoint(float(x), float(y), z) for x, y in poly]

    pb = pts(bottom, z0)
    n = len(pb)
    faces = []
    if len(top) == 2:  # wedge: bottom is a rectangle (-b,-a),(b,-a),(b,a),(-b,a); top an edge along y
        pt = pts(top, z1)  # (e, -c), (e, c)
        lb = [occ.addLine(pb[i], pb[(i + 1) % 4]) for i in range(4)]
        le = occ.addLine(pt[0], pt[1])
        s = [occ.addLine(pb[0], pt[0]), occ.addLine(pb[1], pt[0]), occ.addLine(pb[2], pt[1]),
             occ.addLine(pb[3], pt[1])]
        loops = [
            [lb[0], lb[1], lb[2], lb[3]],       # base rectangle
            [lb[0], s[1], s[0]],                # y = -a end triangle
            [lb[1], s[2], le, s[1]],            # +x trapezoid
            [lb[2], s[3], s[2]],                # y = +a end triangle
            [lb[3], s[0], le, s[3]],            # -x trapezoid
        ]
    else:
        pt = pts(top, z1)
        lb = [occ.addLine(pb[i], pb[(i + 1) % n]) for i in range(n)]
        lt = [occ.addLine(pt[i], pt[(i + 1) % n]) for i in range(n)]
        sd = [occ.addLine(pb[i], pt[i]) for i in range(n)]
        loops = [lb, lt] + [[lb[i], sd[(i + 1) % n], lt[i], sd[i]] for i in range(n)]
    for lp in loops:
        faces.append(occ.addPlaneSurface([occ.addCurveLoop(lp)]))
    return occ.addVolume([occ.addSurfaceLoop(faces, sewing=True)])


def _occ_stadium_wire(occ, length: float, radius: float, z: float) -> int:
    """Closed wire of a stadium: straight length along y, half-discs of ``radius`` at y = +-length/2.

    Each half-circle is two quarter arcs (a 180-degree arc is ambiguous to OCC)."""
    hl = length / 2.0
    p = [occ.addPoint(radius, -hl, z), occ.addPoint(radius, hl, z), occ.addPoint(0, hl + radius, z),
         occ.addPoint(-radius, hl, z), occ.addPoint(-radius, -hl, z), occ.addPoint(0, -hl - radius, z)]
    c1, c2 = occ.addPoint(0, hl, z), occ.addPoint(0, -hl, z)
    curves = [occ.addLine(p[0], p[1]), occ.addCircleArc(p[1], c1, p[2]), occ.addCircleArc(p[2], c1, p[3]),
              occ.addLine(p[3], p[4]), occ.addCircleArc(p[4], c2, p[5]), occ.addCircleArc(p[5], c2, p[0])]
    return occ.addWire(curves)


def equal_area_polygon(radius: float, n: int) -> np.ndarray:
    """Regular n-gon with the area of the circle of ``radius`` (circumradius scaled by
    sqrt(2 pi / (n sin(2 pi / n)))), so a faceted frustum keeps the exact volume."""
    rc = radius * math.sqrt(2.0 * math.pi / (n * math.sin(2.0 * math.pi / n)))
    a = 2.0 * math.pi * (np.arange(n) + 0.5) / n
    return np.column_stack([rc * np.cos(a), rc * np.sin(a)])


def add_stud(occ, shape: str, x: float = 0.0, y: float = 0.0, z_tip: float = 0.0,
             turn_deg: float = 0.0, facets: int = 0, **dims_kw) -> int:
    """Add one stud as an OCC volume: tip face at z_tip, wide end at z_tip + h, axis at (x, y).

    ``turn_deg`` turns the stud about its own axis (counter-clockwise seen from above).
    ``facets`` > 0 builds the round stud as a faceted frustum of that many planar sides with
    equal-area polygons (exact volume; what a DEM wall needs, in few triangles), 0 a true cone.
    Returns the volume tag.
    """
    d = stud_dims(shape, **dims_kw)
    h = d.height_m
    z0, z1 = z_tip, z_tip + h
    if shape == "round" and facets:
        tag = _occ_polyhedron(occ, equal_area_polygon(d.params["tip_radius_m"], facets),
                              equal_area_polygon(d.params["base_radius_m"], facets), z0, z1)
    elif shape == "round":
        tag = occ.addCone(0, 0, z0, 0, 0, h, d.params["tip_radius_m"], d.params["base_radius_m"])
    elif shape == "bladed":
        p = d.params
        w0 = _occ_stadium_wire(occ, p["straight_length_m"], p["tip_end_radius_m"], z0)
        w1 = _occ_stadium_wire(occ, p["straight_length_m"], p["base_end_radius_m"], z1)
        tag = occ.addThruSections([w0, w1], makeSolid=True, makeRuled=True)[0][1]
    elif shape == "cross":
        poly = d.tip_polygon()
        tag = _occ_polyhedron(occ, poly, poly, z0, z1)
    elif shape == "wedge":
        tag = _occ_polyhedron(occ, d.base_polygon(), d.tip_polygon(), z1, z0)
    else:  # square, hex: frustum between tip and base polygons
        tag = _occ_polyhedron(occ, d.tip_polygon(), d.base_polygon(), z0, z1)
    if turn_deg:
        occ.rotate([(3, tag)], 0, 0, 0, 0, 0, 1, math.radians(turn_deg))
    if x or y:
        occ.translate([(3, tag)], x, y, 0)
    return tag


def _mesh_options(gmsh, mesh_size_m: float, curvature_points: int = 40):
    gmsh.option.setNumber("Mesh.MeshSizeMax", mesh_size_m)
    gmsh.option.setNumber("Mesh.MeshSizeMin", mesh_size_m / 20.0)
    gmsh.option.setNumber("Mesh.MeshSizeFromCurvature", curvature_points)
    gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 1)
    gmsh.option.setNumber("Mesh.Algorithm", 6)


def _volume_boundary(gmsh, vol_tag) -> list[int]:
    return [abs(t) for (_, t) in gmsh.model.getBoundary([(3, vol_tag)], oriented=False)]


def stud_surface(shape: str, mesh_size_m: float = 1.5e-3, turn_deg: float = 0.0,
                 curvature_points: int = 40, facets: int = 0, **dims_kw) -> SurfaceMesh:
    """Closed, outward surface mesh of one stud in its own frame (tip at z = 0)."""
    with gmsh_session() as gmsh:
        occ = gmsh.model.occ
        v = add_stud(occ, shape, turn_deg=turn_deg, facets=facets, **dims_kw)
        occ.synchronize()
        gmsh.model.addPhysicalGroup(3, [v], name=f"stud_{shape}")
        _mesh_options(gmsh, mesh_size_m, curvature_points)
        gmsh.model.mesh.generate(2)
        pts, lut = node_table(gmsh)
        tris = surface_triangles(gmsh, _volume_boundary(gmsh, v), lut)
    m = compact(pts, tris)
    m.triangles = orient_outward(m.points, m.triangles)
    return m


class LayoutError(ValueError):
    """A stud layout that cannot be built (studs that overlap)."""


@dataclass
class BracketSpec:
    """The bracket: stud shape (or a stud file), ring radius [m] (or a layout), stud turn
    [deg], plate switch.

    ``layout``: ((x_m, y_m, turn_deg), ...) stud axes in the bracket frame (the rotation
    axis is its z axis; pushes go along +x or +y of it); empty: three studs on the ring at
    90, 210 and 330 degrees (:func:`stud_positions`), turned by ``turn_deg``.
    ``mesh_file``: a stud design from CAD (:func:`geometry.stud_files.load_stud`, in
    ``mesh_unit``, tip end ``mesh_tip``) placed at every position instead of ``shape``."""

    shape: str = "round"
    ring_radius_m: float = DEFAULT_RING_RADIUS_M
    turn_deg: float | tuple = 0.0
    include_plate: bool = False
    plate_radius_m: float = PLATE_RADIUS_M
    plate_thickness_m: float = PLATE_THICKNESS_M
    mesh_size_m: float = 1.5e-3
    plate_mesh_size_m: float = 5e-3
    #: elements per 2 pi on curved faces; 40 keeps a faceted round stud's volume within 0.3 %
    curvature_points: int = 40
    #: > 0: studs as their fewest exact triangles (faceted_stud_surface), round ones as equal-area
    #: frustums of that many planar sides (exact volume); bladed studs are meshed by gmsh regardless
    facets: int = 0
    layout: tuple = ()
    mesh_file: str = ""
    mesh_unit: str = "mm"
    mesh_tip: str = "auto"

    def placements(self) -> list[tuple[float, float, float]]:
        """(x_m, y_m, turn_deg) of every stud."""
        if self.layout:
            return [(float(p[0]), float(p[1]), float(p[2]) if len(p) > 2 else 0.0) for p in self.layout]
        xy = stud_positions(self.ring_radius_m)
        return [(float(x), float(y), t) for (x, y), t in zip(xy, _turns(self.turn_deg))]


def stud_design_surface(spec: BracketSpec, turn_deg: float = 0.0) -> SurfaceMesh:
    """One stud of the bracket in its own frame (tip at z = 0, axis on z), turned by ``turn_deg``."""
    if spec.mesh_file:
        from .stud_files import load_stud
        s = load_stud(spec.mesh_file, spec.mesh_unit, spec.mesh_tip, spec.mesh_size_m)
        if turn_deg:
            a = math.radians(turn_deg)
            rot = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
            s = s.transformed(rotation=rot)
        return s
    if spec.facets and spec.shape != "bladed":
        return faceted_stud_surface(spec.shape, spec.facets, turn_deg=turn_deg)
    return stud_surface(spec.shape, spec.mesh_size_m, turn_deg=turn_deg, curvature_points=spec.curvature_points,
                        facets=spec.facets)


def bracket_surface(spec: BracketSpec | None = None, **kw) -> SurfaceMesh:
    """DEM wall of the bracket: one closed surface per stud (parts 0 .. n-1, named
    ``stud_k``) and, when ``include_plate``, the plate's closed surface (the last part).
    Tips at z = 0, the layout's origin on the z axis.

    The studs are meshed separately (not fused to the plate): each is a closed
    surface, as the thesis's studs.mesh (App. H imports the studs alone).  Studs of a
    layout whose footprints overlap are refused (:class:`LayoutError`).
    """
    spec = spec or BracketSpec(**kw)
    places = spec.placements()
    parts, names, cache = [], [], {}
    for k, (x, y, turn) in enumerate(places):
        if turn not in cache:
            cache[turn] = stud_design_surface(spec, turn)
        parts.append(cache[turn].transformed(shift=(x, y, 0.0)))
        names.append(f"stud_{k}")
    hulls = [_footprint(p) for p in parts]
    for i in range(len(hulls)):
        for j in range(i + 1, len(hulls)):
            if _convex_overlap(hulls[i], hulls[j]):
                d = math.hypot(places[i][0] - places[j][0], places[i][1] - places[j][1])
                raise LayoutError(f"studs {i + 1} and {j + 1} of the layout overlap (their axes are {d * 1e3:.4g} mm "
                                  "apart and their footprints' convex hulls intersect)")
    if spec.include_plate:
        parts.append(plate_surface(spec.plate_radius_m, spec.plate_thickness_m, HEIGHT_M,
                                   spec.plate_mesh_size_m))
        names.append("plate")
    return merge(parts, names)


def _footprint(m: SurfaceMesh) -> np.ndarray:
    """The convex hull of a stud's xy footprint, counter-clockwise (k, 2)."""
    from scipy.spatial import ConvexHull
    xy = m.points[:, :2]
    return xy[ConvexHull(xy).vertices]


def _convex_overlap(a: np.ndarray, b: np.ndarray, tol: float = 1e-9) -> bool:
    """Whether two convex polygons overlap by more than ``tol`` [m] (separating axes)."""
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.column_stack([edges[:, 1], -edges[:, 0]])
        normals /= np.linalg.norm(normals, axis=1)[:, None]
        pa, pb = a @ normals.T, b @ normals.T
        if np.any((pa.max(axis=0) < pb.min(axis=0) + tol) | (pb.max(axis=0) < pa.min(axis=0) + tol)):
            return False
    return True


def plate_surface(radius_m=PLATE_RADIUS_M, thickness_m=PLATE_THICKNESS_M, z_bottom_m=HEIGHT_M,
                  mesh_size_m=5e-3) -> SurfaceMesh:
    """Closed surface of the bracket plate (disc), underside at ``z_bottom_m``."""
    with gmsh_session() as gmsh:
        occ = gmsh.model.occ
        v = occ.addCylinder(0, 0, z_bottom_m, 0, 0, thickness_m, radius_m)
        occ.synchronize()
        _mesh_options(gmsh, mesh_size_m, curvature_points=36)
        gmsh.model.mesh.generate(2)
        pts, lut = node_table(gmsh)
        tris = surface_triangles(gmsh, _volume_boundary(gmsh, v), lut)
    m = compact(pts, tris)
    m.triangles = orient_outward(m.points, m.triangles)
    return m


def box_surface(inside_m: float = BOX_INSIDE_M, wall_height_m: float = BOX_WALL_HEIGHT_M,
                mesh_size_m: float = 20e-3) -> SurfaceMesh:
    """The rigid box as the DEM sees it: floor (z = 0) and four walls, open top.

    Inside ``inside_m`` x ``inside_m`` centred on the z axis; normals point into
    the box (towards the infill).  Parts: 0 floor, 1..4 walls (+x, +y, -x, -y).
    """
    h = inside_m / 2.0
    with gmsh_session() as gmsh:
        occ = gmsh.model.occ
        floor = occ.addRectangle(-h, -h, 0.0, inside_m, inside_m)
        occ.synchronize()
        walls = []
        for ang in (0.0, 90.0, 180.0, 270.0):
            w = occ.addRectangle(-h, 0.0, 0.0, inside_m, wall_height_m)
            occ.rotate([(2, w)], 0, 0, 0, 1, 0, 0, math.pi / 2)       # into the xz plane ... at y = 0
            occ.rotate([(2, w)], 0, 0, 0, 0, 0, 1, math.pi / 2)       # ... now the yz plane
            occ.translate([(2, w)], h, 0, 0)                          # wall at x = +h
            occ.rotate([(2, w)], 0, 0, 0, 0, 0, 1, math.radians(ang))
            walls.append(w)
        occ.synchronize()
        _mesh_options(gmsh, mesh_size_m)
        gmsh.model.mesh.generate(2)
        pts, lut = node_table(gmsh)
        surfaces = [floor] + walls
        meshes = [compact(pts, surface_triangles(gmsh, [s], lut)) for s in surfaces]
    out = []
    for k, m in enumerate(meshes):
        n = np.cross(m.points[m.triangles[:, 1]] - m.points[m.triangles[:, 0]],
                     m.points[m.triangles[:, 2]] - m.points[m.triangles[:, 0]])
        c = m.points[m.triangles].mean(axis=1)
        inward = -c.copy()
        inward[:, 2] = 0.0
        if k == 0:
            inward = np.tile([0.0, 0.0, 1.0], (len(c), 1))
        flip = np.einsum("ij,ij->i", n, inward) < 0
        m.triangles[flip] = m.triangles[flip][:, ::-1]
        out.append(m)
    return merge(out, ["floor", "wall_+x", "wall_+y", "wall_-x", "wall_-y"])


@dataclass
class AssemblySpec:
    """The deformable assembly of the FEM: studs fused to a sole plate and a foot proxy.

    Sole plate (default 70 x 70 x 4 mm) with its underside at z = h (stud
    height), foot-proxy block above it (default 20 mm).  ``mesh_size_m`` is the
    characteristic length; ``tip_mesh_size_m`` (optional) refines near the stud tips.
    """

    shape: str = "round"
    ring_radius_m: float = DEFAULT_RING_RADIUS_M
    turn_deg: float | tuple = 0.0
    sole_size_m: tuple = SOLE_SIZE_M
    foot_thickness_m: float = FOOT_THICKNESS_M
    mesh_size_m: float = 4e-3
    tip_mesh_size_m: float | None = None
    curvature_points: int = 32


def assembly_volume(spec: AssemblySpec | None = None, **kw) -> VolumeMesh:
    """Tetrahedral mesh of the assembly with regions ``stud_0..2``, ``sole``, ``foot``.

    Boundary groups (outward triangles on the volume's nodes):
    ``foot_top`` (the driven surface), ``contact`` (every other boundary face:
    what can touch infill), ``stud_k`` (each stud's exposed faces).
    """
    spec = spec or AssemblySpec(**kw)
    h = HEIGHT_M
    sx, sy, sz = spec.sole_size_m
    xy = stud_positions(spec.ring_radius_m)
    turns = _turns(spec.turn_deg)
    with gmsh_session() as gmsh:
        occ = gmsh.model.occ
        studs = [add_stud(occ, spec.shape, xy[k, 0], xy[k, 1], 0.0, turns[k]) for k in range(3)]
        sole = occ.addBox(-sx / 2, -sy / 2, h, sx, sy, sz)
        foot = occ.addBox(-sx / 2, -sy / 2, h + sz, sx, sy, spec.foot_thickness_m)
        tool = [(3, t) for t in studs] + [(3, foot)]
        _, out_map = occ.fragment([(3, sole)], tool)
        occ.synchronize()
        # out_map[i]: the pieces of input i (sole first, then studs, then foot)
        pieces = {"sole": out_map[0], "foot": out_map[4]}
        for k in range(3):
            pieces[f"stud_{k}"] = out_map[1 + k]
        region_names, region_of_vol = {}, {}
        for rid, name in enumerate(["stud_0", "stud_1", "stud_2", "sole", "foot"]):
            vols = [t for (d, t) in pieces[name] if d == 3]
            gmsh.model.addPhysicalGroup(3, vols, tag=rid + 1, name=name)
            region_names[rid] = name
            for v in vols:
                region_of_vol[v] = rid
        all_vols = [t for (_, t) in gmsh.model.getEntities(3)]
        outer = [abs(t) for (_, t) in gmsh.model.getBoundary([(3, v) for v in all_vols],
                                                              combined=True, oriented=False)]
        ztop = h + sz + spec.foot_thickness_m
        foot_top, contact, stud_faces = [], [], {k: [] for k in range(3)}
        for s in outer:
            bb = gmsh.model.getBoundingBox(2, s)
            if abs(bb[2] - ztop) < 1e-6 and abs(bb[5] - ztop) < 1e-6:
                foot_top.append(s)
            else:
                contact.append(s)
                up, _ = gmsh.model.getAdjacencies(2, s)
                for v in up:
                    r = region_of_vol.get(v)
                    if r is not None and r < 3:
                        stud_faces[r].append(s)
        gmsh.model.addPhysicalGroup(2, foot_top, name="foot_top")
        gmsh.model.addPhysicalGroup(2, contact, name="contact")
        _mesh_options(gmsh, spec.mesh_size_m, spec.curvature_points)
        if spec.tip_mesh_size_m:
            tips = []
            for s in contact:
                bb = gmsh.model.getBoundingBox(2, s)
                if bb[2] < 0.25 * h:
                    tips.append(s)
            f = gmsh.model.mesh.field
            fd = f.add("Distance")
            f.setNumbers(fd, "SurfacesList", tips)
            ft = f.add("Threshold")
            f.setNumber(ft, "InField", fd)
            f.setNumber(ft, "SizeMin", spec.tip_mesh_size_m)
            f.setNumber(ft, "SizeMax", spec.mesh_size_m)
            f.setNumber(ft, "DistMin", 0.1 * h)
            f.setNumber(ft, "DistMax", 0.6 * h)
            f.setAsBackgroundMesh(ft)
            gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)
        gmsh.model.mesh.generate(3)
        gmsh.model.mesh.optimize("Netgen")
        pts, lut = node_table(gmsh)
        tets, region = [], []
        for v in all_vols:
            types, _, nodes = gmsh.model.mesh.getElements(3, v)
            for t, nd in zip(types, nodes):
                if t != 4:
                    raise RuntimeError(f"unexpected element type {t} in volume {v}")
                tt = lut[nd.astype(np.int64)].reshape(-1, 4)
                tets.append(tt)
                region.append(np.full(len(tt), region_of_vol[v]))
        tets = np.vstack(tets)
        region = np.concatenate(region)
        surfaces = {"foot_top": surface_triangles(gmsh, foot_top, lut),
                    "contact": surface_triangles(gmsh, contact, lut)}
        for k in range(3):
            surfaces[f"stud_{k}"] = surface_triangles(gmsh, stud_faces[k], lut)
    # drop nodes not used by tets (gmsh keeps geometry-vertex nodes of all entities)
    used, inv = np.unique(tets.ravel(), return_inverse=True)
    remap = np.full(len(pts), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    pts = pts[used]
    tets = inv.reshape(-1, 4)
    neg = tet_volumes(pts, tets) < 0
    tets[neg] = tets[neg][:, [0, 2, 1, 3]]
    for name, tri in surfaces.items():
        surfaces[name] = _orient_boundary(pts, tets, remap[tri])
    return VolumeMesh(pts, tets, region, region_names, surfaces)


def _orient_boundary(pts, tets, tri):
    """Orient boundary triangles outward using the tet that owns each face."""
    from .mesh import boundary_triangles
    bt = boundary_triangles(tets)
    key = {tuple(sorted(t)): t for t in bt.tolist()}
    out = np.array([key[tuple(sorted(t))] for t in tri.tolist()], dtype=np.int64)
    return out.reshape(-1, 3)


def funnel_surface(outlet_radius_m: float, top_radius_m: float, height_m: float, z_outlet_m: float,
                   segments: int = 48, rings: int = 8) -> SurfaceMesh:
    """Open conical funnel (a frustum's lateral surface, both ends open), axis z, outlet at
    ``z_outlet_m``; normals point inward (towards the axis, where the infill flows).  Plain
    numpy: a parametric surface needs no CAD kernel."""
    th = 2.0 * math.pi * np.arange(segments) / segments
    pts = []
    for k in range(rings + 1):
        f = k / rings
        r = outlet_radius_m + f * (top_radius_m - outlet_radius_m)
        z = z_outlet_m + f * height_m
        pts.append(np.column_stack([r * np.cos(th), r * np.sin(th), np.full(segments, z)]))
    pts = np.vstack(pts)
    tris = []
    for k in range(rings):
        for j in range(segments):
            a = k * segments + j
            b = k * segments + (j + 1) % segments
            c, d = a + segments, b + segments
            tris += [[a, c, b], [b, c, d]]
    m = SurfaceMesh(pts, np.array(tris))
    n = np.cross(pts[m.triangles[:, 1]] - pts[m.triangles[:, 0]], pts[m.triangles[:, 2]] - pts[m.triangles[:, 0]])
    c = pts[m.triangles].mean(axis=1)
    flip = np.einsum("ij,ij->i", n[:, :2], -c[:, :2]) < 0
    m.triangles[flip] = m.triangles[flip][:, ::-1]
    return m


def floor_surface(size_m: float, z_m: float = 0.0) -> SurfaceMesh:
    """A square floor of side ``size_m`` centred on the z axis, two triangles, normal +z."""
    h = size_m / 2.0
    p = np.array([[-h, -h, z_m], [h, -h, z_m], [h, h, z_m], [-h, h, z_m]])
    return SurfaceMesh(p, np.array([[0, 1, 2], [0, 2, 3]]))


def faceted_stud_surface(shape: str, facets: int = 32, turn_deg: float = 0.0, **dims_kw) -> SurfaceMesh:
    """The fewest triangles that represent a stud's faceted surface exactly (plain numpy):
    side faces as two triangles each, caps as fans from their centre.  Round studs are
    equal-area ``facets``-gon frustums (exact volume); square, hex, wedge and cross are
    polyhedra already.  What a DEM wall needs: planar faces need no refinement there, and
    every triangle costs contact-candidate work.  Tip at z = 0, wide end at z = h."""
    if shape == "bladed":
        raise ValueError("bladed studs have curved ends: use stud_surface (gmsh) for them")
    d = stud_dims(shape, **dims_kw)
    h = d.height_m
    if shape == "round":
        tip = equal_area_polygon(d.params["tip_radius_m"], facets)
        base = equal_area_polygon(d.params["base_radius_m"], facets)
    elif shape == "cross":
        tip = base = d.tip_polygon()
    else:
        tip, base = d.tip_polygon(), d.base_polygon()
    pts = [np.column_stack([base, np.full(len(base), h)])]
    nb = len(base)
    tris = []
    if len(tip) == 2:  # wedge: an edge on top of a rectangle (-b,-a),(b,-a),(b,a),(-b,a)
        pts.append(np.column_stack([tip, np.zeros(2)]))
        e0, e1 = nb, nb + 1
        tris += [[0, 1, 2], [0, 2, 3]]                 # base
        tris += [[0, e0, 1]]                            # y = -a end
        tris += [[1, e0, e1], [1, e1, 2]]               # +x side
        tris += [[2, e1, 3]]                            # y = +a end
        tris += [[3, e1, e0], [3, e0, 0]]               # -x side
    else:
        pts.append(np.column_stack([tip, np.zeros(len(tip))]))
        nt = len(tip)
        pts.append(np.array([[0.0, 0.0, h], [0.0, 0.0, 0.0]]))
        cb, ct = nb + nt, nb + nt + 1
        for k in range(nb):
            a, b = k, (k + 1) % nb
            ta, tb = nb + k, nb + (k + 1) % nt
            tris += [[a, b, tb], [a, tb, ta]]
            tris += [[cb, b, a], [ct, ta, tb]]
    p = np.vstack(pts)
    if turn_deg:
        c, s_ = math.cos(math.radians(turn_deg)), math.sin(math.radians(turn_deg))
        p = p @ np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1]]).T
    tri = orient_outward(p, np.array(tris))
    return SurfaceMesh(p, tri)
