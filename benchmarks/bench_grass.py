"""Grass benchmark: DEM steps per second of the deep grass-only rotation, studs among the tufts.

The scene is `cases/grass-only-rotation` in a 100 mm box at `protocol.time_scale = 3` (the
`grass-mass-scaling` sweep's settings): 72 tufts of 10 segments, the three studs and the
plate.  The run is taken ``--warm-steps`` steps into the lowering (by default 15,000: the tips
about 5 mm into the tufts, so that the segment and node contacts with the studs are busy) and
left there as a checkpoint (``--state``: kept and reused, so that two checkouts time the same
state); each round then resumes a copy of that checkpoint for ``--steps`` steps and times it.
Prints steps/s and fibre node-substeps/s (nodes x sub-steps per step x steps / wall time; every
node stepped, the two fixed ones of each tuft included, so 12 a tuft of 10 segments, where a sweep's
``fibre_node_substeps`` counts the free ones, 10) per round, and the min / median.

To compare two versions of the code, time each on the same state, alternated, e.g.
``PYTHONPATH=../other python benchmarks/bench_grass.py --state /tmp/grass.npz`` and the same
here.  Figures: docs/performance.md ("Grass").
"""
from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
CASE = HERE.parent / "cases" / "grass-only-rotation"
SETS = ["bed.box_inside_m=0.1", "protocol.time_scale=3", "record.field_interval_s=0", "solver.threads=1"]
#: ``--case grass-infill-rotation-fine``: the fine preset's bed among the tufts, as the case has it
CASE_SETS = {"grass-only-rotation": SETS + ["grass.mass_scaling={mass_scaling}"],
             "grass-infill-rotation-fine": ["record.field_interval_s=0", "solver.threads=1"]}


def state_run(tmp: Path, state: Path, sets: list[str], warm: int, case: Path = CASE) -> Path:
    """A run folder whose staging holds the checkpoint at ``warm`` steps (made once, or
    copied from ``state``)."""
    out = tmp / "run"
    staging = tmp / "run.partial"
    if not state.is_file():
        from case_state import make_state
        make_state(str(case), sets, warm, state)
    staging.mkdir(parents=True)
    # a staging folder is a run's only with its marker (studsim.io.rundir): a resume refuses one without
    from studsim.io.rundir import write_marker
    write_marker(staging, "running", str(case))
    shutil.copy(state, staging / "checkpoint.npz")
    shutil.copy(state.with_suffix(".toml"), staging / "config.resolved.toml")
    return out


def phase_times(state: Path, steps: int = 1000, threads: int = 1) -> dict:
    """Milliseconds a step of the checkpoint ``state`` spends in each part: the whole step over
    ``steps`` with the list rebuilds apart, and one step split into its phases, the fibre
    sub-steps among them, called in step order (``bench_dem.measure``); with the scene's list
    sizes."""
    import numba
    from bench_dem import measure
    from case_state import load_scene
    scene = load_scene(state)
    numba.set_num_threads(threads)
    m = measure(scene, steps)
    lists = scene.contact_lists()
    return {**m, "substeps": scene.fibre_substeps, "fibre_slots": len(lists["fibre_slots"]["seg"]),
            "node_wall_candidates": len(lists["fibre_wall"][1]), "threads": threads}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--state", default=str(Path(tempfile.gettempdir()) / "studsim_bench_grass.npz"),
                    help="the checkpoint to time from (made when missing)")
    ap.add_argument("--warm-steps", type=int, default=15000)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--mass-scaling", type=float, default=100.0, help="grass-only-rotation's fibre mass scaling")
    ap.add_argument("--case", default="grass-only-rotation", choices=sorted(CASE_SETS),
                    help="the scene: the deep grass-only rotation (default) or the grass + infill case on the "
                         "fine preset's bed (take --warm-steps past its lowering's start, e.g. 30000)")
    ap.add_argument("--json", help="also write the figures to this file")
    ap.add_argument("--phases", action="store_true",
                    help="instead of the rounds: the milliseconds a step of the state spends in each part "
                         "(the fibre sub-steps, the sphere phases, the list rebuilds), called in step order")
    a = ap.parse_args(argv)
    import studsim
    sets = [x.format(mass_scaling=a.mass_scaling) for x in CASE_SETS[a.case]]
    state = Path(a.state)
    if a.phases:
        if not state.is_file():
            from case_state import make_state
            make_state(a.case, sets, a.warm_steps, state)
        ph = phase_times(state)
        print(f"{ph['spheres']} spheres, {ph['substeps']} fibre sub-steps a step, {ph['fibre_slots']} sphere-segment "
              f"slots, {ph['node_wall_candidates']} node-wall candidates, {ph['threads']} thread(s):")
        print(f"  whole step {ph['ms_per_step']:.2f} ms ({ph['rebuilds']} rebuilds in the steps: "
              f"{ph['phase_ms']['list rebuilds (amortised)']:.2f} ms a step)")
        for k, ms in ph["phase_ms"].items():
            print(f"  {k:<32} {ms:.2f} ms")
        if a.json:
            Path(a.json).write_text(json.dumps({"phases": ph, "sets": sets}, indent=1))
        return 0
    rates = []
    for k in range(a.rounds):
        with tempfile.TemporaryDirectory() as td:
            out = state_run(Path(td), state, sets, a.warm_steps, HERE.parent / "cases" / a.case)
            ck = np.load(out.parent / "run.partial" / "checkpoint.npz", allow_pickle=True)
            s0, n_sub = int(ck["scene.step_count"]), int(ck["scene.fibre_substeps"])
            cfg = out.parent / "run.partial" / "config.resolved.toml"
            t0 = time.perf_counter()
            studsim.run(str(cfg), out=out, resume=True, progress=False, stop_after_steps=a.steps)
            wall = time.perf_counter() - t0
            ck = np.load(out.parent / "run.partial" / "checkpoint.npz", allow_pickle=True)
            nodes = int(np.asarray(ck["scene.fibre_x"]).shape[0])
        rates.append({"round": k + 1, "from_step": s0, "steps": a.steps, "wall_s": wall,
                      "steps_per_s": a.steps / wall, "substeps_per_step": n_sub, "nodes": nodes,
                      "node_substeps_per_s": nodes * n_sub * a.steps / wall})
        r = rates[-1]
        print(f"round {k + 1}: {r['steps_per_s']:.1f} steps/s, {r['node_substeps_per_s'] / 1e6:.2f} M "
              f"node-substeps/s ({nodes} nodes, {n_sub} sub-steps a step, {wall:.1f} s)", flush=True)
    sps = [r["steps_per_s"] for r in rates]
    print(f"steps/s min / median: {min(sps):.1f} / {statistics.median(sps):.1f}")
    if a.json:
        Path(a.json).write_text(json.dumps({"rounds": rates, "sets": sets}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
