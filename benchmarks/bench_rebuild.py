"""Where a Verlet-list rebuild spends its time: each part of ``Scene._rebuild`` timed on its own.

    python benchmarks/bench_rebuild.py --bed /tmp/fall100k.npz [--threads N] [--steps 300]
        [--bed-order morton|as-built|shuffled] [--json FILE]

The bed is ``bench_dem.py``'s (b) bed (about 100,000 spheres of r = 1 mm in the thesis box):
loaded from ``--bed`` when the file exists, else built with ``--settle-steps`` (3,000: spheres
still falling at up to 0.3 m/s, a rebuild every ~10 steps) and saved there.  The scene then
runs ``--steps`` steps with every list-building function of ``dem.neighbors`` (and the scene's
own parts of a rebuild) wrapped in a timer, and prints, per part, the time per rebuild and the
minor page faults it took (``getrusage``: fresh arrays are paged in on first touch).  The
whole rebuild is ``Scene.rebuild_time_s`` over the rebuilds.  Only ratios measured in the same
go compare: this host's speed varies by 2x over minutes.
"""
from __future__ import annotations

import argparse
import collections
import json
import resource
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

NEIGHBOUR_PARTS = ("grid_for", "build_pairs", "carry_pair_history", "build_transpose", "build_wall_slots",
                   "carry_history")
SCENE_PARTS = ("_freeze_escaped", "place_wall_vertices", "_rebuild_fibre_slots")


def instrument():
    """Wrap the rebuild's parts in timers; returns {part: [seconds, calls, page faults]}."""
    from dem import neighbors
    from dem import scene as scene_mod
    acc = collections.defaultdict(lambda: [0.0, 0, 0])

    def timed(name, f):
        def g(*a, **k):
            f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
            t0 = time.perf_counter()
            r = f(*a, **k)
            e = acc[name]
            e[0] += time.perf_counter() - t0
            e[1] += 1
            e[2] += resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0
            return r
        return g

    for name in NEIGHBOUR_PARTS:  # Scene._rebuild calls them through the module
        setattr(neighbors, name, timed(name, getattr(neighbors, name)))
    for name in SCENE_PARTS:
        setattr(scene_mod.Scene, name, timed(name, getattr(scene_mod.Scene, name)))
    return acc


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bed", required=True, help="the (b) bed's .npz: loaded when it exists, else built and saved")
    ap.add_argument("--bed-order", choices=["as-built", "shuffled", "morton"], default="morton",
                    help="the spheres' numbering (morton: as the packers number the cases' beds)")
    ap.add_argument("--settle-steps", type=int, default=3000, help="settling steps of a bed built here")
    ap.add_argument("--steps", type=int, default=300, help="steps timed")
    ap.add_argument("--threads", type=int, default=0, help="Numba threads (0: all)")
    ap.add_argument("--json", help="write the figures to this file")
    a = ap.parse_args(argv)
    import numba
    if a.threads:
        numba.set_num_threads(a.threads)
    import bench_dem
    acc = instrument()
    sc = bench_dem.large_bed(a.bed, settle_steps=a.settle_steps, settle_vrms_m_s=0, order=a.bed_order)
    acc.clear()
    r0, t0 = sc.n_rebuilds, sc.rebuild_time_s
    w0 = time.perf_counter()
    sc.run(a.steps)
    wall = time.perf_counter() - w0
    nreb = sc.n_rebuilds - r0
    per = (sc.rebuild_time_s - t0) / max(nreb, 1)
    out = {"spheres": sc.n_spheres, "steps": a.steps, "threads": numba.get_num_threads(), "bed_order": a.bed_order,
           "wall_s": wall, "rebuilds": nreb, "rebuild_ms": per * 1e3, "pairs": int(len(sc.contact_lists()["pairs"]["i"])),
           "parts": {k: {"ms_per_call": v[0] / max(v[1], 1) * 1e3, "calls": v[1], "page_faults_per_call": v[2] / max(v[1], 1)}
                     for k, v in acc.items()}}
    print(f"{out['spheres']} spheres, {a.steps} steps on {out['threads']} threads in {wall:.2f} s: {nreb} rebuilds, "
          f"{out['rebuild_ms']:.1f} ms each")
    for k, v in sorted(out["parts"].items(), key=lambda kv: -kv[1]["ms_per_call"]):
        print(f"  {k:22s} {v['ms_per_call']:8.2f} ms  x {v['calls']:3d}   {v['page_faults_per_call']:6.0f} page faults")
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))
    from dem.jit import end_process
    end_process(0)


if __name__ == "__main__":
    main()
