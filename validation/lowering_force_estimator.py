"""What the lowering's end force measures: the force against depth of groups of runs, the
autocorrelation of its fluctuation, and the seed spread of each way of reading "the force at
the end" (docs/validation/graded-bed.md, "The lowering force").

    python validation/lowering_force_estimator.py \\
        reference=studies/grain-size-levelled/output/runs/r1__seed* \\
        preset=studies/fine-preset-1mm/output/runs/preset__seed*

Each argument is NAME=GLOB of run folders (each with timeseries.csv and config.resolved.toml).
For every group: the raw force against depth (the mean over the group's seeds, and each seed),
the autocorrelation of the fluctuation about a quadratic trend over the last half of the
lowering, and the end value read four ways over the seeds (mean and sd): the filtered force's
last sample (``lowering_final_force_up_N``), the mean over the last grain diameter, a
least-squares line over the last diameter at the end, and the mean over the last diameter
carried to the end along the trend (``lowering_end_force_up_N``,
:func:`studsim.postprocess.end_value`); with two groups, the differences of each with their
SE (Welch).  Writes ``validation/results/lowering_force_estimator.{md,png}`` (``--out``).
"""
from __future__ import annotations

import argparse
import glob
import sys
import tomllib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

ESTIMATORS = ("last filtered sample", "mean over the last diameter", "line over the last diameter",
              "mean carried along the trend (the end force)")


def lowering(run: Path):
    """(depth [mm], raw force up [N], filtered force up [N], the window [mm]) of a run's lowering."""
    from studsim.specs import lowering_force_window_m
    d = np.genfromtxt(run / "timeseries.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    lo = d[d["phase_name"] == "lower"]
    cfg = tomllib.loads((run / "config.resolved.toml").read_text())
    return lo["depth_mm"], lo["resisting_force_N"], lo["resisting_force_filtered_N"], lowering_force_window_m(cfg) * 1e3


def estimates(depth, raw, filt, w_mm) -> list[float]:
    from studsim.postprocess import end_value
    m = depth >= depth[-1] - w_mm
    line = np.polyval(np.polyfit(depth[m], raw[m], 1), depth[-1])
    return [float(filt[-1]), float(raw[m].mean()), float(line), end_value(depth, raw, w_mm)]


def autocorrelation(depth, filt, lags_mm):
    m = depth >= depth[-1] / 2
    d, y = depth[m], filt[m]
    r = y - np.polyval(np.polyfit(d, y, 2), d)
    step = d[1] - d[0]
    out = []
    for lag in lags_mm:
        k = int(round(lag / step))
        out.append(float(np.corrcoef(r[:-k], r[k:])[0, 1]) if 0 < k < len(r) - 2 else float("nan"))
    return out, float(r.std())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("groups", nargs="+", help="NAME=GLOB of run folders")
    ap.add_argument("--out", default=str(ROOT / "validation" / "results" / "lowering_force_estimator"))
    a = ap.parse_args(argv)
    groups = {}
    for g in a.groups:
        name, _, pat = g.partition("=")
        runs = sorted(Path(p) for p in glob.glob(pat) if (Path(p) / "timeseries.csv").is_file())
        if not runs:
            sys.exit(f"lowering_force_estimator: {g}: no run folder with a timeseries.csv")
        groups[name] = [lowering(r) for r in runs]
    lags = [0.05, 0.1, 0.25, 0.5, 1.0, 1.5, 2.0]
    lines = ["# The lowering force: what its end value measures", "",
             f"Command: `python validation/lowering_force_estimator.py {' '.join(a.groups)}`", "",
             "Autocorrelation of the filtered force's fluctuation about a quadratic trend (the last half of the "
             "lowering), the mean over each group's runs; its sd [N]:", "",
             "| group | runs | window [mm] | " + " | ".join(f"{x:g} mm" for x in lags) + " | sd [N] |",
             "|---|---|---|" + "---|" * (len(lags) + 1)]
    est = {}
    for name, rs in groups.items():
        acs = np.array([autocorrelation(d, f, lags)[0] for d, _, f, _ in rs])
        sds = [autocorrelation(d, f, lags)[1] for d, _, f, _ in rs]
        lines.append(f"| {name} | {len(rs)} | {rs[0][3]:.3g} | " + " | ".join(f"{v:+.2f}" for v in acs.mean(0))
                     + f" | {np.mean(sds):.2f} |")
        est[name] = np.array([estimates(*r) for r in rs])
    lines += ["", "The end value read four ways: mean ± SE over the runs (sd)", "",
              "| group | " + " | ".join(ESTIMATORS) + " |", "|---|" + "---|" * len(ESTIMATORS)]
    for name, e in est.items():
        n = len(e)
        lines.append(f"| {name} | " + " | ".join(
            f"{e[:, k].mean():.2f} ± {e[:, k].std(ddof=1) / np.sqrt(n) if n > 1 else float('nan'):.2f} "
            f"(sd {e[:, k].std(ddof=1) if n > 1 else float('nan'):.2f})" for k in range(len(ESTIMATORS))) + " |")
    names = list(est)
    if len(names) >= 2:
        a0 = est[names[0]]
        for other in names[1:]:
            b = est[other]
            cells = []
            for k in range(len(ESTIMATORS)):
                d = b[:, k].mean() - a0[:, k].mean()
                se = np.sqrt(b[:, k].var(ddof=1) / len(b) + a0[:, k].var(ddof=1) / len(a0))
                cells.append(f"{d:+.2f} ± {se:.2f} ({abs(d) / se:.1f} SE)")
            lines.append(f"| {other} − {names[0]} | " + " | ".join(cells) + " |")
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 2, figsize=(11, 4.2), constrained_layout=True)
    for i, (name, rs) in enumerate(groups.items()):
        grid = np.linspace(0, min(r[0][-1] for r in rs), 400)
        curves = np.array([np.interp(grid, d, f) for d, _, f, _ in rs])
        c = f"C{i}"
        for y in curves:
            ax[0].plot(grid, y, color=c, lw=0.4, alpha=0.35)
        ax[0].plot(grid, curves.mean(0), color=c, lw=1.8, label=f"{name} ({len(rs)} seeds, mean)")
        acs = np.array([autocorrelation(d, f, lags)[0] for d, _, f, _ in rs])
        ax[1].errorbar(np.array(lags) / rs[0][3], acs.mean(0), yerr=acs.std(0, ddof=1) / np.sqrt(len(rs))
                       if len(rs) > 1 else None, fmt="o-", color=c, capsize=3, label=name)
    ax[0].set_xlabel("stud depth below light contact [mm]")
    ax[0].set_ylabel("force up on the studs, filtered 20 Hz [N]")
    ax[0].set_title("the lowering: each seed (thin) and the mean", fontsize=10)
    ax[0].legend(fontsize=8)
    ax[0].grid(alpha=0.3)
    ax[1].axhline(0, color="0.5", lw=0.8)
    ax[1].set_xlabel("lag [grain diameters]")
    ax[1].set_ylabel("autocorrelation of the fluctuation")
    ax[1].set_title("the force's fluctuation about its trend (mean ± SE over seeds)", fontsize=10)
    ax[1].legend(fontsize=8)
    ax[1].grid(alpha=0.3)
    fig.savefig(out.with_suffix(".png"), dpi=120)
    print("\n".join(lines))
    print(f"wrote {out}.md, .png")


if __name__ == "__main__":
    main()
