"""Where does the start torque's handedness on 2 mm beds come from?  The bed, or the set-up?

For each seed the 2 mm grain-size configuration (round studs on the 20 mm ring, r = 2 mm,
``protocol.time_scale = 3``, 100 mm box) is built as a run builds it (settled bed, studs at
their start height) and lowered three ways, each from the settled bed without its contact
history (``--history pairs``: with the sphere pairs' history, mapped; ``--history all``: the
wall contacts' too, so that ``A`` is the run the case makes from that bed):

* ``A``: as built;
* ``B``: the bed mirrored (x -> -x, spheres only), the studs and box as they are;
* ``C``: everything mirrored (bed, meshes, motion): by the engine's mirror symmetry
  (``tests/test_mirror_symmetry.py``) the exact mirror image of ``A``; run on one seed as a
  check (``--check-c``).

The z torque the lowering leaves on the studs is T (the filtered torque at the lowering's
last sample, N mm; a rotation's start torque is -T).  The set-up is mirror-symmetric as a
surface, so B is A's experiment on the mirrored bed:

* mean(T_A + T_B) / 2 is the part of T that the set-up (meshes, engine) puts there whatever
  the bed: zero if the set-up is symmetric;
* mean(T_A - T_B) / 2 is the part that comes with the bed: zero if the packing process
  makes beds and their mirror images equally often.

``--case`` names another set-up, run as its case file has it (field frames off, one thread a worker):
``--case cases/infill-rotation-graded`` is the graded preset's 1 mm bed, about 11 minutes a seed.
With ``--history all``, A is the run the case makes from that bed (seed 1 of the graded preset:
the archived run's lowering torque to 12 digits), so ``--a-from`` can read A from the case's
archived runs and lower B alone (half the time):
    python validation/handedness_study.py --seeds 1-10 --workers 2 --history all \
        --case cases/infill-rotation-graded \
        --a-from studies/fine-preset-surface-1mm/results/candidate__seed{1,2,3,4,5}/summary.json \
                 studies/fine-preset-surface-start-1mm/results/seed{6,7,8,9,10}/summary.json \
        --out validation/results/handedness_graded_1mm_all.json

Usage (about 2-3 minutes a seed of one core; two workers):
    python validation/handedness_study.py --seeds 1-10 --workers 2
    python validation/handedness_study.py --seeds 1-10 --workers 2 --keep-overlaps \
        --out validation/results/handedness_2mm_overlaps.json
    python validation/handedness_study.py --seeds 1-20 --workers 2 --history pairs \
        --out validation/results/handedness_2mm_history.json
write validation/results/handedness_2mm*.json (per seed and the means with their SE); the
first with the clean start every run now has, the second with the grains that overlap the
studs where they start left in place, as runs had them before.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

#: the 2 mm grain-size configuration, on the default case only: another ``--case`` runs as it is
SETS = ["bed.radius_m=0.002", "protocol.time_scale=3", "bed.box_inside_m=0.1", "record.field_interval_s=0",
        "solver.threads=1"]
#: what every lowering here needs whatever the case: no field frames, one thread a worker
RUN_SETS = ["record.field_interval_s=0", "solver.threads=1"]
DEFAULT_CASE = ROOT / "cases" / "infill-rotation"


def base_sets(case) -> list[str]:
    """The overrides every lowering of ``case`` takes: :data:`SETS` on the default case, else :data:`RUN_SETS`."""
    return SETS if Path(case).resolve() == DEFAULT_CASE.resolve() else RUN_SETS


def _lower(scene, wall, phase, sign_x=1.0):
    from studsim import postprocess as pp
    scene.set_time_step(phase.dt)
    v = phase.velocity.copy()
    v[0] *= sign_x
    scene.set_wall_motion(wall, v, phase.omega)
    rec = scene.run(phase.steps)
    tz = rec.wall_torque_Nm[:, wall, 2] * 1e3
    filt = pp.lowpass(tz, 1.0 / phase.dt, 20.0, 3)
    return float(filt[-1]), float(rec.wall_force_N[:, wall, 2][-200:].mean()), tz


def one_seed(args):
    seed, case, extra, check_c, keep_overlaps, history, a_runs = args
    import numba
    numba.set_num_threads(1)
    from coupling.driver import KinematicDriver
    from dem.symmetry import reflected, transformed
    from geometry.builders import bracket_surface
    from studsim.config import load_case
    from studsim.scene_build import build_bed
    from studsim.specs import bracket_spec
    from studsim.stud_run import place_studs, plan_phases
    t0 = time.perf_counter()
    cfg, _ = load_case(case, base_sets(case) + list(extra) + [f"solver.seed={seed}"])
    scene, top, _, _ = build_bed(cfg)
    driver = KinematicDriver(bracket_surface(bracket_spec(cfg)))
    removed = []
    if keep_overlaps:  # the start as runs made it before the clean start: grains left inside the studs
        from studsim.scene_build import spheres_in_wall
        w, tip = driver.add_walls(scene, 1, cfg["protocol"]["start_height_m"]), cfg["protocol"]["start_height_m"]
        removed.append(-int(spheres_in_wall(scene, w).sum()))
    else:
        w, tip = place_studs(scene, cfg, driver, top, removed)
    lower = plan_phases(scene, cfg, w)[0]
    out = {"seed": seed, "spheres": int(scene.n_spheres), "bed_top_mm": top * 1e3, "tip_start_mm": tip * 1e3,
           "lower_steps": lower.steps,
           "spheres_removed_at_start": max(removed[0], 0), "spheres_left_in_studs": max(-removed[0], 0)}
    if a_runs is not None:  # A is the case's own run of this bed, archived: its lowering is not repeated
        run = a_runs[seed]
        if run.get("spheres") != out["spheres"] or abs(run.get("tip_start_m", -1.0) - tip) > 1e-12:
            raise SystemExit(f"--a-from: the archived run of seed {seed} ({run.get('spheres')} spheres, tips at "
                             f"{run.get('tip_start_m')} m) is not this bed ({out['spheres']}, {tip} m)")
        a = (run["lowering_final_torque_z_Nmm"], None, None)  # its force is filtered another way
    else:
        a = _lower(transformed(scene, None, history=history), w, lower)
    b = _lower(reflected(scene, 0, walls=False, history=history), w, lower)
    out.update(T_A_Nmm=a[0], T_B_Nmm=b[0], Fz_A_N=a[1], Fz_B_N=b[1], A_from_archive=a_runs is not None)
    if check_c:
        c = _lower(reflected(scene, 0, reverse_windings=False, history=history), w, lower, sign_x=-1.0)
        out["C_is_mirror_of_A_to_the_bit"] = bool(np.array_equal(c[2], -a[2]))
    out["wall_s"] = time.perf_counter() - t0
    print(json.dumps(out), flush=True)
    return out


def mean_se(x):
    x = np.asarray(x, float)
    return float(x.mean()), float(x.std(ddof=1) / math.sqrt(len(x))) if len(x) > 1 else float("nan")


def parse_seeds(s: str) -> list[int]:
    out = []
    for part in s.split(","):
        if "-" in part:
            a, b = part.split("-")
            out += list(range(int(a), int(b) + 1))
        else:
            out.append(int(part))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="1-10")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--case", default=str(DEFAULT_CASE),
                    help="the case (default: the thesis's, at the 2 mm grain-size configuration; another case as it is)")
    ap.add_argument("--set", action="append", default=[], help="extra key=value (as studsim run --set)")
    ap.add_argument("--check-c", action="store_true", help="also run the full mirror C on the first seed")
    ap.add_argument("--keep-overlaps", action="store_true",
                    help="leave the grains that overlap the studs where they start (the start before the clean "
                         "start; protocol.start = \"height\" only)")
    ap.add_argument("--history", choices=("none", "pairs", "all"), default="none",
                    help="the settled bed's contact history carried into both lowerings: none, the sphere "
                         "pairs' (mapped onto the mirrored bed), or all (the wall contacts' too, each moved "
                         "onto the triangle under its mirrored contact point: A is then the case's own run)")
    ap.add_argument("--a-from", nargs="+", default=None, metavar="SUMMARY",
                    help="summary.json files of the case's own runs (studsim run or a sweep's archive), one per "
                         "seed: with --history all A is that run (the lowering's torque and force read from its "
                         "summary), so only B is lowered")
    ap.add_argument("--out", default=str(ROOT / "validation" / "results" / "handedness_2mm.json"))
    a = ap.parse_args(argv)
    seeds = parse_seeds(a.seeds)
    a_runs = None
    if a.a_from is not None:
        if a.history != "all" or a.keep_overlaps:
            ap.error("--a-from needs --history all (and no --keep-overlaps): only then is A the case's own run")
        if a.check_c:
            ap.error("--check-c compares C with A's lowering, which --a-from does not run")
        a_runs = {}
        for f in a.a_from:
            d = json.loads(Path(f).read_text())
            a_runs[int(d["seed"])] = d
        missing = sorted(set(seeds) - set(a_runs))
        if missing:
            ap.error(f"--a-from has no run of seed(s) {missing}")
    print(f"{len(seeds)} seeds, {a.workers} workers: each builds its bed and lowers it "
          + ("once (B; A is the archived run)" if a_runs is not None else "twice"), flush=True)
    jobs = [(s, a.case, tuple(a.set), a.check_c and k == 0, a.keep_overlaps, a.history, a_runs)
            for k, s in enumerate(seeds)]
    with ProcessPoolExecutor(a.workers) as ex:
        rows = list(ex.map(one_seed, jobs))
    TA = [r["T_A_Nmm"] for r in rows]
    TB = [r["T_B_Nmm"] for r in rows]
    res = {"configuration": base_sets(a.case) + a.set, "case": Path(a.case).name, "keep_overlaps": a.keep_overlaps,
           "history": a.history, "A_from": a.a_from,
           "rows": rows,
           "T_A_Nmm": mean_se(TA), "T_B_Nmm": mean_se(TB),
           "setup_part_Nmm": mean_se([(x + y) / 2 for x, y in zip(TA, TB)]),
           "bed_part_Nmm": mean_se([(x - y) / 2 for x, y in zip(TA, TB)]),
           "corr_A_B": float(np.corrcoef(TA, TB)[0, 1]) if len(TA) > 2 else float("nan")}
    Path(a.out).write_text(json.dumps(res, indent=1) + "\n")
    for k in ("T_A_Nmm", "T_B_Nmm", "setup_part_Nmm", "bed_part_Nmm"):
        m, se = res[k]
        print(f"{k}: {m:+.1f} +- {se:.1f} ({m / se if se > 0 else float('nan'):+.1f} SE)")
    print(f"corr(T_A, T_B) = {res['corr_A_B']:+.2f}; -> {a.out}")


if __name__ == "__main__":
    main()
