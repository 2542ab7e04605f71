"""Checks of a resolved config that need the run's plan, made before any work: the time
step the materials give, the steps each phase will take, the spheres the bed will hold
and the memory they need, the rows the time series will get.

A run that would be impossible (no steps in a phase, an empty series), endless (more
steps than ``solver.max_total_steps``) or too big for the machine (more memory than
``solver.max_memory_GiB``) is refused here with one line naming the key, the value and
the figure, instead of failing or running on after minutes or hours of work.  The
figures are estimates from the config alone (the packing and the stud mesh are not built
yet); the run's own plan (:func:`studsim.stud_run.plan_phases`) uses the same formulas
on the built scene.
"""
from __future__ import annotations

import math
import os

import numpy as np

from dem.contact_physics import WALL_RADIUS_FACTOR
from dem.materials import contact_stiffness, critical_time_step, rayleigh_time_step

from .errors import UserError
from .rates import lowering_speed_m_s, rotation_rate_rad_s
from .specs import grains, radius_bounds, zones

#: memory per sphere [bytes], an upper estimate: the scene's arrays (position, velocity,
#: spin, force, torque, mass, inertia, flags: ~0.2 kB), the pair list with its contact
#: history at ~6 neighbours in the skin (~0.7 kB), the cell lists, and the copy a
#: checkpoint makes of all of it
BYTES_PER_SPHERE = 4096
#: the loosest solid fraction a settled bed reaches (walls included): the thesis bed levels
#: at 0.52 below its top; a stud deeper than the top of a bed this loose cannot fit
LOOSEST_SETTLED_FRACTION = 0.40
#: the solid fraction of a settled bed of one grain size below its levelled top, walls included:
#: the 100 mm boxes levelled to 22 mm hold 0.554 (r = 1 mm, 29,300 grains) and 0.542 (r = 2 mm),
#: the graded ones 0.534 (bed_packing_fraction of the graded-bed studies)
LEVELLED_FRACTION = 0.55
#: rows the time series must get from each driven phase
MIN_ROWS = 2


def memory_limit_bytes(cfg) -> float:
    """``solver.max_memory_GiB`` in bytes (0: half of this machine's memory)."""
    g = cfg["solver"]["max_memory_GiB"]
    if g > 0:
        return g * 2.0**30
    try:
        return 0.5 * os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # pragma: no cover - not Linux
        return 8.0 * 2.0**30


def expected_spheres(cfg, packing_radii=None) -> float:
    """About how many spheres the run holds (an upper estimate for ``cut``, which keeps
    only those of its growth region that lie inside the fill region)."""
    b = cfg["bed"]
    if cfg["protocol"]["kind"] == "angle-of-repose":
        return float(cfg["repose"]["spheres"])
    if cfg["grass"]["mode"] != "none" and not cfg["grass"]["infill"]:
        return 0.0
    if packing_radii is not None:
        return float(len(packing_radii))
    gs, zn = grains(cfg), zones(cfg)
    L, H, f = (np.float64(b[k]) for k in ("box_inside_m", "fill_height_m", "packing_fraction"))
    r = np.float64(radius_bounds(cfg)[1])
    with np.errstate(all="ignore"):
        if b["packing"] == "cut":  # the growth region: 2 radii wider at the sides, 6 deeper and higher
            vol, h = (L + 4 * r) ** 2 * (H + 12 * r), H + 12 * r
        else:
            vol, h = L * L * H, H
    with np.errstate(all="ignore"):
        if zn is None:
            return float(f * vol / _grain_volume(gs))
        v_in = zn.area_m2() * h  # the graded bed's fine zone, the rest its outer grains
        return float(f * v_in / _grain_volume(gs) + f * (vol - v_in) / _grain_volume(zn.outer))


def _grain_volume(gs) -> float:
    """A grain's mean volume [m3] (one sphere's, monodisperse)."""
    r = np.float64(gs.radius_m)
    with np.errstate(all="ignore"):
        return float(4.0 / 3.0 * math.pi * r**3) if gs.monodisperse else gs.mean_volume_m3()


def expected_kept_spheres(cfg) -> float:
    """About how many spheres the settled bed holds (for messages; ``cut`` keeps those of its
    growth region wholly inside the fill region, at its solid fraction)."""
    b = cfg["bed"]
    if b["packing"] != "cut" or cfg["protocol"]["kind"] == "angle-of-repose":
        return expected_spheres(cfg)
    gs, zn = grains(cfg), zones(cfg)
    if b["level_top_m"] > 0 and cfg["grass"]["mode"] == "none":
        # struck off: what stays is the settled bed below the level, zone by zone
        L, H = b["box_inside_m"], b["level_top_m"]
        if zn is None:
            return LEVELLED_FRACTION * L * L * H / _grain_volume(gs)
        disc = zn.area_m2()
        return LEVELLED_FRACTION * H * (disc / _grain_volume(gs) + max(L * L - disc, 0.0) / _grain_volume(zn.outer))
    if zn is not None:  # each zone at the fraction of its own grains, less the shell a cut leaves empty
        L, H, f = b["box_inside_m"], b["fill_height_m"], b["packing_fraction"]
        ri, ro = gs.r_max, zn.outer.r_max
        disc = zn.area_m2()
        return (f * disc * max(H - 2 * ri, 0.0) / _grain_volume(gs)
                + f * max(max(L - 2 * ro, 0.0) ** 2 - disc, 0.0) * max(H - 2 * ro, 0.0) / _grain_volume(zn.outer))
    r, L, H, f = gs.r_max, b["box_inside_m"], b["fill_height_m"], b["packing_fraction"]
    if not gs.monodisperse:  # the shell a cut leaves empty is about the mean grain's
        r = (3.0 * gs.mean_volume_m3() / (4.0 * math.pi)) ** (1.0 / 3.0)
    return f * max(L - 2 * r, 0.0) ** 2 * max(H - 2 * r, 0.0) / _grain_volume(gs)


def infill_time_step(cfg, r_min: float) -> float:
    """solver.time_step_factor x the infill's Rayleigh time step at the smallest radius [s]."""
    m = cfg["materials"]["infill"]
    with np.errstate(all="ignore"):
        return cfg["solver"]["time_step_factor"] * rayleigh_time_step(
            np.array([r_min]), np.array([m["density_kg_m3"]]), np.array([m["young_Pa"]]), np.array([m["poisson"]]))


def _critical(cfg, r: float) -> tuple[float, str]:
    """The critical step [s] of the stiffest contact an infill sphere of radius r can have."""
    mats = cfg["materials"]
    mi = mats["infill"]
    mass = mi["density_kg_m3"] * 4.0 / 3.0 * math.pi * r**3
    inertia = 0.4 * mass * r * r
    best = (math.inf, "")
    others = [("infill", 2.0), ("steel", 1.0)] + ([("fibre", 1.0)] if cfg["grass"]["mode"] != "none" else [])
    with np.errstate(all="ignore"):
        for name, share in others:
            mo = mats[name]
            r2 = cfg["grass"]["radius_m"] if name == "fibre" else WALL_RADIUS_FACTOR * r if name == "steel" else r
            kn, ks = contact_stiffness(mi["young_Pa"], r, mi["poisson"], mo["young_Pa"], r2, mo["poisson"])
            dt = critical_time_step(mass / share, inertia / share, r, kn, ks)
            if not dt >= best[0]:
                best = (dt, name)
    return best


#: the most field frames a run may write (each frame is a file per kind: particles, walls, ...)
MAX_FIELD_FRAMES = 5000


def check(cfg, src: str, packing_radii=None):
    """Refuse (UserError, one line) a config whose run would be impossible, endless or too big."""
    b, s, p, rec = cfg["bed"], cfg["solver"], cfg["protocol"], cfg["record"]
    _check_threads(s, src)
    r_min = float(np.min(packing_radii)) if packing_radii is not None else radius_bounds(cfg, src)[0]
    check_zones(cfg, src)
    n_sph = expected_spheres(cfg, packing_radii)
    mem = n_sph * BYTES_PER_SPHERE
    limit = memory_limit_bytes(cfg)
    if not mem <= limit:
        many = f"about {n_sph:.3g} spheres" if math.isfinite(n_sph) else "more spheres than can be counted"
        size = (f"bed.radius_m = {b['radius_m']}" + (f" x bed.coarse_graining = {b['coarse_graining']}"
                                                     if b["coarse_graining"] != 1 else "")
                if b["size_distribution"] == "monodisperse" else
                f"bed.size_distribution = {b['size_distribution']!r}, bed.coarse_graining = {b['coarse_graining']}")
        raise UserError(f"{src}: the bed would hold {many} ({size}, "
                        f"bed.box_inside_m = {b['box_inside_m']}, bed.fill_height_m = {b['fill_height_m']}), "
                        f"needing {mem / 2**30:.3g} GiB, above solver.max_memory_GiB ({limit / 2**30:.3g} GiB); "
                        "raise that key if the machine has the memory")
    m = cfg["materials"]["infill"]
    # density-scaled fines have the time step (Rayleigh and critical) of a grain of the cut's radius
    r_dt = max(r_min, b["fines_mass_scaling_radius_m"])
    dt = infill_time_step(cfg, r_dt)
    if not (math.isfinite(dt) and dt > 0):
        raise UserError(f"{src}: key 'materials.infill.young_Pa' = {m['young_Pa']} with density_kg_m3 = "
                        f"{m['density_kg_m3']} and poisson = {m['poisson']} gives no usable time step ({dt})")
    crit, other = _critical(cfg, r_dt)
    if dt > crit:
        raise UserError(f"{src}: key 'solver.time_step_factor' = {s['time_step_factor']}: an infill-{other} "
                        f"contact needs dt <= {crit:.4g} s (materials.infill and materials.{other}), and the factor "
                        f"x the infill's Rayleigh time step gives {dt:.4g} s; lower the factor")
    if p["kind"] == "angle-of-repose":
        total, parts = cfg["repose"]["max_steps"], {"pour": ("repose.max_steps", cfg["repose"]["max_steps"])}
    else:
        if s["settle_steps_min"] > s["settle_steps_max"]:
            raise UserError(f"{src}: key 'solver.settle_steps_min' = {s['settle_steps_min']}: above "
                            f"solver.settle_steps_max = {s['settle_steps_max']}; the settling would stop at the "
                            "maximum before its minimum")
        parts = {"settling": ("solver.settle_steps_max", s["settle_steps_max"])}
        motion_s = 0.0
        for ph in planned_phases(cfg, dt, r_min):
            motion_s += ph[4]
            name, key, value, steps, duration = ph
            parts[name] = (key, steps)
            if steps < MIN_ROWS:
                raise UserError(f"{src}: key '{key}' = {value!r}: the {name} would take {steps:.3g} steps "
                                f"(dt about {dt:.3g} s); it needs at least {MIN_ROWS}")
            rows = duration * rec["sample_rate_hz"]
            if rows < MIN_ROWS and steps >= MIN_ROWS:
                raise UserError(f"{src}: key 'record.sample_rate_hz' = {rec['sample_rate_hz']}: the {name} lasts "
                                f"{duration:.4g} s and would get {rows:.3g} rows in timeseries.csv; at least "
                                f"{MIN_ROWS / duration:.4g} Hz gives {MIN_ROWS}")
        total = sum(v for _, v in parts.values())
        fi = rec["field_interval_s"]
        if fi > 0 and motion_s / fi > MAX_FIELD_FRAMES:
            raise UserError(f"{src}: key 'record.field_interval_s' = {fi}: the motion lasts {motion_s:.4g} s and would "
                            f"write {motion_s / fi:.3g} field frames (each a file per kind), above {MAX_FIELD_FRAMES}; "
                            f"at least {motion_s / MAX_FIELD_FRAMES:.3g} s keeps under it (0: no fields)")
    if not total <= s["max_total_steps"]:
        name, (key, steps) = max(parts.items(), key=lambda kv: kv[1][1])
        raise UserError(f"{src}: the run would take about {float(total):.3g} steps (the {name}: {float(steps):.3g}, "
                        f"set by '{key}'; dt about {dt:.3g} s from solver.time_step_factor = {s['time_step_factor']} "
                        f"x the infill's Rayleigh step), above solver.max_total_steps = {s['max_total_steps']}; "
                        "raise that key for a run this long")
    return {"spheres": n_sph, "memory_bytes": mem, "dt_s": dt, "steps": total}


def planned_phases(cfg, dt_rayleigh: float, r_min: float):
    """(name, key, value, steps, duration [s]) of each driven phase, as the run plans them:
    dt = min(Rayleigh, ``solver.wall_travel_fraction`` x smallest radius / wall speed)."""
    p, s = cfg["protocol"], cfg["solver"]
    wtf = s["wall_travel_fraction"]

    def steps(duration, speed):
        d = min(dt_rayleigh, wtf * r_min / speed) if speed > 0 else dt_rayleigh
        with np.errstate(all="ignore"):
            return float(np.float64(duration) / d)

    out = []
    v = lowering_speed_m_s(p)
    if p["lower_depth_m"] > 0:
        dur = p["lower_depth_m"] / v
        key = "protocol.lower_speed_m_s" if dur > 1.0 else "protocol.lower_depth_m"
        out.append(("lowering", key, p["lower_speed_m_s"] if dur > 1.0 else p["lower_depth_m"],
                    steps(dur, v), dur))
    if p["kind"] == "rotation":
        w = rotation_rate_rad_s(p)
        from .config import stud_reach_m
        reach = stud_reach_m(cfg)  # the studs' farthest point from the axis, at most
        dur = math.radians(p["rotation_deg"]) / w
        n = steps(dur, w * reach)
        out.append(("rotation", "protocol.rotation_deg", p["rotation_deg"], n, dur))
    elif p["kind"] == "push":
        dur = p["push_travel_m"] / p["push_speed_m_s"]
        n = steps(dur, p["push_speed_m_s"])
        out.append(("push", "protocol.push_travel_m", p["push_travel_m"], n, dur))
    return out


def _check_threads(s, src):
    if s["threads"]:
        from numba import config as nb_config
        top = int(nb_config.NUMBA_NUM_THREADS)
        if s["threads"] > top:
            raise UserError(f"{src}: key 'solver.threads' = {s['threads']}: at most {top} on this machine "
                            "(NUMBA_NUM_THREADS; 0: all)")


def check_bed_depth(cfg, src: str, sphere_volume_m3: float, floor_m: float):
    """A stud that starts at the bed top (``protocol.start`` bed-top or light-contact) and is
    lowered deeper than the top of the loosest bed the spheres can settle into is refused
    before the bed settles (the settled top is checked again after)."""
    p, b = cfg["protocol"], cfg["bed"]
    top = floor_m + sphere_volume_m3 / (b["box_inside_m"] ** 2 * LOOSEST_SETTLED_FRACTION)
    if b["level_top_m"] > 0 and b["level_top_m"] >= top:
        raise UserError(f"{src}: key 'bed.level_top_m' = {b['level_top_m']}: the fill's spheres settle to a top of at "
                        f"most {top * 1e3:.3g} mm, nothing to strike off there; raise bed.fill_height_m "
                        f"(= {b['fill_height_m']})")
    if p["start"] == "height" or p["kind"] == "angle-of-repose":
        return
    if b["level_top_m"] > 0:
        top = b["level_top_m"]
    if p["lower_depth_m"] >= top:
        raise UserError(f"{src}: key 'protocol.lower_depth_m' = {p['lower_depth_m']}: the bed's spheres settle to a "
                        f"top of at most {top * 1e3:.3g} mm (protocol.start = {p['start']!r}), so the tips would "
                        "end at or below the floor")


def studs_farthest_m(cfg) -> float:
    """The studs' farthest point from the rotation axis [m]: the farthest stud axis plus the
    design's own reach from its axis (its surface, not a bound)."""
    from geometry.builders import stud_design_surface
    from geometry.stud_files import stud_metrics

    from .specs import bracket_spec
    spec = bracket_spec(cfg)
    reach_mm = stud_metrics(stud_design_surface(spec))["reach_mm"]  # the design's own, from its axis
    return max(math.hypot(x, y) for x, y, _ in spec.placements()) + reach_mm * 1e-3


def check_zones(cfg, src: str):
    """A graded bed (``bed.fine_zone_radius_m``) must hold every point the studs reach in its
    fine zone (the studs' farthest point from their axis: the farthest stud axis plus the
    design's own reach; a push's zone follows the axis over the travel), and leave room for
    outer grains in the box."""
    b, p = cfg["bed"], cfg["protocol"]
    R = b["fine_zone_radius_m"]
    if not R > 0:
        return
    key = f"{src}: key 'bed.fine_zone_radius_m' = {R}"
    if p["kind"] == "angle-of-repose":
        raise UserError(f"{key}: a graded bed is for the stud cases; the angle of repose pours its own heap")
    if b["packing"] == "file":
        raise UserError(f"{key}: a packing file gives its own grains; use bed.packing = \"cut\" or \"grow\"")
    if not b["outer_coarse_graining"] > 1:
        raise UserError(f"{src}: key 'bed.outer_coarse_graining' = {b['outer_coarse_graining']}: the outer zone's "
                        "grains must be coarser than the bed's (> 1)")
    zn = zones(cfg, src)
    r_out = zn.outer.r_max
    if max(abs(x) for x in zn.bounds_xy_m()) + 4 * r_out > b["box_inside_m"] / 2:
        raise UserError(f"{key}: the fine zone leaves less than two outer grains ({4e3 * r_out:.3g} mm) to the box "
                        f"walls (half width {b['box_inside_m'] / 2:.4g} m"
                        + (f", the zone following the push's travel of {p['push_travel_m'] * 1e3:.4g} mm"
                           if p["kind"] == "push" else "")
                        + "); a smaller zone, or no graded bed (0)")
    far = studs_farthest_m(cfg)
    if far > R:
        raise UserError(f"{key}: the studs reach {far * 1e3:.4g} mm from their axis"
                        + (" (the zone follows it over the push's travel)" if p["kind"] == "push" else "")
                        + "; the fine zone must hold every point they reach (the studs would work in the outer "
                          "zone's coarser grains)")
