"""Does a case's torque settle within its turn?  Over a seed ensemble per case: the torque's
level, how far its trend moves over the second half of the turn (the summary's
``torque_drift_second_half_Nmm``, :func:`studsim.postprocess.second_half_drift`), the angle by
which it first reaches the second half's level, the inertial numbers of both phases and the
cost (docs/validation/quick-steady.md).

    python validation/quick_steady.py \\
        --group "quick-rotation=runs/quick-s*" \\
        --group "quick-rotation-steady=studies/grain-size-levelled/output/runs/r2__seed*" \\
        --group "quick-rotation-steady=studies/quick-steady/output/runs/seed*" \\
        --group "infill-rotation-fine=studies/fine-preset-1mm/output/runs/preset__seed*"

Each group is ``LABEL=GLOB`` of run folders (each with ``summary.json`` and ``timeseries.csv``; a
label given twice gathers both).  ``runs/quick-s*``: ``studsim run cases/quick-rotation --set
solver.seed=S --out runs/quick-sS`` for S = 1-5; the steady case's seeds 1-5 are the grain-size
study's r = 2 mm runs (``studies/quick-steady`` reuses them) and 6-10 that study's own.
Writes ``validation/results/quick_steady.{md,csv,png}`` (``--out`` for another stem): per group the
mean +- standard error over its runs and the seeds, and per run its torque against angle with
the second half's line.  A run whose summary predates the drift key gets it from its
``timeseries.csv`` by the same function (the CSV's rounding moves it by about 0.1 %).
"""
from __future__ import annotations

import argparse
import csv
import glob
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from studsim import postprocess as pp  # noqa: E402
from studsim.studies.ensemble import stats  # noqa: E402

#: the share of the second half's level the torque reaches when it counts as risen
RISEN_FRACTION = 0.9


def read_run(folder: Path) -> dict:
    s = json.loads((folder / "summary.json").read_text())
    rows = [r for r in csv.DictReader(open(folder / "timeseries.csv")) if r["phase_name"] == "rotate"]
    t = np.array([float(r["phase_time_s"]) for r in rows])
    a = np.array([float(r["angle_deg"]) for r in rows])
    q = np.array([float(r["resisting_torque_filtered_Nmm"]) for r in rows])
    drift = s.get("torque_drift_second_half_Nmm")
    derived = drift is None
    if derived:
        drift = pp.second_half_drift(t, q)
    late = a >= 0.5 * (a[0] + a[-1])
    level = float(q[late].mean())
    risen = np.nonzero(q >= RISEN_FRACTION * level)[0] if level > 0 else np.zeros(0, int)
    phases = {k: v.get("inertial_number") for k, v in (s.get("motion") or {}).get("phases", {}).items()}
    return {"run": folder.name, "seed": s["seed"], "average_torque_Nmm": s["average_torque_Nmm"],
            "maximum_torque_Nmm": s["maximum_torque_Nmm"], "second_half_level_Nmm": level,
            "torque_drift_second_half_Nmm": float(drift), "drift_derived": derived,
            "relative_drift": float(drift) / level if level else float("nan"),
            "rise_angle_deg": float(a[risen[0]]) if len(risen) else float("nan"),
            "rotation_deg": float(a[-1]), "spheres": s.get("spheres"),
            "inertial_number_lower": phases.get("lower"), "inertial_number_rotate": phases.get("rotate"),
            "warnings": len(s.get("warnings") or []), "steps": s.get("steps"),
            "particle_steps": (s.get("spheres") or 0) * (s.get("steps") or 0),
            "angle_deg": a, "torque_Nmm": q}


def fmt(st: dict, digits: int = 2) -> str:
    if st["n"] < 2:
        return f"{st['mean']:.{digits}f} (one run)"
    return f"{st['mean']:.{digits}f} ± {st['se']:.{digits}f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--group", action="append", required=True, help="LABEL=GLOB of run folders")
    ap.add_argument("--out", default=str(ROOT / "validation" / "results" / "quick_steady"))
    args = ap.parse_args(argv)
    found: dict[str, list[Path]] = {}
    for g in args.group:  # a label given twice gathers both globs' runs
        label, _, pattern = g.partition("=")
        folders = sorted(Path(p) for p in glob.glob(pattern) if (Path(p) / "summary.json").is_file())
        if not folders:
            print(f"--group {g!r}: no run folder matches {pattern!r}", file=sys.stderr)
            return 2
        found.setdefault(label, []).extend(folders)
    groups = [(label, sorted((read_run(f) for f in folders), key=lambda r: r["seed"]))
              for label, folders in found.items()]

    cols = ["average_torque_Nmm", "second_half_level_Nmm", "torque_drift_second_half_Nmm", "relative_drift",
            "rise_angle_deg", "maximum_torque_Nmm"]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out.with_suffix(".csv"), "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["group", "run", "seed", *cols, "rotation_deg", "inertial_number_lower", "inertial_number_rotate",
                    "warnings", "spheres", "steps", "particle_steps", "drift_from_timeseries"])
        for label, runs in groups:
            for r in runs:
                w.writerow([label, r["run"], r["seed"], *(f"{r[c]:.6g}" for c in cols), f"{r['rotation_deg']:.6g}",
                            r["inertial_number_lower"], r["inertial_number_rotate"], r["warnings"], r["spheres"],
                            r["steps"], r["particle_steps"], r["drift_derived"]])

    lines = ["| case | runs (seeds) | turn [deg] | average torque [N·mm] | second half's level [N·mm] | "
             "drift over the second half [N·mm] | drift / level | risen to 90 % by [deg] | inertial number "
             "(lower / rotate) | warnings a run | particle-steps a run |", "|" + "---|" * 11]
    for label, runs in groups:
        st = {c: stats([r[c] for r in runs]) for c in cols}
        seeds = ",".join(str(r["seed"]) for r in runs)
        il = max(r["inertial_number_lower"] or 0 for r in runs)
        ir = max(r["inertial_number_rotate"] or 0 for r in runs)
        lines.append(f"| {label} | {len(runs)} ({seeds}) | {runs[0]['rotation_deg']:.0f} | {fmt(st['average_torque_Nmm'])} | "
                     f"{fmt(st['second_half_level_Nmm'])} | {fmt(st['torque_drift_second_half_Nmm'])} | "
                     f"{fmt(st['relative_drift'], 3)} | {fmt(st['rise_angle_deg'], 1)} | {il:.2g} / {ir:.2g} | "
                     f"{np.mean([r['warnings'] for r in runs]):.1f} | {np.mean([r['particle_steps'] for r in runs]):.3g} |")
    derived = sum(r["drift_derived"] for _, runs in groups for r in runs)
    note = (f"\n{derived} of the runs predate the summary's drift key: theirs is from `timeseries.csv` "
            "by the same function.\n" if derived else "\n")
    out.with_suffix(".md").write_text(
        "<!-- written by validation/quick_steady.py; the command is in its docstring -->\n"
        + "\n".join(lines) + "\n" + note)

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, len(groups), figsize=(5.2 * len(groups), 4.2), squeeze=False, constrained_layout=True)
    for ax, (label, runs) in zip(axes[0], groups):
        for i, r in enumerate(runs):
            c = f"C{i % 10}"
            a, q = r["angle_deg"], r["torque_Nmm"]
            ax.plot(a, q, color=c, lw=0.9, label=f"seed {r['seed']}: drift {r['torque_drift_second_half_Nmm']:+.1f}")
            late = a >= 0.5 * (a[0] + a[-1])
            k, b = np.polyfit(a[late], q[late], 1)
            ax.plot(a[late], k * a[late] + b, color=c, lw=2.2, ls="--", alpha=0.8)
        st = stats([r["torque_drift_second_half_Nmm"] for r in runs])
        ax.set_title(f"{label}\ndrift over the second half {fmt(st, 1)} N·mm (n = {st['n']})", fontsize=10)
        ax.set_xlabel("rotation angle [deg]")
        ax.set_ylabel("resisting torque, filtered 20 Hz [N·mm]")
        ax.axhline(0.0, color="0.6", lw=0.6)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    fig.suptitle("Does the torque settle? Each seed's torque, and its second half's least-squares line (dashed)",
                 fontsize=11)
    fig.savefig(out.with_suffix(".png"), dpi=130)
    print(out.with_suffix(".md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
