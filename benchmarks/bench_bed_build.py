"""How long a case's settled bed takes to build, and where the time goes.

    python benchmarks/bench_bed_build.py --set bed.radius_m=0.001 --set bed.box_inside_m=0.19   # ~107,000 spheres of 1 mm
    python benchmarks/bench_bed_build.py --case cases/infill-rotation-sieve --threads 2 --json out.json

Builds the bed as a run does (``studsim.scene_build.build_bed``: radius growth in the enlarged
region, the cut, settling under gravity), with the bed cache off, and prints the growth stages and
the settling apart: steps, wall time, list rebuilds and particle-steps per second of each; the
spheres grown and kept; the total; and the process's peak resident memory per kept sphere.  One
build is one figure on a machine whose speed varies: compare builds run alternately in one go."""
from __future__ import annotations

import argparse
import json
import resource
import time
from pathlib import Path


class _ChunkTimer:
    """Stands where the builder takes a :class:`dem.jit.ThreadGovernor` (its ``run(scene, steps)``):
    runs each chunk on the thread count set and records it."""

    def __init__(self):
        self.chunks = []

    def run(self, scene, steps: int):
        t, r0 = time.perf_counter(), scene.n_rebuilds
        scene.run(steps)
        self.chunks.append({"spheres": scene.n_spheres, "steps": steps, "wall_s": time.perf_counter() - t,
                            "rebuilds": scene.n_rebuilds - r0, "gravity": bool(abs(scene.gravity[2]) > 0)})


def build(case: str, sets: list[str], threads: int) -> dict:
    """Build the bed of ``case`` with ``sets`` on ``threads`` threads; returns the figures (module
    docstring).  Each chunk the builder runs (a growth stage, a settling chunk) is timed."""
    import numba

    from studsim.config import load_case
    from studsim.scene_build import build_bed
    numba.set_num_threads(threads)
    cfg, _ = load_case(case, [*sets, f"solver.threads={threads}", "solver.bed_cache=false"])
    timer = _ChunkTimer()
    t0 = time.perf_counter()
    scene, top, n_settle, _ = build_bed(cfg, governor=timer)  # the builder's every chunk through the timer
    total = time.perf_counter() - t0
    chunks = timer.chunks
    grow = [c for c in chunks if not c["gravity"]]
    sett = [c for c in chunks if c["gravity"]]

    def part(cs):
        steps = sum(c["steps"] for c in cs)
        wall = sum(c["wall_s"] for c in cs)
        ps = sum(c["steps"] * c["spheres"] for c in cs)
        return {"steps": steps, "wall_s": wall, "rebuilds": sum(c["rebuilds"] for c in cs),
                "particle_steps_per_s": ps / wall if wall else float("nan")}
    peak_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {"case": case, "sets": sets, "threads": threads, "spheres_grown": grow[0]["spheres"] if grow else 0,
            "spheres_kept": scene.n_spheres, "bed_top_mm": top * 1e3, "growth": part(grow),
            "settling": {**part(sett), "steps_run": n_settle}, "stages": grow, "total_s": total,
            "peak_rss_bytes_per_kept_sphere": peak_kb * 1024 / max(scene.n_spheres, 1)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="cases/infill-rotation")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a case override, as studsim run's")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", help="also write the figures to this file")
    a = ap.parse_args(argv)
    r = build(a.case, a.set, a.threads)
    print(f"{a.case} {' '.join(a.set)} on {a.threads} thread(s): {r['spheres_grown']} spheres grown, "
          f"{r['spheres_kept']} kept, levelled top {r['bed_top_mm']:.2f} mm", flush=True)
    for name, part in (("growth", r["growth"]), ("settling", r["settling"])):
        print(f"  {name + ':':10s}{part['steps']:6d} steps {part['wall_s']:7.1f} s  {part['rebuilds']:4d} rebuilds  "
              f"{part['particle_steps_per_s'] / 1e6:.2f} M particle-steps/s")
    print(f"  total {r['total_s']:.1f} s ({r['total_s'] / 60:.1f} min); peak memory "
          f"{r['peak_rss_bytes_per_kept_sphere']:.0f} bytes a kept sphere (the whole process)")
    if a.json:
        Path(a.json).write_text(json.dumps(r, indent=1) + "\n")


if __name__ == "__main__":
    main()
    from dem.jit import end_process
    end_process(0)  # no wait on the threading layer's shutdown (dem.jit.end_process)
