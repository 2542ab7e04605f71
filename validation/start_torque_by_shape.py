"""How much of a rotation run's torque the lowering leaves behind: per rotation run of a
sweep, the torque at the start of the rotation (the end of the lowering), next to the
rotation's average and maximum torque.

    python validation/start_torque_by_shape.py out/stud-shapes-full [--threshold-Nmm 200]

A round stud lowered straight down should carry no torque about the bracket's axis; a
sphere pinched under the bracket, or between a stud and its neighbours, leaves one, of
either sign, which the rotation then works off.  The script writes
``rotation_start_torque.csv`` (one row per run) and ``rotation_start_torque.md`` (per shape:
runs, how many start above the threshold, the mean average / maximum torque of all runs and
of those below the threshold) into the sweep folder, and prints the table.  Torques in
N·mm, the filtered resisting torque (``start_torque_Nmm`` of the run's summary, or the first
row of the rotation in its ``timeseries.csv`` for runs from before that key).
"""
from __future__ import annotations

import argparse
import csv
import io
import json
from pathlib import Path

import numpy as np


def run_rows(sweep_out: Path) -> list[dict]:
    from studsim.studies.sweep import start_torque_from_timeseries
    rows = []
    for d in sorted((sweep_out / "runs").iterdir()):
        if not (d / "summary.json").exists() or not d.name.startswith("rotation"):
            continue
        s = json.loads((d / "summary.json").read_text())
        ts = np.genfromtxt(d / "timeseries.csv", delimiter=",", names=True)
        low = ts[ts["phase"] == ts["phase"].max() - 1]
        m = s.get("metrics", s)
        rows.append({"run_id": d.name, "shape": s.get("shape") or d.name.split("shape=")[1].split("__")[0],
                     "seed": int(d.name.rsplit("seed", 1)[1]),
                     # the summary's value, else (summaries without the key) the first recorded row
                     "start_torque_Nmm": float(s["start_torque_Nmm"]) if s.get("start_torque_Nmm") is not None
                     else start_torque_from_timeseries(d),
                     "lowering_end_force_z_N": float(low["force_z_N"][-1]) if len(low) else float("nan"),
                     "lowering_max_abs_torque_Nmm": float(np.abs(low["torque_z_Nmm"]).max()) if len(low) else float("nan"),
                     "average_torque_Nmm": float(m.get("average_torque_Nmm", np.nan)),
                     "maximum_torque_Nmm": float(m.get("maximum_torque_Nmm", np.nan)),
                     "time_of_maximum_s": float(m.get("time_of_maximum_s", np.nan))})
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sweep_out", type=Path)
    from studsim.studies.shapes import JAM_THRESHOLD_NMM
    ap.add_argument("--threshold-Nmm", type=float, default=JAM_THRESHOLD_NMM,
                    help="a run whose |torque| at the start of the rotation is above this counts as jammed")
    a = ap.parse_args(argv)
    rows = run_rows(a.sweep_out)
    if not rows:
        raise SystemExit(f"{a.sweep_out}/runs: no finished rotation runs")
    from studsim.io.outputs import atomic_write_text
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    atomic_write_text(a.sweep_out / "rotation_start_torque.csv", buf.getvalue())
    thr = a.threshold_Nmm
    lines = [f"Rotation runs of `{a.sweep_out}`: torque at the start of the rotation, and the rotation's "
             f"average / maximum torque [N·mm] over all runs and over the runs starting below {thr:.0f} N·mm.",
             "", "| shape | runs | start above | average (all) | maximum (all) | average (below) | maximum (below) |",
             "|---|---|---|---|---|---|---|"]
    for shape in dict.fromkeys(r["shape"] for r in rows):
        rs = [r for r in rows if r["shape"] == shape]
        ok = [r for r in rs if abs(r["start_torque_Nmm"]) <= thr]

        def ms(sel, k):
            v = np.array([r[k] for r in sel])
            if len(v) == 0:
                return "–"
            return f"{v.mean():.1f} ± {v.std(ddof=1):.1f}" if len(v) > 1 else f"{v[0]:.1f}"
        lines.append(f"| {shape} | {len(rs)} | {len(rs) - len(ok)} ({', '.join(str(r['seed']) for r in rs if r not in ok) or '–'}) | "
                     f"{ms(rs, 'average_torque_Nmm')} | {ms(rs, 'maximum_torque_Nmm')} | {ms(ok, 'average_torque_Nmm')} | "
                     f"{ms(ok, 'maximum_torque_Nmm')} |")
    st = np.array([abs(r["start_torque_Nmm"]) for r in rows])
    av = np.array([r["average_torque_Nmm"] for r in rows])
    mx = np.array([r["maximum_torque_Nmm"] for r in rows])
    lines += ["", f"Correlation of |start torque| with the average torque: {np.corrcoef(st, av)[0, 1]:.2f}, "
              f"with the maximum: {np.corrcoef(st, mx)[0, 1]:.2f} ({len(rows)} runs)."]
    text = "\n".join(lines) + "\n"
    atomic_write_text(a.sweep_out / "rotation_start_torque.md", text)
    print(text)


if __name__ == "__main__":
    main()
