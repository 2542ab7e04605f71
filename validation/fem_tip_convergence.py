"""Tip deflection of one stud under a uniform lateral tip traction against mesh size.

    python validation/fem_tip_convergence.py [--sizes 3,2,1.4,1] [--mesh 6] [--out DIR]

Writes ``tip_convergence.csv`` and ``tip_convergence.md`` (the table, with the change
to the finest run and the observed order from the last three), and a log-log plot
``tip_convergence.png`` into DIR (default validation/results).
"""
import argparse
import csv
from pathlib import Path

import numpy as np

from fem.verification import tip_convergence


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="3,2,1.4,1", help="tip mesh sizes [mm]")
    ap.add_argument("--mesh", type=float, default=6.0, help="global mesh size [mm]")
    ap.add_argument("--force", type=float, default=10.0, help="lateral tip force [N] along +x")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results"))
    a = ap.parse_args()
    sizes = [float(s) * 1e-3 for s in a.sizes.split(",")]
    rows = tip_convergence(sizes, mesh_size_m=a.mesh * 1e-3, force_N=(a.force, 0, 0),
                           progress=lambda r: print(r, flush=True))
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    d = np.array([r["tip_deflection_x_mm"] for r in rows])
    h = np.array([r["tip_mesh_size_mm"] for r in rows])
    for r, di in zip(rows, d):
        r["change_to_finest_percent"] = 100 * (di - d[-1]) / d[-1]
    order = float("nan")
    if len(d) >= 3:
        e1, e2 = d[-3] - d[-2], d[-2] - d[-1]
        r12 = h[-3] / h[-2]
        if e1 * e2 > 0 and abs(r12 - h[-2] / h[-1]) < 0.05 * r12:
            order = float(np.log(abs(e1 / e2)) / np.log(r12))
    with open(out / "tip_convergence.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    lines = ["| tip mesh mm | unknowns | tip deflection x mm | change to finest % | wall s |",
             "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['tip_mesh_size_mm']:.2f} | {r['unknowns']} | {r['tip_deflection_x_mm']:.5f} | "
                     f"{r['change_to_finest_percent']:+.3f} | {r['wall_s']:.1f} |")
    lines.append(f"\nobserved order (last three, if equally spaced in log h): {order:.2f}")
    (out / "tip_convergence.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.loglog(h[:-1], np.abs(d[:-1] - d[-1]), "o-")
    ax.set_xlabel("tip mesh size [mm]")
    ax.set_ylabel("|tip deflection - finest| [mm]")
    ax.set_title(f"stud tip under {a.force:g} N lateral (P2)")
    fig.tight_layout()
    fig.savefig(out / "tip_convergence.png", dpi=120)


if __name__ == "__main__":
    main()
