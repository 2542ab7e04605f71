"""Ensemble regression benchmark: did an engine change change the physics, or only the bits?

A DEM run is chaotic, so a change that only reorders floating-point sums (a faster kernel,
another list order) gives other samples of the same ensemble, while a change of the
physics moves the ensemble.  This benchmark runs one fixed small ensemble and compares it,
metric by metric, with the one recorded in ``validation/results/ensemble_regression.json``:

* the same bits as the record, seed by seed: nothing changed;
* other bits, no metric apart beyond ``--alpha`` (Welch's t-test on each metric): a change
  of round-off, the ensemble the same as far as these seeds can tell (the table gives the
  smallest shift each metric would have shown, 2.8 SE for alpha = 0.05 at 80 % power);
* a metric apart (p < alpha): the physics changed; say so with the change, or find why.

The configuration: the quick case (``cases/quick-rotation``: tips started at the levelled
top) lowered 8 mm and turned 20 degrees, on grains of r = 2 mm in an 80 mm box, 12 seeds,
about 10 s a run of one core.  Metrics: the average and maximum torque [N mm], the start
torque (what the lowering leaves, whose mean the mirror symmetry makes zero), the
rotation's first filtered sample (which also sees the rotation's rise), the lowering's
final force [N], the settled bed's solid fraction, the grains removed at the start, the
deepest overlap under the tips.

    python validation/ensemble_regression.py            # compare with the record (about 2 minutes, 2 workers)
    python validation/ensemble_regression.py --record   # make this engine's ensemble the record

Exit status 0 when nothing or only the bits changed, 1 when a metric moved.
"""
from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CASE = ROOT / "cases" / "quick-rotation"
OVERRIDES = ["bed.radius_m=0.002", "bed.box_inside_m=0.08", "bed.fill_height_m=0.02", "protocol.lower_depth_m=0.008",
             "protocol.rotation_deg=20", "solver.threads=1", "record.plots=false", "record.field_interval_s=0"]
SEEDS = list(range(1, 13))
METRICS = ["average_torque_Nmm", "maximum_torque_Nmm", "start_torque_Nmm", "rotation_first_sample_torque_Nmm",
           "lowering_final_force_up_N",
           "bed_packing_fraction", "spheres_removed_at_start", "pinch_max_overlap_fraction"]
RECORD = ROOT / "validation" / "results" / "ensemble_regression.json"


def one(args):
    seed, workdir = args
    import studsim
    t0 = time.perf_counter()
    r = studsim.run(CASE, overrides=OVERRIDES + [f"solver.seed={seed}"], out=Path(workdir) / f"seed{seed}",
                    force=True, progress=False)
    s = r.summary
    return {"seed": seed, "wall_s": time.perf_counter() - t0, **{k: s.get(k) for k in METRICS},
            "spheres": s.get("spheres")}


def welch(a, b):
    """(difference of means b - a, its SE, two-sided p) of two samples (Welch's t-test)."""
    from scipy import stats
    a, b = np.asarray(a, float), np.asarray(b, float)
    se = math.sqrt(a.var(ddof=1) / len(a) + b.var(ddof=1) / len(b))
    d = float(b.mean() - a.mean())
    if se == 0:
        return d, 0.0, (1.0 if d == 0 else 0.0)
    return d, se, float(stats.ttest_ind(b, a, equal_var=False).pvalue)


def run_ensemble(workers: int, workdir: Path) -> list[dict]:
    print(f"{len(SEEDS)} runs of {CASE.name} with {' '.join(OVERRIDES)} on {workers} workers", flush=True)
    rows = []
    with ProcessPoolExecutor(workers) as ex:
        for row in ex.map(one, [(s, str(workdir)) for s in SEEDS]):
            print(f"  seed {row['seed']:2d}: average {row['average_torque_Nmm']:8.3f} N mm, start "
                  f"{row['start_torque_Nmm']:8.3f}, lowering {row['lowering_final_force_up_N']:7.3f} N "
                  f"({row['wall_s']:.0f} s)", flush=True)
            rows.append(row)
    return rows


def compare(record: dict, rows: list[dict], alpha: float) -> tuple[bool, str]:
    old = {r["seed"]: r for r in record["rows"]}
    same_bits = all(old.get(r["seed"], {}).get(k) == r[k] for r in rows for k in METRICS)
    lines = ["| metric | record mean +- SE | now mean +- SE | difference +- SE | Welch p | smallest shift seen |",
             "|---|---|---|---|---|---|"]
    moved = []
    for k in METRICS:
        a = [old[s][k] for s in old if old[s].get(k) is not None]
        b = [r[k] for r in rows if r.get(k) is not None]
        if len(a) < 2 or len(b) < 2:
            continue
        d, se, p = welch(a, b)
        ma, sa = np.mean(a), np.std(a, ddof=1) / math.sqrt(len(a))
        mb, sb = np.mean(b), np.std(b, ddof=1) / math.sqrt(len(b))
        lines.append(f"| {k} | {ma:.4g} +- {sa:.2g} | {mb:.4g} +- {sb:.2g} | {d:+.3g} +- {se:.2g} | {p:.3g} | "
                     f"{2.8 * se:.2g} |")
        if p < alpha:
            moved.append(f"{k} (p = {p:.3g})")
    if same_bits:
        verdict = "the same bits as the record, seed by seed: nothing changed"
    elif moved:
        verdict = f"the physics changed: {', '.join(moved)} moved beyond alpha = {alpha}"
    else:
        verdict = (f"other bits, no metric apart (alpha = {alpha}): a change of round-off, the same ensemble "
                   "as far as these seeds resolve")
    return not moved, "\n".join(lines) + "\n\n" + verdict


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--record", action="store_true", help="write this ensemble as the record")
    ap.add_argument("--alpha", type=float, default=0.01, help="Welch p below which a metric moved (default 0.01: "
                                                              "seven metrics at 0.05 would flag a change by chance "
                                                              "every third time)")
    ap.add_argument("--workdir", default=str(ROOT / "validation" / "results" / ".ensemble_regression_runs"))
    ap.add_argument("--out", default=str(RECORD), help="the record to compare with or write")
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    rows = run_ensemble(a.workers, Path(a.workdir))
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    except OSError:
        commit = ""
    summary = {"case": CASE.name, "overrides": OVERRIDES, "seeds": SEEDS, "git_commit": commit,
               "numpy": np.__version__, "rows": rows,
               "stats": {k: {"mean": float(np.mean([r[k] for r in rows])),
                             "se": float(np.std([r[k] for r in rows], ddof=1) / math.sqrt(len(rows)))}
                         for k in METRICS if all(r.get(k) is not None for r in rows)}}
    print(f"{len(rows)} runs in {time.perf_counter() - t0:.0f} s")
    if a.record:
        Path(a.out).write_text(json.dumps(summary, indent=1) + "\n")
        for k, v in summary["stats"].items():
            print(f"  {k}: {v['mean']:.4g} +- {v['se']:.2g}")
        print(f"recorded -> {a.out}")
        return 0
    record = json.loads(Path(a.out).read_text())
    ok, report = compare(record, rows, a.alpha)
    print(f"against the record of {record.get('git_commit', '?')[:10]}:\n{report}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
