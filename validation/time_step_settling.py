"""How a bed settles at larger time steps: the levelled r = 2 mm bed of the time-step study
(studies/time-step-2mm) built at several fractions of the Rayleigh step, with the kinetic
energy a grain has left when the settling stops, the steps it took, the grains lost and the
levelled top.  A stable step lets the bed come to rest (below solver.settle_ke_per_sphere_J);
an unstable one heats it (numerical energy the damping cannot take out) or blows it up.

    python validation/time_step_settling.py [--factors 0.2,0.24,0.28,0.32,0.36] [--seed 1]

Writes validation/results/time_step_settling.json (one row per factor).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SETS = ["protocol.time_scale=3", "bed.box_inside_m=0.1", "bed.level_top_m=0.022", 'protocol.start="light-contact"',
        "protocol.lower_depth_m=0.017", "bed.radius_m=0.002", "bed.fill_height_m=0.030", "solver.threads=1",
        "solver.bed_cache=false"]


def main(argv=None) -> int:
    from studsim.config import load_case
    from studsim.errors import UserError
    from studsim.scene_build import build_bed
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--factors", default="0.2,0.24,0.28,0.32,0.36")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default=str(ROOT / "validation" / "results" / "time_step_settling.json"))
    a = ap.parse_args(argv)
    rows = []
    for f in [float(x) for x in a.factors.split(",")]:
        cfg, _ = load_case(ROOT / "cases" / "infill-rotation", [*SETS, f"solver.time_step_factor={f}",
                                                                 f"solver.seed={a.seed}"])
        t = time.perf_counter()
        row = {"time_step_factor": f, "seed": a.seed}
        try:
            sc, top, n, frac = build_bed(cfg)
            row.update(settled=True, spheres=sc.n_spheres, settle_steps=n, bed_top_mm=top * 1e3, dt_s=sc.dt,
                       ke_per_grain_J=sc.kinetic_energy() / sc.n_spheres,
                       came_to_rest=bool(sc.kinetic_energy() / sc.n_spheres < cfg["solver"]["settle_ke_per_sphere_J"]))
        except UserError as e:
            row.update(settled=False, refused=str(e))
        row["wall_s"] = time.perf_counter() - t
        rows.append(row)
        print(json.dumps(row), flush=True)
    Path(a.out).write_text(json.dumps({"what": __doc__.split("\n\n")[0], "settle_ke_per_sphere_J": 1e-9,
                                       "rows": rows}, indent=1) + "\n")
    print(a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
