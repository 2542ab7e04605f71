"""The angle-of-repose funnel test (thesis section 3.3, Table 3.2), in the DEM.

Infill is poured through a conical funnel whose outlet stands ``repose.pile_height_m``
(38 mm) above a floor, until the pile touches the outlet, as the lab poured "until the infill
just touch[ed] the bottom of the funnel": then what is left in the funnel is taken away (left
there, it would go on feeding the pile, which then widens under a flat top at the outlet's
height) and the pile settles.
The angle is measured as the thesis measured it: the pile height and the base diameter
from tangent lines to the base along two perpendicular directions, averaged
(angle = atan(2 H / D)); spheres that rolled away from the pile (not connected to it
through contacts) are ignored, as a person drawing tangent lines would.  Beside it, the
flank's fitted slope (:func:`flank_angle`), which does not depend on the outlet's width
(docs/validation/angle-of-repose.md).
"""
from __future__ import annotations

import math
import time
import warnings
from pathlib import Path

import numpy as np

from dem.packing import random_positions, run_until
from dem.scene import Scene
from geometry.builders import floor_surface, funnel_surface

from .version import __version__
from .config import to_toml
from .io.outputs import (atomic_savefig, atomic_write_json, atomic_write_text, git_commit,
                         write_csv)
from .io.log import logger, run_log
from .io.progress import Progress
from .io.rundir import RunFolder
from .scene_build import time_step_for
from .specs import grains, material

LAB_ANGLES_DEG = (38.8, 38.1, 37.2)  # Table 3.2


def pile_cluster(pos, radius, pair_i, pair_j, on, floor_z=0.0):
    """Indices of the spheres connected (through contacts) to those resting on the floor
    nearest the axis: the pile, without the strays."""
    n = len(pos)
    parent = np.arange(n)

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for a, b in zip(pair_i[on.astype(bool)], pair_j[on.astype(bool)]):
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[ra] = rb
    roots = np.array([find(a) for a in range(n)])
    on_floor = np.nonzero(pos[:, 2] - radius < floor_z + 0.2 * radius)[0]
    if len(on_floor) == 0:
        return np.zeros(0, dtype=int)
    seed = on_floor[np.argmin(np.linalg.norm(pos[on_floor, :2], axis=1))]
    return np.nonzero(roots == roots[seed])[0]


def measure_angle(pos, radius, members, outlet_z=np.inf):
    """(angle [deg], height [m], diameter [m]): the pile is what lies below the funnel outlet
    (``outlet_z``); its height is its highest sphere top (at most the outlet height, where the
    pile touches the funnel), its diameter the mean of the tangent-line widths along x and y."""
    members = members[pos[members, 2] < outlet_z]
    p, r = pos[members], radius[members]
    if len(p) == 0:  # nothing on the floor yet
        return float("nan"), 0.0, 0.0
    height = float(min((p[:, 2] + r).max(), outlet_z))
    dx = float((p[:, 0] + r).max() - (p[:, 0] - r).min())
    dy = float((p[:, 1] + r).max() - (p[:, 1] - r).min())
    d = 0.5 * (dx + dy)
    return math.degrees(math.atan2(2.0 * height, d)), height, d


def flank_angle(pos, radius, members, outlet_z=np.inf, sectors: int = 8, band=(0.2, 0.8)):
    """(angle [deg], points): the slope of the pile's flank, fitted, independent of the funnel's
    outlet.  The surface is the highest sphere top in rings of one largest diameter around the pile's
    axis (its members' centroid) within each of ``sectors`` azimuth sectors, the median over the
    sectors taken per ring; a straight line is fitted by least squares to the rings whose surface
    lies between the fractions ``band`` of the pile height (the rounded top and the toe left out).
    ``points``: (ring radius [m], surface height [m]) of the fitted rings.  NaN where fewer than
    three rings fall in the band."""
    members = members[pos[members, 2] < outlet_z]
    p, r = pos[members], radius[members]
    if len(p) < 3:
        return float("nan"), np.zeros((0, 2))
    c = p[:, :2].mean(axis=0)
    rho = np.linalg.norm(p[:, :2] - c, axis=1)
    phi = np.arctan2(p[:, 1] - c[1], p[:, 0] - c[0])
    w = 2.0 * float(r.max())
    ring = (rho / w).astype(int)
    sec = np.minimum(((phi + math.pi) / (2 * math.pi) * sectors).astype(int), sectors - 1)
    top = np.full((ring.max() + 1, sectors), np.nan)
    np.fmax.at(top, (ring, sec), p[:, 2] + r)
    with warnings.catch_warnings():  # a ring with no sphere in any sector: its median is NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        z = np.nanmedian(top, axis=1)
    x = (np.arange(len(z)) + 0.5) * w
    h = float(np.nanmax(z))
    sel = np.isfinite(z) & (z >= band[0] * h) & (z <= band[1] * h)
    if sel.sum() < 3:
        return float("nan"), np.zeros((0, 2))
    slope = np.polyfit(x[sel], z[sel], 1)[0]
    return math.degrees(math.atan(-slope)), np.column_stack([x[sel], z[sel]])


def touches_outlet(pos, vel, radius, outlet_z, outlet_radius, g=9.81) -> bool:
    """The pile has reached the funnel: a sphere at rest (speed below a tenth of sqrt(g d), the
    speed a grain gains falling a two-hundredth of its diameter; the stream leaves the outlet at
    about sqrt(g D_outlet)) lies wholly outside the outlet's cylinder, within two diameters of its
    rim, with its top at most one diameter below the outlet.  Only the pile can hold a grain there
    at rest: the stream falls inside the cylinder, and an arch that blocks the outlet for a while
    rests on the funnel, above the outlet or inside it."""
    below = pos[:, 2] < outlet_z
    if not below.any():
        return False
    r = radius[below]
    p = pos[below]
    rho = np.hypot(p[:, 0], p[:, 1])
    speed = np.linalg.norm(vel[below], axis=1)
    beside = (rho - r >= outlet_radius) & (rho - r < outlet_radius + 4.0 * r)
    high = p[:, 2] + r >= outlet_z - 2.0 * r
    return bool(np.any(beside & high & (speed < 0.1 * np.sqrt(2.0 * g * r))))


def pour_until_touch(sc, outlet_z, outlet_radius, max_steps, progress=None, chunk=500):
    """Run the pour until the pile touches the funnel (:func:`touches_outlet`, checked every
    ``chunk`` steps) or ``max_steps``; returns (steps, time of the touch [s] or None)."""
    g = float(np.linalg.norm(sc.gravity))
    done, touched = run_until(sc, max_steps, lambda s: touches_outlet(s.pos, s.vel, s.radius, outlet_z,
                                                                      outlet_radius, g), progress, chunk)
    return done, (sc.time_s if touched else None)


def settle_pile(sc, max_steps, progress=None, chunk=1000, min_steps=2000) -> int:
    """Run until every sphere is at rest, its speed below a fiftieth of sqrt(2 g r_min) (checked
    every ``chunk`` steps, at least ``min_steps``), at most ``max_steps``; returns the steps run.
    On speeds, not the kinetic energy: a grain on the floor may spin about its contact normal for
    ever (the contact law has no twisting resistance) and keep the energy up while nothing moves."""
    v_rest = 0.02 * math.sqrt(2.0 * float(np.linalg.norm(sc.gravity)) * float(sc.radius.min()))

    def at_rest(s):
        free = ~s.lost
        return not free.any() or np.linalg.norm(s.vel[free], axis=1).max() < v_rest
    return run_until(sc, max_steps, at_rest, progress, chunk, min_steps)[0]


def run_repose(cfg: dict, out: Path, case_path=None, force=False, progress=True) -> dict:
    with RunFolder(out, force, False, case_path, log=logger.info) as rf:
        with run_log(rf.staging):
            logger.info(f"pouring {cfg['repose']['spheres']} spheres for the angle of repose into {rf.out}")
            summary = _repose_in(rf.staging, cfg, case_path, progress)
        rf.publish()
    return summary


def _repose_in(staging: Path, cfg: dict, case_path, progress) -> dict:
    from dem.jit import set_threads
    t0 = time.perf_counter()
    if cfg["solver"]["threads"]:
        set_threads(cfg["solver"]["threads"])
    atomic_write_text(staging / "config.resolved.toml", to_toml(cfg))
    rp, b, s = cfg["repose"], cfg["bed"], cfg["solver"]
    g = grains(cfg)  # coarse graining applied
    n = rp["spheres"]
    # largest first: random sequential placement packs them best
    radii = g.radius_m if g.monodisperse else g.sample_radii(n, s["seed"])
    H = rp["pile_height_m"]
    sc = Scene(damping=s["damping"], skin_fraction=s["skin_fraction"])
    mi = sc.add_material(material(cfg, "infill"))
    ms = sc.add_material(material(cfg, "steel"))
    # the lab's pile stood on paper: the floor takes the infill's friction and rolling resistance
    # (on steel, with none, a grain that reaches the floor rolls away for ever)
    sc.add_wall(floor_surface(rp["floor_size_m"]), mi, name="floor")
    sc.add_wall(funnel_surface(rp["outlet_radius_m"], rp["funnel_top_radius_m"], rp["funnel_height_m"], H), ms,
                name="funnel")
    # spheres start at rest in a loose column above the funnel, inside the square inscribed in
    # its top circle, so that every one falls into the funnel (none starts across its wall)
    a = rp["funnel_top_radius_m"] / math.sqrt(2.0) - g.r_max
    col_h = max(n * g.mean_volume_m3() / (0.15 * (2 * a) ** 2), 4.0 * g.r_max)
    z0 = H + rp["funnel_height_m"] + g.r_max
    pts = random_positions((-a, -a, z0), (a, a, z0 + col_h), radii, n, s["seed"])
    sc.add_spheres(pts, radii, mi)
    half = rp["floor_size_m"] / 2
    sc.domain = (np.array([-half, -half, -2 * g.r_max]), np.array([half, half, z0 + col_h + 0.1]))
    dt, why = time_step_for(sc, cfg, 0.0)
    sc.set_time_step(dt)
    with Progress(rp["max_steps"], progress, desc="pour") as bar:
        steps, touch = pour_until_touch(sc, H, rp["outlet_radius_m"], rp["max_steps"], bar.update_to if progress else None)
        removed = 0
        if touch is not None:
            # the lab stopped pouring when the pile touched the funnel: what is still in it goes
            removed = int(np.sum(sc.pos[:, 2] > H))
            sc.remove_spheres(sc.pos[:, 2] > H)
        steps += settle_pile(sc, rp["max_steps"] - steps, (lambda k: bar.update_to(steps + k)) if progress else None)
    pi, pj = sc.pair_forces()[:2]
    members = pile_cluster(sc.pos, sc.radius, pi, pj, np.ones(len(pi), dtype=bool))
    angle, height, diam = measure_angle(sc.pos, sc.radius, members, H)
    flank, flank_pts = flank_angle(sc.pos, sc.radius, members, H)
    r_out = rp["outlet_radius_m"]
    corrected = math.degrees(math.atan2(height, max(0.5 * diam - r_out, 1e-12)))
    summary = {"case": str(case_path) if case_path else None, "kind": "angle-of-repose",
               "angle_of_repose_deg": angle, "pile_height_m": height, "base_diameter_m": diam,
               "flank_angle_deg": flank, "angle_outlet_corrected_deg": corrected, "outlet_radius_m": r_out,
               "grains": g.describe(),
               "lab_angles_deg": list(LAB_ANGLES_DEG), "pile_spheres": int(len(members)),
               "spheres_left_in_funnel": int(np.sum(sc.pos[:, 2] > H)),
               "pile_reached_outlet": bool(height >= H - 0.5 * g.r_max),
               "touched_outlet_at_s": touch, "spheres_removed_from_funnel": removed,
               "spheres": int(sc.n_spheres), "spheres_lost": sc.n_lost, "steps": steps, "dt_s": dt,
               "dt_limited_by": why, "rolling_friction": cfg["materials"]["infill"]["rolling_friction"],
               "friction_deg": cfg["materials"]["infill"]["friction_deg"],
               "wall_time_s": time.perf_counter() - t0, "version": __version__, "git_commit": git_commit()}
    write_csv(staging / "spheres.csv", {"x_m": sc.pos[:, 0], "y_m": sc.pos[:, 1], "z_m": sc.pos[:, 2],
                                        "radius_m": sc.radius, "in_pile": np.isin(np.arange(sc.n_spheres), members)})
    atomic_write_json(staging / "summary.json", summary)
    if cfg["record"]["plots"]:
        _plot(staging, sc, members, summary, flank_pts)
    return summary


def _plot(folder, sc, members, summary, flank_pts=None):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4))
    p = sc.pos
    sel = np.abs(p[:, 1]) < 2 * sc.radius.max()
    inpile = np.isin(np.arange(len(p)), members)
    for k in np.nonzero(sel)[0]:
        ax.add_patch(plt.Circle((p[k, 0] * 1e3, p[k, 2] * 1e3), sc.radius[k] * 1e3,
                                color="C0" if inpile[k] else "0.7", alpha=0.8))
    h, d, ang = summary["pile_height_m"], summary["base_diameter_m"], summary["angle_of_repose_deg"]
    ax.plot([-d / 2 * 1e3, 0, d / 2 * 1e3], [0, h * 1e3, 0], "k--", lw=1, label="tangent lines (lab)")
    if flank_pts is not None and len(flank_pts) >= 3:
        c = np.polyfit(flank_pts[:, 0], flank_pts[:, 1], 1)
        x = np.array([flank_pts[0, 0], flank_pts[-1, 0]])
        ax.plot(x * 1e3, np.polyval(c, x) * 1e3, "r-", lw=1.5,
                label=f"flank fit {summary['flank_angle_deg']:.1f} deg (radius from the pile's axis)")
        ax.plot(flank_pts[:, 0] * 1e3, flank_pts[:, 1] * 1e3, "r.", ms=3)
    ax.legend(fontsize=7, loc="upper right")
    ax.set_aspect("equal")
    ax.set_xlim(-0.12e3, 0.12e3)
    ax.set_ylim(0, 0.12e3)
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("z [mm]")
    ax.set_title(f"angle of repose {ang:.1f} deg, flank {summary['flank_angle_deg']:.1f} deg "
                 f"(lab {min(LAB_ANGLES_DEG)}-{max(LAB_ANGLES_DEG)} deg)")
    fig.tight_layout()
    atomic_savefig(fig, folder / "pile.png", dpi=120)
