"""Torque against rotation angle of the grass mass-scaling sweep, one panel per seed, one curve per
fibre mass scaling: where the scalings' tuft-release sequences part.

    python validation/grass_mass_scaling_curves.py [--runs studies/grass-mass-scaling/output/runs]
        [--out validation/results/grass_mass_scaling/torque_curves.png]

Reads each finished run's ``timeseries.csv`` (the rotation phase, the filtered resisting torque
[N·mm]) and prints, per seed and scaling, the average and maximum, the first angle past the
initial 2 deg (where the start torques differ) at which the curve leaves the largest scaling's by
more than 10 N·mm, and the share of the rotation where it is more than 10 N·mm away.
"""
from __future__ import annotations

import argparse
import csv
import re
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def rotation_curve(run: Path):
    with open(run / "timeseries.csv") as fh:
        rows = [r for r in csv.DictReader(fh) if r["phase_name"] == "rotate"]
    return (np.array([float(r["angle_deg"]) for r in rows]),
            np.array([float(r["resisting_torque_filtered_Nmm"]) for r in rows]))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", default=str(ROOT / "studies" / "grass-mass-scaling" / "output" / "runs"))
    ap.add_argument("--out", default=str(ROOT / "validation" / "results" / "grass_mass_scaling" / "torque_curves.png"))
    a = ap.parse_args(argv)
    found = {}
    for d in sorted(Path(a.runs).iterdir()):
        m = re.fullmatch(r"mass_scaling=([0-9.]+)__seed(\d+)", d.name)
        if m and (d / "timeseries.csv").exists():
            found.setdefault(int(m.group(2)), {})[float(m.group(1))] = rotation_curve(d)
    seeds = sorted(s for s, c in found.items() if len(c) > 1)
    if not seeds:
        raise SystemExit(f"{a.runs}: no seed with finished runs at two scalings")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(len(seeds), 1, figsize=(9, 3.2 * len(seeds)), squeeze=False, sharex=True)
    for ax, seed in zip(axes[:, 0], seeds):
        curves = found[seed]
        ref = max(curves)
        for ms in sorted(curves, reverse=True):
            ang, tq = curves[ms]
            ax.plot(ang, tq, lw=1.0, label=f"x {ms:g}")
            n = min(len(tq), len(curves[ref][1]))
            away = np.abs(tq[:n] - curves[ref][1][:n]) > 10.0
            off = np.nonzero(away & (ang[:n] > 2.0))[0]
            print(f"seed {seed} x {ms:g}: average {tq.mean():.1f}, maximum {tq.max():.1f} N.mm; "
                  + (f"leaves x {ref:g} at {ang[off[0]]:.1f} deg, more than 10 N.mm away over "
                     f"{100 * away.mean():.0f} % of the rotation" if len(off) else
                     f"within 10 N.mm of x {ref:g} past 2 deg"))
        ax.set_ylabel("torque [N·mm]")
        ax.set_title(f"seed {seed}", fontsize=9)
        ax.legend(fontsize=8)
    axes[-1, 0].set_xlabel("rotation [deg]")
    fig.suptitle("grass-only rotation (studies/grass-mass-scaling): torque by fibre mass scaling", fontsize=10)
    fig.tight_layout()
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(a.out, dpi=90)
    print(f"-> {a.out}")


if __name__ == "__main__":
    main()
