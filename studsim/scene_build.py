"""A case's DEM scene from its config: materials, the box, the grass, the settled bed, the
time step, the studs' start height.

The thesis's set-up (section 3.3, Appendices H and J): spheres packed in the box from the
floor (or from the tuft tops, with grass) to ``bed.fill_height_m`` and settled under
gravity; the stud wall placed with its tips at the settled bed top, a set height, or
lowered until the first sphere touches.  The stud wall itself comes from the run's driver
(:mod:`coupling.driver`).
"""
from __future__ import annotations

import math

import numpy as np

from dem.materials import rayleigh_time_step
from dem.packing import (bed_top, cut_pack_grains, first_hit, grow_pack_grains, grow_pack_zoned, load_packing, path_distance,
                         settle, strike_off, strike_off_surface, volume_below)
from dem.scene import Scene
from geometry.builders import box_surface

from .errors import UserError
from .specs import fibre_set, grains, material, radius_bounds, zones

#: material ids of every case scene, in the order :func:`base_scene` adds them
INFILL, STEEL, FIBRE = 0, 1, 2


def time_step_for(scene: Scene, cfg, wall_speed_m_s: float) -> tuple[float, str]:
    """(dt [s], what set it): min(``solver.time_step_factor`` x Rayleigh, the wall-travel
    limit ``solver.wall_travel_fraction`` x the smallest radius / wall speed); refuses a dt
    above the critical step of the stiffest contact present."""
    s = cfg["solver"]
    if scene.n_spheres:
        dt_r = s["time_step_factor"] * scene.rayleigh_time_step()
        rmin = float(scene.radius.min())
    else:  # bare fibres: the step the infill would have (same sub-cycling as a grass+infill run)
        m = cfg["materials"]["infill"]
        rmin = grains(cfg).r_min
        dt_r = s["time_step_factor"] * rayleigh_time_step(np.array([rmin]), np.array([m["density_kg_m3"]]),
                                                           np.array([m["young_Pa"]]), np.array([m["poisson"]]))
    cut = cfg["bed"]["fines_mass_scaling_radius_m"]
    reason = (f"{s['time_step_factor']} x Rayleigh time step (smallest grain, r = {rmin * 1e3:.4g} mm"
              + (f"; grains below r = {cut * 1e3:.4g} mm density-scaled to its step)" if cut > rmin else ")"))
    dt = dt_r
    if wall_speed_m_s > 0:
        dt_w = s["wall_travel_fraction"] * rmin / wall_speed_m_s
        if dt_w < dt:
            dt = dt_w
            reason = (f"wall travel: {wall_speed_m_s:.4g} m/s may move {s['wall_travel_fraction']} "
                      f"of the smallest radius per step")
    crit, who = scene.critical_time_step()
    if dt > crit:
        raise UserError(f"solver.time_step_factor = {s['time_step_factor']}: dt {dt:.4g} s is above the "
                        f"critical step {crit:.4g} s of {who}; largest safe dt is {crit:.4g} s")
    return dt, reason


def domain_of(cfg):
    """The box interior grown by two radii (top: the wall height plus two radii): a sphere
    thrown out of it is frozen and counted lost (reported in the summary)."""
    b = cfg["bed"]
    m = 2.0 * radius_bounds(cfg)[1]
    h = b["box_inside_m"] / 2 + m
    return (np.array([-h, -h, -m]), np.array([h, h, b["box_wall_height_m"] + m]))


def base_scene(cfg) -> Scene:
    """The scene before the bed: materials (:data:`INFILL`, :data:`STEEL`, :data:`FIBRE`
    with grass), the box, the grass (``grass.mode`` rigid or flexible), the domain."""
    b, s = cfg["bed"], cfg["solver"]
    scene = Scene(damping=s["damping"], skin_fraction=s["skin_fraction"])
    scene.add_material(material(cfg, "infill"))
    ms = scene.add_material(material(cfg, "steel"))
    scene.add_wall(box_surface(b["box_inside_m"], b["box_wall_height_m"]), ms, name="box")
    g = cfg["grass"]
    if g["mode"] != "none":
        mf = scene.add_material(material(cfg, "fibre"))
        pair = cfg["material_pairs"]["fibre_steel_friction_deg"]
        if pair >= 0:  # -1: the min rule
            scene.set_pair_friction(mf, ms, pair)
        scene.add_fibres(fibre_set(cfg, mf), max_substeps=int(g["max_substeps"]))
    scene.domain = domain_of(cfg)
    return scene


def resume_bed(cfg, state: dict, done: int, frac: float, progress=None, governor=None, on_chunk=None):
    """Continue a bed's settling from a settle checkpoint (``state``: the scene's
    :meth:`~dem.scene.Scene.to_state` after ``done`` settling steps): the same
    (scene, bed top, settle steps, packing fraction) as :func:`build_bed` gives, to the bit
    (the settling goes on in the same chunks)."""
    b, s = cfg["bed"], cfg["solver"]
    L = b["box_inside_m"]
    scene = base_scene(cfg).from_state(state)
    scene.set_time_step(scene.dt)
    n = done + settle(scene, s["settle_ke_per_sphere_J"], s["settle_steps_max"] - done,
                      max(0, s["settle_steps_min"] - done), progress=_offset(progress, done), governor=governor,
                      on_chunk=_offset(_with_fraction(on_chunk, frac), done))
    return (scene, *level_bed(scene, cfg, n, governor), frac)


def _offset(f, done):
    """A per-chunk callback told the steps since the start of the settling, not of this call."""
    if f is None:
        return None
    return lambda *a: f(*a[:-1], a[-1] + done)


def _with_fraction(on_chunk, frac):
    """``on_chunk(scene, steps, packing fraction)`` as the settling calls it: (scene, steps)."""
    return None if on_chunk is None else (lambda sc, k: on_chunk(sc, k, frac))


def build_bed(cfg, progress=None, src: str = "config", governor=None, on_chunk=None):
    """Packed and settled bed: (scene, bed top [m], settle steps, packing fraction).
    ``on_chunk(scene, steps done, packing fraction)`` after each settling chunk (a run's settle
    checkpoint, :func:`resume_bed`).

    With grass the infill is packed above the tufts (from ``grass.height_m`` +
    ``grass.infill_gap_m``, ``bed.fill_height_m`` thick) and settles into them, as App. J.
    ``progress(steps)`` is called while it settles; ``src`` names the case in errors;
    ``governor`` (a :class:`dem.jit.ThreadGovernor`) picks the thread count of each chunk of the
    growth and the settling (the bed does not depend on it)."""
    b, s, g = cfg["bed"], cfg["solver"], cfg["grass"]
    L = b["box_inside_m"]
    scene = base_scene(cfg)
    z0 = g["height_m"] + g["infill_gap_m"] if g["mode"] != "none" else 0.0
    if g["mode"] != "none" and not g["infill"]:  # bare fibres: the tuft tops are the "bed"
        dt, _ = time_step_for(scene, cfg, 0.0)
        scene.set_time_step(dt)
        return scene, g["height_m"], 0, 0.0
    if b["packing"] == "file":
        pts, radii = load_packing(b["packing_file"])
        frac = float(np.sum(4.0 / 3.0 * math.pi * radii**3)) / (L * L * b["fill_height_m"])
    else:
        gs = grains(cfg, src)
        zn = zones(cfg, src)
        region = ((-L / 2, -L / 2, z0), (L / 2, L / 2, z0 + b["fill_height_m"]))
        args = (b["packing_fraction"], s["seed"], scene.materials[INFILL])
        if b["packing"] == "cut":
            pts, radii, frac = cut_pack_grains(*region, gs, *args, governor=governor, zones=zn)
        elif zn is not None:
            pts, radii, frac = grow_pack_zoned(*region, gs, zn, *args, governor=governor)
        else:
            pts, radii, frac = grow_pack_grains(*region, gs, *args, governor=governor)
        if gs.monodisperse and zn is None:
            radii = gs.radius_m
    from .preflight import check_bed_depth
    vol = float(np.sum(4.0 / 3.0 * math.pi * np.broadcast_to(radii, (len(pts),)) ** 3))
    check_bed_depth(cfg, src, vol, z0)
    scene.add_spheres(pts, radii, INFILL)
    scale_fines(scene, b["fines_mass_scaling_radius_m"])
    dt, _ = time_step_for(scene, cfg, 0.0)
    scene.set_time_step(dt)
    n = settle(scene, s["settle_ke_per_sphere_J"], s["settle_steps_max"], s["settle_steps_min"],
               progress=progress, governor=governor, on_chunk=_with_fraction(on_chunk, frac))
    return (scene, *level_bed(scene, cfg, n, governor, src), frac)


def level_bed(scene, cfg, steps: int, governor=None, src: str = "config"):
    """(bed top [m], settle steps) of a settled bed.  With ``bed.level_top_m`` > 0 the grains
    above it are struck off first and the bed settles again (the grains below relax under the
    lost overburden; at most ``solver.settle_steps_max`` more steps, counted in the steps
    returned).  ``bed.level_by``: "probe", a straightedge drawn across the box at the height
    that leaves a levelling probe's top of ``bed.level_top_m`` (:func:`dem.packing.strike_off`);
    "surface", each zone of the bed struck at its own height so that its real surface is
    ``bed.level_top_m`` (:func:`strike_off_by_surface`)."""
    b, s = cfg["bed"], cfg["solver"]
    L = b["box_inside_m"]
    lo, hi = (-L / 2, -L / 2), (L / 2, L / 2)
    check_settled(scene, cfg, steps, src)
    if b["level_top_m"] > 0:
        live = ~np.asarray(scene.lost, dtype=bool)
        try:
            if b["level_by"] == "surface":
                cut = strike_off_by_surface(scene.pos[live], scene.radius[live], cfg)
            else:
                cut = strike_off(scene.pos[live], scene.radius[live], lo, hi, b["level_top_m"])
        except ValueError as e:
            raise UserError(f"{src}: key 'bed.level_top_m' = {b['level_top_m']}: {e}; raise bed.fill_height_m "
                            f"(= {b['fill_height_m']})") from None
        mask = np.zeros(scene.n_spheres, dtype=bool)
        mask[np.nonzero(live)[0][cut]] = True
        scene.remove_spheres(mask)
        steps += settle(scene, s["settle_ke_per_sphere_J"], s["settle_steps_max"], 0, governor=governor)
        check_settled(scene, cfg, steps, src)
    return bed_top(scene.pos, scene.radius, lo, hi), steps


def strike_off_by_surface(pos, radius, cfg) -> np.ndarray:
    """Mask of the grains to strike off so that the real surface of each zone of the bed
    (:func:`dem.packing.strike_off_surface`) is ``bed.level_top_m``: a one-size bed is one
    zone (the box less one largest radius at its walls); a graded bed's fine zone and outer
    zone are two, each judged over the points more than one largest radius from the zones'
    border (so that only its own grains are over them), on a grid of half the smallest
    radius (at most 250 points across the box)."""
    b = cfg["bed"]
    r = np.broadcast_to(np.asarray(radius, float), (len(pos),))
    rmax, L = float(r.max()), b["box_inside_m"]
    h = max(0.5 * float(r.min()), L / 250.0)
    g = np.arange(-0.5 * L + rmax, 0.5 * L - rmax + 0.5 * h, h)
    X, Y = np.meshgrid(g, g, indexing="ij")
    pts = np.c_[X.ravel(), Y.ravel()]
    if b["fine_zone_radius_m"] > 0:
        zn = zones(cfg)
        d_pts = path_distance(pts[:, 0], pts[:, 1], zn.travel_xy_m)[0]
        zone_of = (path_distance(pos[:, 0], pos[:, 1], zn.travel_xy_m)[0] >= zn.radius_m).astype(int)
        groups = [pts[d_pts < zn.radius_m - rmax], pts[d_pts > zn.radius_m + rmax]]
    else:
        zone_of, groups = np.zeros(len(pos), dtype=int), [pts]
    return strike_off_surface(pos, r, zone_of, groups, b["level_top_m"])


def check_settled(scene, cfg, steps: int, src: str = "config"):
    """Refuse a bed that blew up while it settled: grains that left the box (a closed box
    under gravity keeps a stable packing in it) mean the time step is unstable for this bed,
    below the single contact's critical step that the preflight checks (a grain with several
    stiff contacts at once has a higher stiffness than one).  Said in one line naming the key,
    before any stud moves."""
    lost = int(np.asarray(scene.lost, dtype=bool).sum())
    if lost:
        f = cfg["solver"]["time_step_factor"]
        ke = scene.kinetic_energy() / max(scene.n_spheres, 1)
        raise UserError(f"{src}: key 'solver.time_step_factor' = {f}: the bed blew up while it settled ({lost} of "
                        f"{scene.n_spheres} grains left the box in {steps} steps, {ke:.3g} J of kinetic energy a grain "
                        "left): the time step is unstable for this packing; lower the factor (0.2 is Yade's)")


def scale_fines(scene, cut_m: float) -> dict:
    """Fines mass scaling (``bed.fines_mass_scaling_radius_m``): each grain of radius r below
    ``cut_m`` gets its density x (cut_m / r)^2, so that its Rayleigh and critical time steps
    (proportional to r sqrt(rho)) are those of a grain of ``cut_m``.  Returns what it did
    (the summary's ``grains.fines_mass_scaling``)."""
    if not cut_m > 0 or scene.n_spheres == 0:
        return {"radius_m": 0.0, "spheres_scaled": 0}
    r = scene.radius
    f = np.where(r < cut_m, (cut_m / r) ** 2, 1.0)
    scene.scale_density(f)
    return describe_fines(scene, cut_m)


def describe_fines(scene, cut_m: float) -> dict:
    """The summary's account of a density-scaled bed: the cut, how many grains are scaled, the
    largest factor, and the share of the bed's mass the scaling added."""
    ms = scene.mass_scale if len(scene.mass_scale) == scene.n_spheres else np.ones(scene.n_spheres)
    m = scene.mass
    scaled = ms != 1.0
    return {"radius_m": float(cut_m), "spheres_scaled": int(scaled.sum()),
            "largest_factor": float(ms.max()) if scene.n_spheres else 1.0,
            "added_mass_fraction": float((m - m / ms).sum() / (m / ms).sum()) if scene.n_spheres else 0.0}


def describe_zones(scene, cfg) -> dict:
    """The summary's account of a graded bed (``bed.fine_zone_radius_m``): the zone (for a push
    the travel it follows), the outer grains, and how many grains are where (centres within the
    zone's radius of the studs' axis over its path, now)."""
    zn = zones(cfg)
    live = ~np.asarray(scene.lost, dtype=bool)
    rho = path_distance(scene.pos[live, 0], scene.pos[live, 1], zn.travel_xy_m)[0]
    return {"fine_zone_radius_m": zn.radius_m, "fine_zone_travel_xy_m": list(zn.travel_xy_m),
            "fine_zone_area_m2": zn.area_m2(), "outer_coarse_graining": cfg["bed"]["outer_coarse_graining"],
            "outer": zn.outer.describe(), "spheres_within_zone": int((rho < zn.radius_m).sum()),
            "spheres_outside_zone": int((rho >= zn.radius_m).sum())}


def surface_profile(pos, radius, box_inside_m: float, ring_m: float = 0.005, spacing_m: float | None = None) -> dict:
    """The settled bed's surface height by distance from the studs' axis (the box's vertical
    centre line): over a square grid of xy points (``spacing_m``: half the smallest radius by
    default, at most 250 points across the box) the height where a vertical line down each
    point first meets a grain, averaged per annulus of ``ring_m`` out to the box's half side
    less one largest radius (the corners left out).  What the bed's top really is where the studs work and around them, unlike
    :func:`dem.packing.bed_top` (a probe's reading over cells of the largest grain's
    diameter, so higher for coarser grains).  Returns {"annulus_edges_m": [...],
    "mean_height_m": [...] (nan where no point), "points": [...]}."""
    pos = np.asarray(pos, float)
    radius = np.asarray(radius, float)
    rmax = float(radius.max())
    h = spacing_m or max(0.5 * float(radius.min()), box_inside_m / 250.0)
    half = 0.5 * box_inside_m - rmax
    # only the grains near the top can be the first a vertical line meets
    top = pos[:, 2] + radius
    near = top > np.max(top) - 6.0 * rmax
    keep = np.nonzero(near)[0]
    g = np.arange(-half, half + 0.5 * h, h)
    X, Y = np.meshgrid(g, g, indexing="ij")
    R = np.hypot(X, Y).ravel()
    pts = np.c_[X.ravel(), Y.ravel()][R < half]
    R = R[R < half]
    height = first_hit(pos[keep], radius[keep], pts)
    edges = np.arange(0.0, half + ring_m, ring_m)
    edges[-1] = min(edges[-1], half)
    mean, count = [], []
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (R >= lo) & (R < hi) & np.isfinite(height)
        mean.append(float(height[m].mean()) if m.any() else float("nan"))
        count.append(int(m.sum()))
    return {"annulus_edges_m": [float(e) for e in edges], "mean_height_m": mean, "points": count}


def settled_fraction(scene, box_inside_m: float, top_m: float, floor_m: float = 0.0) -> float:
    """Solid fraction of the settled bed below its levelled top: the spheres' volume between
    the floor and the top (cut by the top plane) over the box's volume there."""
    live = ~scene.lost
    vol = volume_below(scene.pos[live], scene.radius[live], top_m, floor_m)
    return vol / (box_inside_m**2 * (top_m - floor_m)) if top_m > floor_m else 0.0


def light_contact(scene: Scene, wall: int, z_top: float, tol_m: float = 1e-6) -> float:
    """Move ``wall`` (its tips at ``z_top``, where spheres may overlap it) up to the height at
    which it just touches the highest sphere under it (bisection to ``tol_m``); returns the
    shift [m] (the lab's "light contact", section 3.2)."""
    lo, hi = 0.0, 2.0 * float(scene.radius.max())
    scene.move_wall(wall, (0.0, 0.0, hi))
    if scene.wall_touches_spheres(wall):
        scene.move_wall(wall, (0.0, 0.0, -hi))
        return 0.0
    scene.move_wall(wall, (0.0, 0.0, -hi))
    if not scene.wall_touches_spheres(wall):
        return 0.0
    at = 0.0
    while hi - lo > tol_m:
        mid = 0.5 * (lo + hi)
        scene.move_wall(wall, (0.0, 0.0, mid - at))
        at = mid
        if scene.wall_touches_spheres(wall):
            lo = mid
        else:
            hi = mid
    scene.move_wall(wall, (0.0, 0.0, hi - at))
    return hi


def spheres_in_wall(scene: Scene, wall: int, tol_m: float = 0.0) -> np.ndarray:
    """Mask of the spheres that overlap ``wall`` (centre nearer its surface than the radius
    less ``tol_m``) or whose centre lies inside it (the wall's closed surfaces, by winding
    number), at the wall's present pose."""
    from geometry.mesh import point_mesh_distance, winding_numbers
    xv = scene.wall_vertices(wall)
    tris = scene.wall_triangles(wall)
    mask = np.zeros(scene.n_spheres, dtype=bool)
    if scene.n_spheres == 0 or len(tris) == 0:
        return mask
    live = ~np.asarray(scene.lost, dtype=bool)
    r = scene.radius
    lo, hi = xv.min(axis=0), xv.max(axis=0)
    near = live & np.all(scene.pos + r[:, None] > lo, axis=1) & np.all(scene.pos - r[:, None] < hi, axis=1)
    idx = np.nonzero(near)[0]
    if len(idx) == 0:
        return mask
    p = scene.pos[idx]
    d = point_mesh_distance(p, xv, tris)
    inside = np.abs(winding_numbers(p, xv, tris)) > 0.5
    mask[idx] = (d < r[idx] - tol_m) | inside
    return mask


#: a sphere pressed into a stud deeper than this fraction of its radius is pinched: at the
#: wall's stiffness that is a force of ~0.2 r kn, far above its weight; it cannot get out
PINCH_FRACTION = 0.2


def pinch(scene: Scene, wall: int) -> tuple[float, int]:
    """(the largest overlap of a sphere with ``wall`` over the sphere's radius, how many
    spheres overlap it by more than :data:`PINCH_FRACTION` of theirs), from the last step's
    contacts; (0, 0) when none touches."""
    sph, tri, q, _ = scene.wall_contact_forces()
    on = scene.twall[tri] == wall
    if not on.any():
        return 0.0, 0
    sph, q = sph[on], q[on]
    frac = (scene.radius[sph] - np.linalg.norm(scene.pos[sph] - q, axis=1)) / scene.radius[sph]
    best = np.full(scene.n_spheres, -np.inf)
    np.maximum.at(best, sph, frac)  # a sphere on two triangles counts once, at its deeper contact
    best = best[np.isfinite(best)]
    return float(best.max()), int((best > PINCH_FRACTION).sum())
