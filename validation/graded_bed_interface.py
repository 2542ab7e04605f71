"""The graded bed's interface: solid fraction, coordination and the fine grains' share across
the zone boundary, against the all-fine bed of the same seed (docs/validation/graded-bed.md).

Builds, settles and levels the bed of a case twice (``bed.fine_zone_radius_m`` as given, and
0: all fine), then bins the settled grains by their distance from the studs' rotation axis
(shells ``--shell-mm`` wide) between one outer grain diameter above the floor and below the
levelled top (where neither the floor's nor the top's layering reaches) and writes, per
shell: the solid fraction (the share of random points inside a grain, 200,000 points a bed),
the mean number of grain-grain contacts of the grains whose centres lie there, and the fine
grains' share of their volume.  A gap at the interface shows as a dip in the solid fraction and the
coordination; layering, as an oscillation with the outer grains' diameter.

    python validation/graded_bed_interface.py --seed 1 \\
        --set bed.radius_m=0.001 --set bed.fill_height_m=0.027 --set bed.level_top_m=0.022 \\
        --set bed.box_inside_m=0.1 --set bed.fine_zone_radius_m=0.035

writes ``validation/results/graded_bed_interface.{csv,md,png}`` (``--out`` for another stem).
Two beds of r = 1 mm take 5-10 minutes of one core here.
"""
from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def profile(scene, top_m: float, z_lo_m: float, z_hi_m: float, edges_m, fine_below_m: float, seed: int,
            points: int = 200_000) -> dict:
    """Per shell of ``edges_m`` (distance from the z axis [m]) between heights ``z_lo_m`` and
    ``z_hi_m``: solid fraction (random points inside a grain), the mean grain-grain contacts of
    the grains centred there, their count and the volume share of those with radius below
    ``fine_below_m``."""
    from scipy.spatial import cKDTree
    live = ~np.asarray(scene.lost, dtype=bool)
    pos, rad = scene.pos[live], scene.radius[live]
    rng = np.random.default_rng(seed)
    R = edges_m[-1]
    rho = np.sqrt(rng.random(points)) * R
    th = rng.random(points) * 2 * np.pi
    z = z_lo_m + rng.random(points) * (z_hi_m - z_lo_m)
    p = np.column_stack([rho * np.cos(th), rho * np.sin(th), z])
    tree = cKDTree(pos)
    d, k = tree.query(p, k=8)  # the nearest centres: a point inside a grain is nearer one of them than its radius
    inside = np.any(d < rad[np.minimum(k, len(rad) - 1)], axis=1)
    i, j = scene.pair_forces()[:2]
    idx = np.nonzero(live)[0]
    coord = np.zeros(scene.n_spheres)
    np.add.at(coord, i, 1)
    np.add.at(coord, j, 1)
    coord = coord[idx]
    rc = np.hypot(pos[:, 0], pos[:, 1])
    zc = pos[:, 2]
    band = (zc > z_lo_m) & (zc < z_hi_m)
    rows = []
    for a, b in zip(edges_m[:-1], edges_m[1:]):
        sp = (rho >= a) & (rho < b)
        sg = band & (rc >= a) & (rc < b)
        rows.append({"rho_lo_mm": a * 1e3, "rho_hi_mm": b * 1e3,
                     "solid_fraction": float(inside[sp].mean()) if sp.any() else np.nan,
                     "coordination": float(coord[sg].mean()) if sg.any() else np.nan,
                     "grains": int(sg.sum()),
                     "fine_share": float((rad[sg] ** 3 * (rad[sg] < fine_below_m)).sum() / (rad[sg] ** 3).sum())
                     if sg.any() else np.nan})
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--case", default=str(ROOT / "cases" / "infill-rotation"))
    ap.add_argument("--set", action="append", default=[], help="key=value, as studsim run --set")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--shell-mm", type=float, default=2.0)
    ap.add_argument("--out", default=str(ROOT / "validation" / "results" / "graded_bed_interface"))
    a = ap.parse_args(argv)
    from studsim.config import load_case
    from studsim.scene_build import build_bed
    from studsim.specs import radius_bounds, zones
    sets = [*a.set, f"solver.seed={a.seed}"]
    cfg, _ = load_case(a.case, sets)
    zn = zones(cfg)
    if zn is None:
        sys.exit("graded_bed_interface: give --set bed.fine_zone_radius_m=... (> 0)")
    L = cfg["bed"]["box_inside_m"]
    r_in, r_out = radius_bounds(cfg)[0], zn.outer.r_max
    edges = np.arange(0.0, L / 2 - 2 * r_out + 1e-12, a.shell_mm * 1e-3)
    out = {}
    for name, extra in (("graded", []), ("all-fine", ["bed.fine_zone_radius_m=0"])):
        c, _ = load_case(a.case, sets + extra)
        t = time.perf_counter()
        print(f"{name}: building and settling the bed ...", flush=True)
        scene, top, steps, frac = build_bed(c, progress=None)
        print(f"{name}: {scene.n_spheres} grains, levelled top {top * 1e3:.2f} mm, {steps} settling steps, "
              f"{time.perf_counter() - t:.0f} s", flush=True)
        z_lo, z_hi = 2 * r_out, top - 2 * r_out
        out[name] = {"rows": profile(scene, top, z_lo, z_hi, edges, 0.5 * (r_in + r_out) if r_out > r_in else r_in * 1.01,
                                     a.seed), "n": scene.n_spheres, "top_mm": top * 1e3,
                     "z_band_mm": (z_lo * 1e3, z_hi * 1e3)}
    stem = Path(a.out)
    stem.parent.mkdir(parents=True, exist_ok=True)
    keys = ["rho_lo_mm", "rho_hi_mm", "solid_fraction", "coordination", "grains", "fine_share"]
    with open(stem.with_suffix(".csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["bed"] + keys)
        for name, d in out.items():
            for r in d["rows"]:
                w.writerow([name] + [f"{r[k]:.4g}" if isinstance(r[k], float) else r[k] for k in keys])
    R_mm = zn.radius_m * 1e3
    lines = [f"# Graded bed interface (seed {a.seed}; zone radius {R_mm:g} mm, inner r = {r_in * 1e3:g} mm, "
             f"outer r = {r_out * 1e3:g} mm)", "",
             f"Command: `python validation/graded_bed_interface.py --seed {a.seed} "
             + " ".join(f"--set {s}" for s in a.set) + "`", "",
             *(f"- {n}: {d['n']} grains, levelled top {d['top_mm']:.2f} mm, heights {d['z_band_mm'][0]:.1f}-"
               f"{d['z_band_mm'][1]:.1f} mm binned" for n, d in out.items()), "",
             "| shell [mm] | solid fraction graded | all fine | coordination graded | all fine | fine volume share graded |",
             "|---|---|---|---|---|---|"]
    for g, f_ in zip(out["graded"]["rows"], out["all-fine"]["rows"]):
        lines.append(f"| {g['rho_lo_mm']:.0f}-{g['rho_hi_mm']:.0f} | {g['solid_fraction']:.3f} | {f_['solid_fraction']:.3f} | "
                     f"{g['coordination']:.2f} | {f_['coordination']:.2f} | {g['fine_share']:.2f} |")
    stem.with_suffix(".md").write_text("\n".join(lines) + "\n")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(3, 1, figsize=(6.5, 7.5), sharex=True, constrained_layout=True)
    for name, d in out.items():
        x = [0.5 * (r["rho_lo_mm"] + r["rho_hi_mm"]) for r in d["rows"]]
        for k, key in enumerate(("solid_fraction", "coordination", "fine_share")):
            ax[k].plot(x, [r[key] for r in d["rows"]], "o-", ms=3, label=f"{name} ({d['n']} grains)")
    for k, lab in enumerate(("solid fraction", "grain-grain contacts per grain", "fine grains' volume share")):
        ax[k].axvline(R_mm, color="0.5", ls="--", lw=1)
        ax[k].set_ylabel(lab)
    ax[0].legend(loc="lower left", fontsize=8)
    ax[2].set_xlabel("distance from the studs' rotation axis [mm] (dashed: the fine zone's radius)")
    ax[0].set_title(f"Graded bed across its interface, seed {a.seed}: r = {r_in * 1e3:g} mm inside, "
                    f"{r_out * 1e3:g} mm outside", fontsize=10)
    fig.savefig(stem.with_suffix(".png"), dpi=130)
    print(f"wrote {stem}.csv, .md, .png")


if __name__ == "__main__":
    main()
