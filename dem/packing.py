"""Packings: random dense packing in a box region, gravity settling, bed-top measurement.

* :func:`random_positions` - random sequential addition (RSA) of non-overlapping
  centres at a reduced radius, reproducible from a seed.
* :func:`grow_pack` - the radius-growth method (Lubachevsky-Stillinger style, done
  with the DEM itself): RSA at half size, then radii grow in stages to full size with
  frictionless contacts, no gravity and heavy damping inside the region's six walls.
* :func:`settle` - gravity settling until the kinetic energy per sphere falls below
  a threshold (or a step cap), as the thesis's 8000 settling steps.
* :func:`bed_top` - the bed surface height as a levelling probe sees it.
* :func:`strike_off` - the grains a straightedge drawn across the box removes to level a
  settled bed to a chosen top.
* :func:`first_hit` / :func:`strike_off_surface` - the real surface (where a vertical line
  first meets a grain) and a strike-off per zone that levels it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from geometry.mesh import SurfaceMesh

from .grains import GrainSizes
from .materials import FrictMat


def region_box_mesh(lo, hi) -> SurfaceMesh:
    """Closed box [lo, hi] as 12 triangles with normals pointing inward."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    p = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
                  [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], dtype=float)
    outward = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                        [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]])
    return SurfaceMesh(p, outward[:, ::-1].copy())


def random_positions(lo, hi, radius, n: int, seed: int, max_tries: int = 200, inner=None,
                     zone_radius_m: float = 0.0, zone_travel_xy_m=(0.0, 0.0)) -> np.ndarray:
    """``n`` non-overlapping centres of spheres of ``radius`` (a number, or one radius per
    sphere, placed in that order: largest first packs best) inside [lo, hi] (RSA), reproducible
    from ``seed``.  With ``inner`` (a
    mask per sphere) and ``zone_radius_m``: the centres of the inner spheres lie within
    ``zone_radius_m`` of the z axis (of the segment from it to ``zone_travel_xy_m`` [m]: a
    push's path, :func:`path_distance`), the others' outside it (a graded bed's zones).
    Raises ValueError if the region cannot take them."""
    rng = np.random.default_rng(seed)
    zoned = inner is not None
    R2 = zone_radius_m * zone_radius_m
    tx, ty = float(zone_travel_xy_m[0]), float(zone_travel_xy_m[1])
    T2 = tx * tx + ty * ty
    radii = np.broadcast_to(np.asarray(radius, float), (n,))
    rmax = float(radii.max()) if n else 0.0
    lo = np.asarray(lo, float)
    hi = np.asarray(hi, float)
    lo_c, hi_c = lo + rmax, hi - rmax  # where the largest sphere's centre may lie (the grid's extent)
    if np.any(hi_c <= lo_c):
        raise ValueError("region is thinner than one sphere")
    cell = 2.0 * rmax
    dims = np.maximum(1, np.ceil((hi_c - lo_c) / cell).astype(int))
    grid: dict[tuple, list[int]] = {}
    pts = np.empty((n, 3))
    k = 0
    tries = 0
    r_at, z_at = None, False
    while k < n:
        r = radii[k]
        zin = bool(inner[k]) if zoned else False
        if r != r_at or zin != z_at:  # the bounds of this radius's centres (once for equal spheres)
            lo_k, hi_k, r_at, z_at = lo + r, hi - r, r, zin
            if zin:  # the inner zone's bounding box
                lo_k = np.array([max(lo_k[0], min(0.0, tx) - zone_radius_m),
                                 max(lo_k[1], min(0.0, ty) - zone_radius_m), lo_k[2]])
                hi_k = np.array([min(hi_k[0], max(0.0, tx) + zone_radius_m),
                                 min(hi_k[1], max(0.0, ty) + zone_radius_m), hi_k[2]])
        c = lo_k + rng.random(3) * (hi_k - lo_k)
        if zoned:
            # the nearest point of the path (the origin for a rotation: the same test as before)
            f = min(1.0, max(0.0, (c[0] * tx + c[1] * ty) / T2)) if T2 > 0.0 else 0.0
            ex, ey = c[0] - f * tx, c[1] - f * ty
        if zoned and (ex * ex + ey * ey < R2) != zin:
            tries += 1
            if tries > max_tries * 50:
                raise ValueError(f"could only place {k} of {n} spheres in the region")
            continue
        key = tuple(np.minimum(np.maximum(((c - lo_c) / cell).astype(int), 0), dims - 1))
        ok = True
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for dz in (-1, 0, 1):
                    for j in grid.get((key[0] + dx, key[1] + dy, key[2] + dz), ()):
                        if np.sum((pts[j] - c) ** 2) < (r + radii[j]) * (r + radii[j]):
                            ok = False
                            break
                    if not ok:
                        break
                if not ok:
                    break
            if not ok:
                break
        if ok:
            pts[k] = c
            grid.setdefault(key, []).append(k)
            k += 1
            tries = 0
        else:
            tries += 1
            if tries > max_tries * 50:
                raise ValueError(f"could only place {k} of {n} spheres in the region")
    return pts


def spatial_order(pts, cell_m: float) -> np.ndarray:
    """The permutation that numbers the points ``pts`` (n, 3) [m] in Morton (Z-curve) order
    of the cubic cells of side ``cell_m`` [m] they lie in: points near in space come near in
    the arrays (what LAMMPS's ``atom_modify sort`` keeps up).  Ties keep their order."""
    pts = np.asarray(pts, float)
    if len(pts) == 0:
        return np.zeros(0, dtype=np.int64)
    c = np.floor((pts - pts.min(0)) / cell_m).astype(np.int64)
    key = np.zeros(len(pts), dtype=np.int64)
    for bit in range(21):
        for d in range(3):
            key |= ((c[:, d] >> bit) & 1) << (3 * bit + d)
    return np.argsort(key, kind="stable")


def grow_pack(lo, hi, radius: float, fraction: float, seed: int, material: FrictMat,
              stages: int = 12, steps_per_stage: int = 400, progress=None):
    """Random dense packing of equal spheres in the box [lo, hi] by radius growth
    (:func:`grow_pack_grains` with one radius).  Returns (centres (n, 3), achieved fraction)."""
    pts, _, frac = grow_pack_grains(lo, hi, GrainSizes(radius_m=radius), fraction, seed, material, stages,
                                    steps_per_stage, progress)
    return pts, frac


def grow_pack_grains(lo, hi, grains: GrainSizes, fraction: float, seed: int, material: FrictMat,
                     stages: int = 12, steps_per_stage: int = 400, progress=None, governor=None):
    """Random dense packing of ``grains`` in the box [lo, hi] by radius growth.

    ``fraction``: target solid fraction (the number of spheres is fraction V over the
    grains' mean volume; their radii drawn from ``seed``, largest first).  RSA at half size,
    the spheres then numbered in Morton order (:func:`spatial_order`),
    then the radii grow in ``stages`` to full size with frictionless contacts, no gravity
    and heavy damping inside the region's six walls.  ``governor``: a
    :class:`dem.jit.ThreadGovernor` that picks each stage's thread count (the result does not
    depend on it).  Returns (centres (n, 3), radii (n,), achieved fraction)."""
    lo = np.asarray(lo, float)
    hi = np.asarray(hi, float)
    vol = float(np.prod(hi - lo))
    n = grains.count_for(vol, fraction)
    radius = grains.radius_m if grains.monodisperse else grains.sample_radii(n, seed)
    s0 = 0.5
    pts = random_positions(lo, hi, s0 * radius, n, seed)
    # numbered along a Morton curve, so that neighbours in space sit near one another in the
    # arrays: the same bed runs 2-2.6x faster than numbered at random (docs/performance.md);
    # the grains barely move after growth and settling, so the order lasts the run
    order = spatial_order(pts, 2.0 * grains.r_max)
    pts = pts[order]
    if not grains.monodisperse:
        radius = np.asarray(radius, float)[order]
    sc = _grow(lo, hi, pts, radius, s0, grains.r_min, material, stages, steps_per_stage, progress, governor)
    radii = np.broadcast_to(np.asarray(radius, float), (n,)).copy()
    return sc.pos.copy(), radii, _solid_volume(grains, radii) / vol


def _grow(lo, hi, pts, radius, s0: float, r_min: float, material: FrictMat, stages: int, steps_per_stage: int,
          progress=None, governor=None, before_stage=None):
    """The radius growth of :func:`grow_pack_grains`: spheres at ``pts`` of ``s0`` x ``radius``
    in the region's six walls, frictionless, no gravity, heavily damped, grown in ``stages`` to
    full size (each stage's steps, then the velocities zeroed) and relaxed for one stage more.
    ``before_stage(scene, s)`` runs before each stage's radii are set (a graded bed moves its
    centres back into their zones there).  Returns the scene."""
    from .scene import Scene
    sc = Scene(gravity_m_s2=(0, 0, 0), damping=0.7)
    slick = FrictMat(material.young_Pa, material.poisson, material.density_kg_m3, 0.0, name="packing")
    m = sc.add_material(slick)
    sc.add_wall(region_box_mesh(lo, hi), m, name="region")
    sc.add_spheres(pts, s0 * radius, m)
    sc.set_time_step(0.2 * sc.rayleigh_time_step())
    dt_full = 0.2 * _rayleigh_for(r_min, material)
    for k in range(1, stages + 1):
        s = s0 + (1.0 - s0) * k / stages
        if before_stage is not None:
            before_stage(sc, s)
        sc.radius[:] = s * radius
        sc.invalidate_lists()
        sc.dt = min(dt_full, 0.2 * sc.rayleigh_time_step())
        _run(sc, steps_per_stage, governor)
        sc.vel[:] = 0.0
        sc.angvel[:] = 0.0
        if progress:
            progress(k, stages)
    _run(sc, steps_per_stage, governor)
    return sc


def path_distance(x, y, travel_xy=(0.0, 0.0)):
    """Horizontal distance [m] of the points (``x``, ``y``) [m] from the studs' axis over its
    path: the segment from the origin to ``travel_xy`` (a push's travel; (0, 0) for a
    rotation, whose axis stays on the z axis).  Returns (distance, foot x, foot y): the
    foot is the path's point nearest to each."""
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    tx, ty = float(travel_xy[0]), float(travel_xy[1])
    L2 = tx * tx + ty * ty
    t = np.clip((x * tx + y * ty) / L2, 0.0, 1.0) if L2 > 0.0 else np.zeros_like(x)
    fx, fy = t * tx, t * ty
    return np.hypot(x - fx, y - fy), fx, fy


@dataclass(frozen=True)
class Zones:
    """A graded bed's zones: the grains whose centres lie within ``radius_m`` [m] of the
    studs' axis over its path are the bed's own grains, those farther out are ``outer``
    (the same curve coarser, :meth:`dem.grains.GrainSizes.scaled`).  The path: the z axis
    for a rotation; for a push the segment from the z axis to ``travel_xy_m`` [m] (the
    push's travel), so that the zone is a horizontal stadium round the ground the studs
    cross, not a disk wide enough to hold it."""

    radius_m: float
    outer: GrainSizes
    travel_xy_m: tuple = (0.0, 0.0)

    def area_m2(self) -> float:
        """The zone's horizontal area [m^2] (a disk, or a stadium along the travel)."""
        return math.pi * self.radius_m ** 2 + 2.0 * self.radius_m * math.hypot(*self.travel_xy_m)

    def bounds_xy_m(self) -> tuple:
        """(x min, x max, y min, y max) [m] of the zone."""
        tx, ty = self.travel_xy_m
        R = self.radius_m
        return min(0.0, tx) - R, max(0.0, tx) + R, min(0.0, ty) - R, max(0.0, ty) + R


#: the random stream of a graded bed's outer grains' radii (the inner ones keep the seed's own)
OUTER_STREAM = 0x5134


def project_into_zones(pos, inner, zone_radius_m: float, margin_m, travel_xy_m=(0.0, 0.0)) -> int:
    """Move each centre that lies on the wrong side of the zone's boundary (the points at
    ``zone_radius_m`` from the path, :func:`path_distance`) back across it, to ``margin_m``
    (per sphere) inside its own side (away from or towards the path's nearest point, height
    kept); returns how many moved.  ``inner``: the mask of the spheres that belong inside."""
    rho, fx, fy = path_distance(pos[:, 0], pos[:, 1], travel_xy_m)
    out_in = inner & (rho > zone_radius_m - margin_m)
    in_out = ~inner & (rho < zone_radius_m + margin_m)
    for sel, target in ((out_in, zone_radius_m - margin_m), (in_out, zone_radius_m + margin_m)):
        if not sel.any():
            continue
        t = np.broadcast_to(target, rho.shape)[sel]
        r = np.maximum(rho[sel], 1e-12)
        f = t / r
        pos[sel, 0] = fx[sel] + (pos[sel, 0] - fx[sel]) * f
        pos[sel, 1] = fy[sel] + (pos[sel, 1] - fy[sel]) * f
        centre = rho[sel] < 1e-12  # a centre on the path: any direction
        if centre.any():
            k = np.nonzero(sel)[0][centre]
            pos[k, 0] = fx[k] + t[centre]
            pos[k, 1] = fy[k]
    return int(out_in.sum() + in_out.sum())


def grow_pack_zoned(lo, hi, grains: GrainSizes, zones: Zones, fraction: float, seed: int, material: FrictMat,
                    stages: int = 12, steps_per_stage: int = 400, progress=None, governor=None):
    """A graded bed's packing in the region [lo, hi]: ``grains`` within ``zones.radius_m`` of
    the z axis, ``zones.outer`` farther out, grown together as one packing.

    Each zone gets the grains that fill it at ``fraction`` (the inner zone the cylinder of
    ``zones.radius_m``, the outer the rest of the region), placed at half size with their
    centres in their own zone (random sequential addition, the coarser outer grains first) and
    grown as :func:`grow_pack_grains` grows a bed, both zones at once, so that the grains of
    either press into the other's gaps at the interface as they grow: no wall and no gap between
    the zones.  Grains at half size travel several diameters while they grow, and left alone the
    zones would mix over ~16 mm; so after each stage a centre that has crossed the zone's
    cylinder is moved back to a tenth of its radius inside its own side, and the next stage's
    steps (frictionless, heavily damped) clear the overlaps that made.  The last stage is not
    followed by a move: the grains end where the frictionless relaxation leaves them (the
    interface sharp to about an outer grain's radius; docs/validation/graded-bed.md shows the
    solid fraction and coordination across it).  Returns (centres (n, 3), radii (n,), solid fraction)."""
    lo = np.asarray(lo, float)
    hi = np.asarray(hi, float)
    vol = float(np.prod(hi - lo))
    R, T = zones.radius_m, zones.travel_xy_m
    x0, x1, y0, y1 = zones.bounds_xy_m()
    if x0 < lo[0] or x1 > hi[0] or y0 < lo[1] or y1 > hi[1]:
        raise ValueError("the fine zone does not fit in the packing's region")
    v_in = zones.area_m2() * float(hi[2] - lo[2])
    n_in, n_out = grains.count_for(v_in, fraction), zones.outer.count_for(vol - v_in, fraction)
    n = n_in + n_out
    radius = np.concatenate([zones.outer.sample_radii(n_out, seed, stream=OUTER_STREAM),
                             grains.sample_radii(n_in, seed)])
    inner = np.arange(n) >= n_out
    s0 = 0.5
    pts = random_positions(lo, hi, s0 * radius, n, seed, inner=inner, zone_radius_m=R, zone_travel_xy_m=T)
    # most grains are the inner ones: their neighbours near in the arrays (Morton order)
    order = spatial_order(pts, 2.0 * grains.r_max)
    pts, radius, inner = pts[order], radius[order], inner[order]

    def into_zones(sc, s):
        if project_into_zones(sc.pos, inner, R, 0.1 * s * radius, T):
            sc.invalidate_lists()
    sc = _grow(lo, hi, pts, radius, s0, grains.r_min, material, stages, steps_per_stage, progress, governor,
               before_stage=into_zones)
    return sc.pos.copy(), radius.copy(), _solid_volume(None, radius) / vol


def cut_pack(lo, hi, radius: float, fraction: float, seed: int, material: FrictMat, margin_xy_radii: float = 2.0,
             margin_z_radii: float = 6.0, progress=None):
    """A packing of equal spheres cut out of a larger one (:func:`cut_pack_grains` with one
    radius).  Returns (centres (n, 3), solid fraction of the kept spheres over the region)."""
    pts, _, frac = cut_pack_grains(lo, hi, GrainSizes(radius_m=radius), fraction, seed, material, margin_xy_radii,
                                   margin_z_radii, progress)
    return pts, frac


def cut_pack_grains(lo, hi, grains: GrainSizes, fraction: float, seed: int, material: FrictMat,
                    margin_xy_radii: float = 2.0, margin_z_radii: float = 6.0, progress=None, governor=None,
                    zones: Zones | None = None):
    """A packing cut out of a larger one, as Yade's ``pack.randomDensePack`` does (thesis App. H):
    a random packing of solid fraction ``fraction`` is grown (:func:`grow_pack_grains`) in the region
    [lo, hi] enlarged by ``margin_xy_radii`` radii at the sides and ``margin_z_radii`` radii below
    and above (radii: the largest grain's), and the spheres lying wholly inside [lo, hi] are kept.
    The walls of the growth region layer the spheres next to them; the layering dies out within
    about three diameters, so the default vertical margin keeps a thin bed clear of it (the sides of
    the kept region are the box walls, which layer the bed anyway).  The kept spheres fill the region
    at ``fraction`` in its interior, with no layering at its faces (a cut is not a wall) and an
    emptier shell one radius deep at each face, where the spheres that crossed it were dropped.

    With the thesis's region (212.3 x 212.3 x 25 mm, r = 4 mm) Yade 2023's
    ``randomDensePack(inAlignedBox(...), spheresInCell=2732, radius=.004)`` keeps 1486 spheres,
    centres spread evenly from 4.0 to 21.0 mm in height, a solid fraction of 0.56 counted over
    the volume the centres can take (``validation/yade_crosscheck.py`` writes that packing).
    Grown to ``fraction`` = 0.54 (the growth region's walls take their share), this function
    keeps 1482, 1498 and 1499 spheres for seeds 1-3, and after the thesis's 8000 settling steps
    at 15220 kg/m3 both Yade and this DEM level the bed at 16.9 mm (Yade's own packing: 16.95 mm
    in Yade, 17.06 mm here).
    ``zones``: a graded bed (:func:`grow_pack_zoned`; the margins in the outer grains' radii).
    Returns (centres (n, 3), radii (n,), solid fraction of the kept spheres over the whole region)."""
    lo = np.asarray(lo, float)
    hi = np.asarray(hi, float)
    r_max = grains.r_max if zones is None else max(grains.r_max, zones.outer.r_max)
    m = np.array([margin_xy_radii, margin_xy_radii, margin_z_radii]) * r_max
    if zones is None:
        pts, radii, _ = grow_pack_grains(lo - m, hi + m, grains, fraction, seed, material, progress=progress,
                                         governor=governor)
    else:
        pts, radii, _ = grow_pack_zoned(lo - m, hi + m, grains, zones, fraction, seed, material, progress=progress,
                                        governor=governor)
    keep = np.all((pts >= lo + radii[:, None]) & (pts <= hi - radii[:, None]), axis=1)
    pts, radii = pts[keep], radii[keep]
    return pts, radii, _solid_volume(grains if zones is None else None, radii) / float(np.prod(hi - lo))


def _solid_volume(grains: GrainSizes | None, radii) -> float:
    if grains is not None and grains.monodisperse:  # n x one sphere's volume, as the monodisperse packings always summed it
        return len(radii) * 4.0 / 3.0 * math.pi * grains.radius_m ** 3
    return float(np.sum(4.0 / 3.0 * math.pi * np.asarray(radii) ** 3))


PACKING_HEADER = "x_m,y_m,z_m,radius_m"


def save_packing(path, pos, radius) -> None:
    """Write a packing as CSV: a header line ``x_m,y_m,z_m,radius_m``, one sphere a row [m]."""
    pos = np.asarray(pos, float)
    r = np.broadcast_to(np.asarray(radius, float), (len(pos),))
    np.savetxt(path, np.column_stack([pos, r]), delimiter=",", header=PACKING_HEADER, comments="", fmt="%.9e")


def load_packing(path):
    """Read a packing written by :func:`save_packing`: a header line naming the columns
    ``x_m``, ``y_m``, ``z_m``, ``radius_m`` (any order; ``#`` comment lines before it are
    skipped), then one sphere a row [m], z up.  Returns (centres (n, 3), radii (n,));
    raises ValueError naming the line and what is wrong with it."""
    names = PACKING_HEADER.split(",")
    rows, cols = [], None
    with open(path, encoding="utf-8") as f:
        for k, line in enumerate(f, 1):
            t = line.strip()
            if not t or t.startswith("#"):
                continue
            parts = [x.strip() for x in t.replace(";", ",").split(",")]
            if cols is None:
                if sorted(parts) != sorted(names):
                    raise ValueError(f"line {k}: the header must name the columns {PACKING_HEADER} "
                                     f"(got {t[:60]!r})")
                cols = [parts.index(n) for n in names]
                continue
            if len(parts) != len(names):
                raise ValueError(f"line {k}: {len(parts)} values, expected {len(names)} ({PACKING_HEADER})")
            try:
                vals = [float(parts[c]) for c in cols]
            except ValueError:
                raise ValueError(f"line {k}: not four numbers: {t[:60]!r}") from None
            if not all(math.isfinite(v) for v in vals):
                raise ValueError(f"line {k}: every value must be finite: {t[:60]!r}")
            if not vals[3] > 0:
                raise ValueError(f"line {k}: radii must be > 0: {t[:60]!r}")
            rows.append(vals)
    if cols is None or not rows:
        raise ValueError("no spheres")
    a = np.array(rows)
    return a[:, :3].copy(), a[:, 3].copy()


#: the largest overlap of two spheres of a packing file, as a fraction of the smaller radius:
#: a settled DEM packing overlaps by ~1e-3 r; more is a packing that would explode
MAX_OVERLAP_FRACTION = 0.05


def packing_defects(pos, radius, box_inside_m: float, wall_height_m: float,
                    max_overlap_fraction: float = MAX_OVERLAP_FRACTION) -> str | None:
    """What is wrong with a packing for a box of inside width ``box_inside_m`` centred on
    the z axis, floor at z = 0, walls ``wall_height_m`` high (one line naming the first
    offending sphere or pair, numbered from 1 as the file's data rows), or None."""
    from scipy.spatial import cKDTree
    pos = np.asarray(pos, float)
    radius = np.asarray(radius, float)
    half = box_inside_m / 2
    tol = 1e-9
    outside = (np.abs(pos[:, :2]) + radius[:, None] > half + tol).any(axis=1) | (pos[:, 2] - radius < -tol)
    if outside.any():
        k = int(np.argmax(outside))
        return f"sphere {k + 1} at {pos[k].round(5).tolist()} m (radius {radius[k]:.4g}) does not lie inside the box"
    above = pos[:, 2] + radius > wall_height_m + tol
    if above.any():
        k = int(np.argmax(above))
        return (f"sphere {k + 1} at {pos[k].round(5).tolist()} m (radius {radius[k]:.4g}) reaches above the box "
                f"walls ({wall_height_m} m)")
    tree = cKDTree(pos)
    pairs = tree.query_pairs(2.0 * float(radius.max()), output_type="ndarray")
    if len(pairs):
        i, j = pairs[:, 0], pairs[:, 1]
        d = np.linalg.norm(pos[i] - pos[j], axis=1)
        rmin = np.minimum(radius[i], radius[j])
        ov = (radius[i] + radius[j] - d) / rmin
        bad = np.nonzero(ov > max_overlap_fraction)[0]
        if len(bad):
            b = bad[np.lexsort((j[bad], i[bad]))[0]]
            a, c = sorted((int(i[b]) + 1, int(j[b]) + 1))
            if d[b] < 1e-12 * rmin[b]:
                return f"spheres {a} and {c} are the same sphere (duplicated at {pos[i[b]].round(5).tolist()} m)"
            return (f"spheres {a} and {c} overlap by {ov[b]:.3g} of the smaller radius (at most "
                    f"{max_overlap_fraction} allowed)")
    return None


def _rayleigh_for(radius, mat: FrictMat):
    from .materials import rayleigh_time_step
    return rayleigh_time_step(radius, mat.density_kg_m3, mat.young_Pa, mat.poisson)


def _run(scene, steps: int, governor=None):
    """``scene.run(steps)``, on the thread count ``governor`` picks when one is given."""
    if governor is None:
        scene.run(steps)
    else:
        governor.run(scene, steps)


def run_until(scene, max_steps: int, stop, progress=None, chunk: int = 500, min_steps: int = 0,
              governor=None, on_chunk=None):
    """Run ``scene`` in chunks of ``chunk`` steps until ``stop(scene)`` holds (asked after each
    chunk, once ``min_steps`` are done) or ``max_steps``; ``progress(steps_done)`` after each
    chunk; ``governor`` (a :class:`dem.jit.ThreadGovernor`) picks each chunk's thread count.
    Returns (steps run, whether ``stop`` held)."""
    done = 0
    while done < max_steps:
        k = min(chunk, max_steps - done)
        _run(scene, k, governor)
        done += k
        if progress:
            progress(done)
        if done >= min_steps and stop(scene):
            return done, True
        if on_chunk is not None and done < max_steps:  # (a caller's checkpoint of the state going on)
            on_chunk(scene, done)
    return done, False


def settle(scene, ke_per_sphere_J: float, max_steps: int, min_steps: int = 0, chunk: int = 500,
           progress=None, governor=None, on_chunk=None) -> int:
    """Run ``scene`` until its kinetic energy per sphere is below ``ke_per_sphere_J``
    (checked every ``chunk`` steps, at least ``min_steps``), at most ``max_steps``
    (:func:`run_until`; ``on_chunk(scene, steps done)`` after each chunk it goes on from).
    Returns the steps run."""
    return run_until(scene, max_steps, lambda s: s.kinetic_energy() / s.n_spheres < ke_per_sphere_J, progress,
                     chunk, min_steps, governor, on_chunk)[0]


def volume_below(pos, radius, z_m: float, floor_m: float = 0.0) -> float:
    """Solid volume of the spheres between ``floor_m`` and the plane ``z = z_m`` [m3]: a
    sphere cut by the plane counts the part below it (sphere minus the cap above:
    pi h^2 (3 r - h) / 3 for a cap of height h)."""
    z = np.asarray(pos, float)[:, 2]
    r = np.broadcast_to(np.asarray(radius, float), z.shape)
    h = np.clip(z + r - z_m, 0.0, 2.0 * r)           # the part above the plane
    above = np.pi * h * h * (3.0 * r - h) / 3.0
    full = 4.0 / 3.0 * np.pi * r**3
    return float(np.sum(full - above)) if z_m > floor_m else 0.0


def bed_top(pos, radius, lo_xy, hi_xy, cell: float | None = None, margin: float | None = None) -> float:
    """Height of the bed surface [m]: the mean over a grid of xy cells (size 2 r_max,
    ``margin`` away from the walls) of the highest sphere top (z + r) in each cell;
    what a levelling probe dragged over the bed would read."""
    r = float(np.max(radius))
    cell = cell or 2.0 * r
    margin = 2.0 * r if margin is None else margin
    lo = np.asarray(lo_xy, float) + margin
    hi = np.asarray(hi_xy, float) - margin
    top = pos[:, 2] + radius
    inside = np.all((pos[:, :2] >= lo) & (pos[:, :2] < hi), axis=1)
    ij = np.floor((pos[inside, :2] - lo) / cell).astype(int)
    dims = np.maximum(1, np.floor((hi - lo) / cell).astype(int))
    ok = np.all(ij < dims, axis=1)
    key = ij[ok, 0] * dims[1] + ij[ok, 1]
    best = np.full(dims[0] * dims[1], -np.inf)
    np.maximum.at(best, key, top[inside][ok])
    best = best[np.isfinite(best)]
    return float(best.mean())


def strike_off(pos, radius, lo_xy, hi_xy, top_m: float, tol_m: float = 1e-7) -> np.ndarray:
    """Mask of the grains a straightedge removes to level a settled bed to ``top_m`` [m].

    A screed drawn across the box at height H drags along the grains whose centres stand
    above it and rides over the others, so the grains kept are those with centre z <= H.
    H is found by bisection so that the kept bed's :func:`bed_top` (what a levelling probe
    reads) is ``top_m`` to within the step one grain makes: the probe reads the same top at
    every grain size and fill.  Raises ValueError when the bed's own top is below ``top_m``
    (nothing to strike off: the fill is too shallow)."""
    pos = np.asarray(pos, float)
    r = np.broadcast_to(np.asarray(radius, float), (len(pos),))
    have = bed_top(pos, r, lo_xy, hi_xy)
    if have < top_m:
        raise ValueError(f"the settled bed's top {have * 1e3:.3f} mm is below the level {top_m * 1e3:.3f} mm")
    z = pos[:, 2]

    def top_below(h):
        keep = z <= h
        return bed_top(pos[keep], r[keep], lo_xy, hi_xy) if keep.any() else -np.inf

    lo, hi = top_m - 2.0 * float(r.max()), float(z.max())
    if top_below(lo) > top_m:  # even a cut a grain below the level leaves a higher top (cannot happen
        lo = float(z.min())    # for a bed of spheres, kept as a guard)
    return z > _highest_cut(top_below, top_m, lo, hi, tol_m)


def _highest_cut(level_below, top_m: float, lo: float, hi: float, tol_m: float) -> float:
    """Bisection for the strike height H in [lo, hi] [m] (``level_below(lo) <= top_m``) at
    which ``level_below(H)``, the level a strike at H leaves (non-decreasing in H), is still at
    most ``top_m``, to ``tol_m``."""
    while hi - lo > tol_m:
        mid = 0.5 * (lo + hi)
        if level_below(mid) > top_m:
            hi = mid
        else:
            lo = mid
    return lo


def _cover_pairs(pos, radius, pts):
    """Every (point, grain) pair of a vertical line down an xy point of ``pts`` [m] that
    passes through a grain, with the height [m] where it enters that grain: (point index,
    grain index, height) arrays."""
    from scipy.spatial import cKDTree
    pts = np.asarray(pts, float).reshape(-1, 2)
    if len(pos) == 0 or len(pts) == 0:
        e = np.zeros(0, dtype=np.int64)
        return e, e, np.zeros(0)
    lists = cKDTree(pos[:, :2]).query_ball_point(pts, float(radius.max()))
    n = np.fromiter(map(len, lists), dtype=np.int64, count=len(pts))
    pi = np.repeat(np.arange(len(pts)), n)
    gi = np.fromiter((j for nb in lists for j in nb), dtype=np.int64, count=int(n.sum()))
    d2 = ((pos[gi, :2] - pts[pi]) ** 2).sum(axis=1)
    ok = d2 < radius[gi] ** 2
    pi, gi = pi[ok], gi[ok]
    return pi, gi, pos[gi, 2] + np.sqrt(radius[gi] ** 2 - d2[ok])


def _highest(pi, h, n_points: int) -> np.ndarray:
    best = np.full(n_points, -np.inf)
    np.maximum.at(best, pi, h)
    best[~np.isfinite(best)] = np.nan
    return best


def first_hit(pos, radius, pts) -> np.ndarray:
    """Height [m] at which a vertical line down each xy point of ``pts`` [m] first meets a
    grain (nan where it meets none): the bed's real surface there."""
    pos = np.asarray(pos, float)
    r = np.broadcast_to(np.asarray(radius, float), (len(pos),))
    pi, _, h = _cover_pairs(pos, r, pts)
    return _highest(pi, h, len(np.asarray(pts).reshape(-1, 2)))


def strike_off_surface(pos, radius, zone_of, zone_points, top_m: float, tol_m: float = 1e-7) -> np.ndarray:
    """Mask of the grains a straightedge removes to level each zone's real surface to
    ``top_m`` [m].

    Zone k (the grains with ``zone_of == k``) is struck at its own height H_k (its grains
    with centre z <= H_k kept, as :func:`strike_off`), H_k found by bisection so that the
    mean of :func:`first_hit` over ``zone_points[k]`` (xy points [m]) is ``top_m`` to within
    the step one grain makes.  A levelling probe reads the highest grain top per cell, so
    coarser grains read higher over a lower surface: struck by the probe, a graded bed's
    coarse zone and the fine zone beside it settle lower than a one-size bed.  Each zone's
    points must lie at least the largest radius inside it, so that only its own grains
    are over them.  Raises ValueError when a zone's surface with every grain kept is below
    ``top_m``."""
    pos = np.asarray(pos, float)
    r = np.broadcast_to(np.asarray(radius, float), (len(pos),))
    zone_of = np.asarray(zone_of)
    cut = np.zeros(len(pos), dtype=bool)
    for k, pts in enumerate(zone_points):
        mine = np.nonzero(zone_of == k)[0]
        pts = np.asarray(pts, float).reshape(-1, 2)
        if len(mine) == 0 or len(pts) == 0:
            continue
        # only grains near the top can be the first a line meets after a cut near top_m
        near = mine[pos[mine, 2] + r[mine] > top_m - 6.0 * float(r.max())]
        pi, gi, h = _cover_pairs(pos[near], r[near], pts)
        zc = pos[near, 2][gi]

        def surface(H):
            keep = zc <= H
            return float(np.nanmean(_highest(pi[keep], h[keep], len(pts)))) if keep.any() else -np.inf

        have = surface(np.inf)
        if have < top_m:
            raise ValueError(f"zone {k}'s settled surface {have * 1e3:.3f} mm is below the level {top_m * 1e3:.3f} mm")
        lo, hi = top_m - 2.0 * float(r.max()), float(zc.max())
        while surface(lo) > top_m:
            lo -= 2.0 * float(r.max())
        cut[mine] = pos[mine, 2] > _highest_cut(surface, top_m, lo, hi, tol_m)
    return cut
