"""The full rotation case in Yade and in studsim as ensembles: the same packings in both engines.

Runs ``validation/yade_crosscheck.py`` on ``--seeds`` packings (``bed.packing = "cut"`` with each
seed: the same sphere centres and radii go to both engines), then compares the engines as
ensembles: for the average and maximum torque (App. F, the contact-point torque on Yade's side,
docs/validation-yade.md) and the vertical force on the studs at the end of the lowering, the mean
± SE of each engine, the difference of the means with its SE, whether it exceeds 2 SE, Welch's
p, and the paired difference over the shared packings (mean ± SE, paired-t p).

    apt-get install yade                              # Yade 2023.02a on Debian 12; not a dependency
    python validation/yade_ensemble.py                # 5 packings, 15220 kg/m3, lowering 10x faster
    python validation/yade_ensemble.py --report-only  # the tables and plot from runs already made

Both engines lower ten times faster than the thesis (``--fast``, the issue allows it when both
use it) and rotate at the thesis's 1 deg/s.  A packing cost 21-28 minutes of Yade (one thread,
two packings at a time beside other jobs) and 1.3-3 of studsim; ``--jobs 2`` runs two packings at
a time.  A killed run is resumed:
finished packings (``crosscheck.json``) are read, a finished Yade run is not repeated.
Writes ``yade_ensemble.{json,md,csv,png}`` to ``--results`` (default ``validation/results``).
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CROSSCHECK = ROOT / "validation" / "yade_crosscheck.py"

# (key, label) of the compared metrics; the force is the deepest lowering bin of crosscheck.json
METRICS = (("average_torque_Nmm", "average torque [N.mm]"), ("maximum_torque_Nmm", "maximum torque [N.mm]"),
           ("lowering_force_18mm_N", "vertical force at 17-19 mm depth [N]"),
           ("spheres_lost", "spheres lost"), ("bed_top_after_settling_mm", "levelled bed top after settling [mm]"))
COMPARED = ("average_torque_Nmm", "maximum_torque_Nmm", "lowering_force_18mm_N")


def tag(density: float, seed: int, facets: int, fast: bool) -> str:
    """The folder name ``yade_crosscheck.py`` gives a cut packing's run."""
    return f"rho{density:g}_cut{seed}_f{facets}" + ("_fast" if fast else "")


def engine_row(res: dict, engine: str) -> dict:
    """One engine's metrics from a ``crosscheck.json``."""
    e = res[engine]
    deepest = max(res["lowering_force"], key=lambda f: f["depth_mm"])
    return {"average_torque_Nmm": e["average_torque_Nmm"], "maximum_torque_Nmm": e["maximum_torque_Nmm"],
            "lowering_force_18mm_N": deepest[f"{'yade' if engine == 'yade' else 'studsim'}_N"],
            "spheres_lost": e["spheres_lost"], "bed_top_after_settling_mm": 1e3 * e["bed_top_after_settling_m"],
            "wall_time_s": e["wall_time_s"]}


def compare_engines(runs: dict[int, dict]) -> dict:
    """Ensemble statistics of both engines over the packings in ``runs`` ({seed: crosscheck.json}).

    Returns {"seeds", "yade": {metric: stats}, "studsim": {...}, "difference": {metric: Welch
    comparison, studsim - Yade}, "paired": {metric: mean ± SE of the per-packing difference, paired p}}."""
    from scipy import stats as sps
    from studsim.studies.ensemble import compare, stats

    seeds = sorted(runs)
    rows = {e: [engine_row(runs[s], e) for s in seeds] for e in ("yade", "studsim")}
    keys = [k for k, _ in METRICS] + ["wall_time_s"]
    ens = {e: {k: stats([r[k] for r in rows[e]]) for k in keys} for e in rows}
    paired = {}
    for k in keys:
        d = np.array([b[k] - a[k] for a, b in zip(rows["yade"], rows["studsim"])], dtype=float)
        st = stats(d)
        p = float(sps.ttest_rel([r[k] for r in rows["studsim"]], [r[k] for r in rows["yade"]]).pvalue) \
            if len(d) > 1 and np.ptp(d) > 0 else float("nan")
        paired[k] = {"mean": st["mean"], "se": st["se"], "exceeds_2se": bool(abs(st["mean"]) > 2 * st["se"]),
                     "paired_p": p, "values": st["values"]}
    return {"seeds": seeds, "yade": ens["yade"], "studsim": ens["studsim"],
            "difference": compare(ens["yade"], ens["studsim"], metrics=keys), "paired": paired}


def _fmt(x, nd=3):
    return "nan" if x is None or not math.isfinite(x) else f"{x:.{nd}g}"


def write_report(cmp: dict, meta: dict, results: Path) -> list[Path]:
    """``yade_ensemble.{json,md,csv,png}`` under ``results``."""
    results.mkdir(parents=True, exist_ok=True)
    stem = results / "yade_ensemble"
    (stem.with_suffix(".json")).write_text(json.dumps({"what": meta, **cmp}, indent=1))
    n = len(cmp["seeds"])
    lines = [f"# Yade {meta['yade_version']} and studsim on the same {n} packings (seeds "
             f"{', '.join(map(str, cmp['seeds']))})", "",
             f"{meta['scene']}", "",
             "| metric | Yade mean ± SE | studsim mean ± SE | studsim − Yade ± SE | > 2 SE | Welch p | paired diff. ± SE | paired p |",
             "|---|---|---|---|---|---|---|---|"]
    for k, lab in METRICS:
        y, s, d, p = cmp["yade"][k], cmp["studsim"][k], cmp["difference"][k], cmp["paired"][k]
        lines.append(f"| {lab} | {_fmt(y['mean'])} ± {_fmt(y['se'], 2)} | {_fmt(s['mean'])} ± {_fmt(s['se'], 2)} | "
                     f"{_fmt(d['difference'])} ± {_fmt(d['difference_se'], 2)} | {'yes' if d['exceeds_2se'] else 'no'} | "
                     f"{_fmt(d['welch_p'], 2)} | {_fmt(p['mean'])} ± {_fmt(p['se'], 2)} | {_fmt(p['paired_p'], 2)} |")
    lines += ["", "Per packing (Yade / studsim):", "", "| seed | " + " | ".join(l for _, l in METRICS) + " | wall time [s] |",
              "|---|" + "---|" * (len(METRICS) + 1)]
    for i, seed in enumerate(cmp["seeds"]):
        cells = [f"{_fmt(cmp['yade'][k]['values'][i], 4)} / {_fmt(cmp['studsim'][k]['values'][i], 4)}"
                 for k in [k for k, _ in METRICS] + ["wall_time_s"]]
        lines.append(f"| {seed} | " + " | ".join(cells) + " |")
    (stem.with_suffix(".md")).write_text("\n".join(lines) + "\n")
    with open(stem.with_suffix(".csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["seed", "engine"] + [k for k, _ in METRICS] + ["wall_time_s"])
        for e in ("yade", "studsim"):
            for i, seed in enumerate(cmp["seeds"]):
                w.writerow([seed, e] + [cmp[e][k]["values"][i] for k, _ in METRICS] + [cmp[e]["wall_time_s"]["values"][i]])
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, len(COMPARED), figsize=(4 * len(COMPARED), 3.8))
    for ax, k in zip(axes, COMPARED):
        for j, (e, c) in enumerate((("yade", "C0"), ("studsim", "C1"))):
            st = cmp[e][k]
            x = j + np.linspace(-0.12, 0.12, len(st["values"]))
            ax.plot(x, st["values"], "o", color=c, alpha=0.6)
            ax.errorbar(j + 0.25, st["mean"], yerr=2 * st["se"], fmt="s", color=c, capsize=5)
        ax.set_xticks([0, 1], [f"Yade {meta['yade_version']}", "studsim"])
        ax.set_xlim(-0.5, 1.5)
        ax.set_title(dict(METRICS)[k], fontsize=9)
        ax.grid(alpha=0.3)
    fig.suptitle(f"{n} shared packings: per packing (dots), mean ± 2 SE (squares)", fontsize=10)
    fig.tight_layout()
    fig.savefig(stem.with_suffix(".png"), dpi=110)
    plt.close(fig)
    return [stem.with_suffix(x) for x in (".json", ".md", ".csv", ".png")]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1-5", help="packing seeds (bed.packing = cut), e.g. 1-5")
    ap.add_argument("--density", type=float, default=15220.0, help="infill density [kg/m3]")
    ap.add_argument("--facets", type=int, default=32, help="studs.facets (0: gmsh meshes)")
    ap.add_argument("--thesis-lowering", action="store_true", help="lower at the thesis's 0.444 mm/s (not 10x)")
    ap.add_argument("--jobs", type=int, default=2, help="packings run at a time (one Yade and one studsim thread each)")
    ap.add_argument("--out", default="out/yade-ensemble", help="the runs' folder")
    ap.add_argument("--results", default=str(ROOT / "validation" / "results"))
    ap.add_argument("--report-only", action="store_true", help="tables and plot from the finished runs only")
    a = ap.parse_args(argv)
    from studsim.studies.ensemble import parse_seeds
    seeds = parse_seeds(a.seeds)
    fast = not a.thesis_lowering
    out = Path(a.out)
    folder = {s: out / tag(a.density, s, a.facets, fast) for s in seeds}
    todo = [s for s in seeds if not (folder[s] / "crosscheck.json").exists()]
    if todo and not a.report_only:
        print(f"yade_ensemble: {len(seeds) - len(todo)} of {len(seeds)} packings done; running seeds {todo}, "
              f"{a.jobs} at a time (logs: {out}/seed<N>.log)", flush=True)
        out.mkdir(parents=True, exist_ok=True)
        queue, running, t0 = list(todo), {}, time.time()
        while queue or running:
            while queue and len(running) < a.jobs:
                s = queue.pop(0)
                cmd = [sys.executable, str(CROSSCHECK), "--out", str(out), "--packing", "cut", "--seed", str(s),
                       "--density", str(a.density), "--facets", str(a.facets), "--skip-yade"] + (["--fast"] if fast else [])
                log = open(out / f"seed{s}.log", "w")
                running[s] = (subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT), log)
                print(f"  [{time.time() - t0:6.0f} s] seed {s} started", flush=True)
            time.sleep(5)
            for s, (p, log) in list(running.items()):
                if p.poll() is not None:
                    log.close()
                    del running[s]
                    print(f"  [{time.time() - t0:6.0f} s] seed {s} {'done' if p.returncode == 0 else 'FAILED (see its log)'}",
                          flush=True)
    runs = {s: json.loads((folder[s] / "crosscheck.json").read_text()) for s in seeds
            if (folder[s] / "crosscheck.json").exists()}
    if len(runs) < 2:
        sys.exit(f"yade_ensemble: {len(runs)} finished packings under {out}; an ensemble needs 2")
    cmp = compare_engines(runs)
    r0 = next(iter(runs.values()))
    meta = {"yade_version": r0["yade"]["version"], "studsim_commit": r0["studsim"]["git_commit"],
            "scene": (f"`cases/infill-rotation` scene in both engines (`validation/yade_crosscheck.py --packing cut "
                      f"--seed N{' --fast' if fast else ''}`): {a.density:g} kg/m3, studs.facets = {a.facets}, "
                      f"dt {r0['dt_s']:.5g} s, 8000 settling steps, lowering "
                      f"{'10x the thesis rate' if fast else 'at the thesis rate'}, 60 deg at 1 deg/s; Yade's torque "
                      f"from its contact points ({r0['yade']['torque_from']}); {', '.join(str(runs[s]['spheres']) for s in sorted(runs))} spheres; "
                      f"one thread per engine, {a.jobs} packings at a time on this 2-core host.")}
    paths = write_report(cmp, meta, Path(a.results))
    print(paths[1].read_text())
    print("wrote " + ", ".join(map(str, paths)))
    return cmp


if __name__ == "__main__":
    main()
