"""The settled beds' real surface by distance from the studs' axis, per variant of a sweep, over
its seeds (docs/validation/graded-bed.md, "The surface of a graded bed"): the mean height at
which a vertical line first meets a grain (:func:`studsim.scene_build.surface_profile`) in
annuli about the axis, the height the tips start at and the floor distance they end at.

    python validation/bed_surface.py studies/graded-bed-why-1mm [--variants graded,reference] [--build]

Runs from before the summary's ``bed_surface_profile`` key get their bed from the bed cache
(``$STUDSIM_CACHE/beds``): the file of the run's configuration under today's bed code, or else
the cached bed of the same box and grain radii with the run's grain count (a bed's count of
grains is its fingerprint among the seeds of one set-up; the match is reported), or with
``--build`` the bed built again (what a run does; minutes at 1 mm).  Writes
``validation/results/bed_surface_<study>.{md,csv}``.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from studsim import bed_cache  # noqa: E402
from studsim.config import load_case  # noqa: E402
from studsim.scene_build import surface_profile  # noqa: E402
from studsim.specs import radius_bounds  # noqa: E402
from studsim.studies.ensemble import stats  # noqa: E402
from studsim.studies.sweep import load_sweep  # noqa: E402

#: annuli of the table [m]: under the studs (inner, ring), the rest of a 36 mm fine zone, outside
BANDS = ((0.0, 0.015), (0.015, 0.030), (0.030, 0.036), (0.038, 0.046))


def _live(d):
    lost = d["scene.lost"].astype(bool)
    return d["scene.pos"][~lost], d["scene.radius"][~lost]


def find_bed(cfg, n_grains: int, index: list) -> tuple[np.ndarray, np.ndarray, str] | None:
    """(positions, radii, how found) of the run's settled bed, or None."""
    f = bed_cache.folder() / f"bed-{bed_cache.key(cfg)}.npz"
    if f.is_file():
        with np.load(f) as d:
            pos, rad = _live(d)
        return pos, rad, "cache (today's key)"
    lo, hi = radius_bounds(cfg)
    half = cfg["bed"]["box_inside_m"] / 2
    for path, n, rmin, rmax, span in index:
        if n == n_grains and abs(rmin - lo) < 1e-9 and abs(rmax - hi) < 1e-9 and span <= 2.02 * half:  # a grain may press a wall by a little
            with np.load(path) as d:
                pos, rad = _live(d)
            return pos, rad, f"cache, matched by count ({path.name})"
    return None


def cache_index() -> list:
    rows = []
    for path in sorted(bed_cache.folder().glob("bed-*.npz")):
        try:
            with np.load(path) as d:
                pos, rad = _live(d)
        except Exception:
            continue
        if len(rad):
            rows.append((path, len(rad), float(rad.min()), float(rad.max()),
                         float(np.ptp(pos[:, 0]) + 2 * rad.max())))
    return rows


def build(cfg, case_path):
    from studsim.scene_build import build_bed
    scene, *_ = build_bed(cfg, src=str(case_path))
    return scene.pos[~scene.lost], scene.radius[~scene.lost], "built again"


def band_means(prof: dict) -> list[float]:
    e = np.array(prof["annulus_edges_m"])
    h = np.array(prof["mean_height_m"])
    n = np.array(prof["points"], float)
    out = []
    for lo, hi in BANDS:
        m = (e[:-1] >= lo - 1e-12) & (e[1:] <= hi + 1e-12) & np.isfinite(h)
        out.append(float(np.sum(h[m] * n[m]) / np.sum(n[m])) if m.any() else float("nan"))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("study")
    ap.add_argument("--variants", default="", help="comma-separated (default: all)")
    ap.add_argument("--build", action="store_true", help="build a bed the cache does not hold")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    study = Path(args.study)
    sw = load_sweep(study / "sweep.toml")
    want = [v for v in args.variants.split(",") if v]
    index = cache_index()
    rows = []
    for run in sw["runs"]:
        if want and run["variant"] not in want:
            continue
        d = study / (sw["archive"] or "results") / run["run_id"]
        if not (d / "summary.json").is_file():
            continue
        s = json.loads((d / "summary.json").read_text())
        cfg, case_path = load_case(Path(run["base"]), run["sets"])
        if s.get("bed_surface_profile"):
            prof = {"annulus_edges_m": [p["r_from_m"] for p in s["bed_surface_profile"]]
                    + [s["bed_surface_profile"][-1]["r_to_m"]],
                    "mean_height_m": [p["mean_height_m"] for p in s["bed_surface_profile"]],
                    "points": [1] * len(s["bed_surface_profile"])}
            how = "summary"
        else:
            bed = find_bed(cfg, int(s["spheres"]) + int(s.get("spheres_removed_at_start") or 0), index)
            if bed is None and args.build:
                bed = build(cfg, case_path)
            if bed is None:
                print(f"{run['run_id']}: no bed in the cache (--build builds it)", file=sys.stderr)
                continue
            pos, rad, how = bed
            prof = surface_profile(pos, rad, cfg["bed"]["box_inside_m"])
        tips_end = s.get("tip_end_m", s["tip_start_m"] - cfg["protocol"]["lower_depth_m"])
        rows.append({"variant": run["variant"], "seed": run["seed"], "run": run["run_id"], "found": how,
                     **{f"surface_{lo * 1e3:.0f}_{hi * 1e3:.0f}mm": h * 1e3 for (lo, hi), h in zip(BANDS, band_means(prof))},
                     "tip_start_mm": s["tip_start_m"] * 1e3, "tips_end_above_floor_mm": tips_end * 1e3,
                     "bed_top_probe_mm": s["bed_top_m"] * 1e3, "average_torque_Nmm": s.get("average_torque_Nmm")})
        print(run["run_id"], f"({how}):", " ".join(f"{k} {v:.3f}" for k, v in rows[-1].items()
                                                   if isinstance(v, float)), flush=True)
    if not rows:
        print(f"{study}: no run with a bed found", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else ROOT / "validation" / "results" / f"bed_surface_{study.name.replace('-', '_')}"
    out.parent.mkdir(parents=True, exist_ok=True)
    cols = list(rows[0])
    with open(out.with_suffix(".csv"), "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols)
        w.writeheader()
        w.writerows(rows)
    num = [c for c in cols if c not in ("variant", "seed", "run", "found")]
    head = ["variant", "seeds"] + [c.replace("_", " ") for c in num]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for v in dict.fromkeys(r["variant"] for r in rows):
        rs = [r for r in rows if r["variant"] == v]
        cells = []
        for c in num:
            st = stats([r[c] for r in rs])
            cells.append(f"{st['mean']:.2f} ± {st['se']:.2f}" if st["n"] > 1 else f"{st['mean']:.2f}")
        lines.append(f"| {v} | {','.join(str(r['seed']) for r in rs)} | " + " | ".join(cells) + " |")
    found = sorted({r["found"].split(" (")[0] for r in rows})
    out.with_suffix(".md").write_text(
        "<!-- written by validation/bed_surface.py; the command is in its docstring -->\n"
        f"Surface heights [mm] in annuli about the studs' axis (the first grain a vertical line meets, mean); "
        f"beds found by: {', '.join(found)}.\n\n" + "\n".join(lines) + "\n")
    print(out.with_suffix(".md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
