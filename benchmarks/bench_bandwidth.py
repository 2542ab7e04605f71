"""This machine's memory bandwidth and the engine's share of it.

    python benchmarks/bench_bandwidth.py [--mb 800] [--repeats 5]

The STREAM triad a = b + s c over three arrays of ``--mb`` MB each (far beyond the caches),
compiled with Numba like the engine's kernels, on 1 and on all threads: bytes moved (three
arrays: two read, one written; the write's read-for-ownership not counted, as STREAM does)
over the best time of ``--repeats``.  The DEM moves, per particle-step, its spheres' state and
its pairs' rows (an estimate from the arrays a step reads and writes, printed with the figure):
particle-steps/s times that is the bandwidth a run uses, to be set against this ceiling.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mb", type=float, default=800.0, help="size of each array [MB]")
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args(argv)
    import numba
    from numba import njit, prange

    @njit(parallel=True, cache=False)
    def triad(x, y, z, s):
        for i in prange(x.shape[0]):
            x[i] = y[i] + s * z[i]

    n = int(a.mb * 1e6 / 8)
    x, y, z = np.zeros(n), np.ones(n), np.full(n, 2.0)
    triad(x, y, z, 3.0)
    out = {}
    for nt in sorted({1, numba.config.NUMBA_NUM_THREADS}):
        numba.set_num_threads(nt)
        best = min(_time(triad, x, y, z, 3.0) for _ in range(a.repeats))
        out[nt] = 3 * 8 * n / best / 1e9
        print(f"triad on {nt} thread(s): {out[nt]:.1f} GB/s (best of {a.repeats}, 3 x {a.mb:.0f} MB)", flush=True)
    # what a DEM step reads and writes per sphere and per listed pair (dem.engine's arrays):
    # a pair's history row (8 doubles) read and written, its i, j and transpose entry read,
    # the two spheres' positions, velocities, spins and radii gathered; a sphere's own state
    # (position, velocity, spin read and written; radius, mass, material read)
    per_pair = 8 * 8 * 2 + 3 * 8
    per_sphere = 3 * 3 * 8 * 2 + 3 * 8
    for pairs_per_sphere in (2.1, 3.4):
        b = per_sphere + pairs_per_sphere * per_pair
        print(f"  at {pairs_per_sphere} listed pairs a sphere a particle-step moves about {b:.0f} bytes: "
              f"{max(out.values()) * 1e9 / b / 1e6:.0f} M particle-steps/s would fill the best triad bandwidth")
    return out


def _time(f, *args):
    t0 = time.perf_counter()
    f(*args)
    return time.perf_counter() - t0


if __name__ == "__main__":
    main()
    from dem.jit import end_process
    end_process(0)
