"""The bed build (growth, cut, settling) with and without the thread governor, alternated.

    python benchmarks/bench_bed_governor.py                       # on off on, two threads, the default case
    python benchmarks/bench_bed_governor.py --modes on,off,on,off --case cases/infill-rotation-sieve

Prints each build's wall time [s], settling steps, spheres, the governor's chunks by thread
count, and whether every build gave the same positions (the kernels give the same bits on any
thread count).  What it shows depends on how busy the machine is: on idle cores the governor
keeps the threads; beside other CPU-bound processes it runs one thread while that is faster
(docs/performance.md, "A machine busier than its cores")."""
from __future__ import annotations

import argparse
import time

import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="cases/infill-rotation")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--modes", default="on,off,on", help="comma-separated on / off, run in this order")
    a = ap.parse_args(argv)
    import numba

    from dem.jit import ThreadGovernor
    from studsim.config import load_case
    from studsim.scene_build import build_bed
    cfg, _ = load_case(a.case, [f"solver.threads={a.threads}"])
    first = None
    same = True
    for mode in a.modes.split(","):
        numba.set_num_threads(a.threads)
        gov = ThreadGovernor(a.threads) if mode == "on" else None
        t = time.perf_counter()
        scene, top, steps, _ = build_bed(cfg, governor=gov)
        wall = time.perf_counter() - t
        first = scene.pos.copy() if first is None else first
        same = same and np.array_equal(first, scene.pos)
        print(f"governor {mode:3s}: {wall:7.1f} s, {steps} settling steps, {scene.n_spheres} spheres, levelled top "
              f"{top * 1e3:.6f} mm" + (f", chunks by threads {gov.describe()['chunks_by_threads']}" if gov else ""),
              flush=True)
    numba.set_num_threads(a.threads)
    print("the same bed every time" if same else "BEDS DIFFER")


if __name__ == "__main__":
    main()
    from dem.jit import end_process
    end_process(0)  # no wait on the threading layer's shutdown (dem.jit.end_process)
