"""The first run's compilation: a case run from an empty Numba cache, timed per kernel.

    python benchmarks/bench_compile.py [--case cases/quick-rotation] [--rounds 1] [--json FILE]

Each round runs the case in a fresh process with an empty ``NUMBA_CACHE_DIR`` (one thread,
no bed cache), records Numba's ``numba:compile`` events, and then runs it again from the
cache it filled.  It prints the cold and warm wall times (their difference is what a first
run pays for compiling), the time inside compilation, and the kernels with the most
compilation time of their own (a kernel's time less the kernels it compiled on the way:
Numba compiles a called kernel inside its caller's typing).  Environment variables pass
through, so ``NUMBA_OPT=2 python benchmarks/bench_compile.py`` measures another LLVM
optimisation level.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _child(case: str, out: str, events_json: str) -> None:
    import numba.core.event as ev
    rec = ev.RecordingListener()
    ev.register("numba:compile", rec)
    import studsim
    t0 = time.perf_counter()
    studsim.run(case, ["solver.threads=1", "solver.bed_cache=false", "record.plots=false"], out, progress=False)
    wall = time.perf_counter() - t0
    starts, rows = {}, []
    for ts, e in rec.buffer:
        disp = (e.data or {}).get("dispatcher")
        name = getattr(getattr(disp, "py_func", None), "__module__", "?") + "." + getattr(
            getattr(disp, "py_func", None), "__qualname__", str(disp))
        sig = str((e.data or {}).get("args", ""))
        if e.is_start:
            starts[(name, sig)] = ts
        else:
            rows.append({"name": name, "sig": sig[:200], "start": starts.pop((name, sig), ts), "end": ts})
    # exclusive time: a compile's span less the spans of the compiles nested in it
    rows.sort(key=lambda r: (r["start"], -r["end"]))
    for r in rows:
        inner = [q for q in rows if q is not r and q["start"] >= r["start"] and q["end"] <= r["end"]]
        # only the outermost nested ones count (their own nested ones are inside them)
        top = [q for q in inner if not any(p is not q and p["start"] <= q["start"] and q["end"] <= p["end"]
                                           for p in inner)]
        r["total_s"] = r["end"] - r["start"]
        r["self_s"] = r["total_s"] - sum(q["end"] - q["start"] for q in top)
    outer = [r for r in rows if not any(q is not r and q["start"] <= r["start"] and r["end"] <= q["end"]
                                        for q in rows)]
    Path(events_json).write_text(json.dumps({"wall_s": wall, "compile_s": sum(r["total_s"] for r in outer),
                                             "kernels": rows}))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--case", default=str(ROOT / "cases" / "quick-rotation"))
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--top", type=int, default=12)
    ap.add_argument("--json", help="also write the figures to this file")
    ap.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        _child(*a.child)
        return
    results = []
    for k in range(a.rounds):
        with tempfile.TemporaryDirectory() as td:
            env = dict(os.environ, NUMBA_CACHE_DIR=str(Path(td) / "numba"), MPLBACKEND="Agg")
            walls = {}
            for label in ("cold", "warm"):
                ev_file = Path(td) / f"{label}.json"
                t0 = time.perf_counter()
                subprocess.run([sys.executable, __file__, "--child", a.case, str(Path(td) / label), str(ev_file)],
                               env=env, check=True)
                walls[label] = {"process_s": time.perf_counter() - t0, **json.loads(ev_file.read_text())}
        cold, warm = walls["cold"], walls["warm"]
        own = {}
        for r in cold["kernels"]:
            own[r["name"]] = own.get(r["name"], 0.0) + r["self_s"]
        ranked = sorted(own.items(), key=lambda kv: -kv[1])
        top = ranked[: a.top]
        res = {"round": k + 1, "cold_process_s": cold["process_s"], "warm_process_s": warm["process_s"],
               "cold_run_s": cold["wall_s"], "warm_run_s": warm["wall_s"], "compile_s": cold["compile_s"],
               "warm_compile_s": warm["compile_s"], "kernels_own_s": dict(ranked),
               "numba_opt": os.environ.get("NUMBA_OPT", "3 (Numba's default)")}
        results.append(res)
        print(f"round {k + 1}: cold run {res['cold_run_s']:.1f} s (process {res['cold_process_s']:.1f} s), warm run "
              f"{res['warm_run_s']:.1f} s; compiling {res['compile_s']:.1f} s in this process "
              f"(NUMBA_OPT {res['numba_opt']})", flush=True)
        for name, s in top:
            print(f"  {s:7.1f} s  {name}")
    if a.json:
        Path(a.json).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
