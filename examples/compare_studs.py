"""Compare two stud designs the way a result should be reported: an ensemble of seeds each,
the mean and standard error of the average torque, the difference with its standard error.

    python examples/compare_studs.py                      # round vs wedge, 5 seeds, the thesis case
    python examples/compare_studs.py --stl my-stud.stl    # round vs your design (STL in mm)
    python examples/compare_studs.py --quick              # a few seconds: 2 seeds of cases/quick-rotation

Writes ``compare_studs.png`` and ``compare_studs.csv`` into ``--out`` (default
``runs/compare``); a run already finished there is read, not run again.
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

import studsim

ROOT = Path(__file__).resolve().parents[1]


def ensemble(case, overrides, seeds, out: Path):
    """The average torque [N.mm] of each seed (runs kept under ``out/seed<k>``)."""
    values = []
    for seed in seeds:
        folder = out / f"seed{seed}"
        if (folder / "summary.json").is_file():
            r = studsim.load_run(folder)
        else:
            r = studsim.run(case, {**overrides, "solver.seed": seed}, out=folder, force=True)
        values.append(r.summary["average_torque_Nmm"])
    return np.array(values)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0].replace("\n", " "),
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="\n\n".join(__doc__.split("\n\n")[1:]))
    ap.add_argument("--stl", help="your stud design (STL, millimetres) instead of the wedge")
    ap.add_argument("--seeds", type=int, default=None, help="seeds per design (default 5; with --quick 2)")
    ap.add_argument("--quick", action="store_true", help="2 seeds of the few-second demonstration case")
    ap.add_argument("--out", default="runs/compare")
    a = ap.parse_args(argv)
    case = ROOT / "cases" / ("quick-rotation" if a.quick else "infill-rotation")
    seeds = range(1, (a.seeds if a.seeds is not None else 2 if a.quick else 5) + 1)
    designs = {"round": {"studs.shape": "round"},
               (Path(a.stl).stem if a.stl else "wedge"): ({"studs.mesh_file": str(Path(a.stl).resolve())}
                                                          if a.stl else {"studs.shape": "wedge"})}
    out = Path(a.out)
    res = {name: ensemble(case, ov, seeds, out / name) for name, ov in designs.items()}
    rows = []
    for name, v in res.items():
        se = v.std(ddof=1) / math.sqrt(len(v)) if len(v) > 1 else float("nan")
        rows.append((name, v.mean(), se, len(v)))
        print(f"{name:>12}: average torque {v.mean():8.2f} +- {se:.2f} N.mm (mean +- SE, {len(v)} seeds: "
              f"{', '.join(f'{x:.1f}' for x in v)})")
    (a_name, a_mean, a_se, _), (b_name, b_mean, b_se, _) = rows
    d, d_se = b_mean - a_mean, math.hypot(a_se, b_se)
    verdict = "exceeds" if abs(d) > 2 * d_se else "is within"
    print(f"{b_name} - {a_name}: {d:+.2f} +- {d_se:.2f} N.mm, {verdict} 2 standard errors")

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(5, 4))
    for k, (name, v) in enumerate(res.items()):
        ax.bar(k, v.mean(), yerr=rows[k][2], capsize=6, color=f"C{k}", alpha=0.7, label=name)
        ax.plot(np.full(len(v), k), v, "k.", ms=6)
    ax.set_xticks(range(len(res)), list(res))
    ax.set_ylabel("average resisting torque [N.mm]")
    ax.set_title(f"{case.name}: mean +- SE of {len(seeds)} seeds (dots: seeds)", fontsize=9)
    fig.tight_layout()
    out.mkdir(parents=True, exist_ok=True)
    fig.savefig(out / "compare_studs.png", dpi=120)
    with open(out / "compare_studs.csv", "w") as fh:
        fh.write("design,mean_average_torque_Nmm,standard_error_Nmm,seeds\n")
        for name, m, se, n in rows:
            fh.write(f"{name},{float(m)!r},{float(se)!r},{int(n)}\n")
    print(out / "compare_studs.png")
    return rows


if __name__ == "__main__":
    main()
