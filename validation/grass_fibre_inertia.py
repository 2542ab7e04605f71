"""Which part of a grass run does the fibres' inertia move?  A small deterministic probe.

One round stud (the thesis's, faceted) among a patch of flexible tufts of the grass cases
(polyethylene, 22 mm, 10 segments, 3 deg lean, Cundall damping 0.2, fibre-steel friction
mu = 0.25): lowered to 2.94 mm above the backing, then slid sideways.  The same tufts at fibre mass scalings 1, 10 and 100;
the stud's force along and across the travel and its lift, averaged over the slide.  With no
infill and no thermal noise the run is deterministic, so a difference between scalings is a
property of the model, not a sample: which knob (damping, friction, wall contact, the speed)
makes it vanish names the mechanism.

    python validation/grass_fibre_inertia.py [--scalings 1,10,100] [--speed-mm-s 1.55]
        [--damping 0.2] [--friction-deg 14.04] [--wall-contact segments] [--out DIR]

Prints a table and writes ``probe.json`` and ``probe.png`` (force against travel) to --out.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def build(scaling: float, damping: float, friction_deg: float, wall_contact: str, patch_m: float,
          seed: int, tip_z0_m: float, plate_radius_m: float = 0.012, skin_fraction: float = 0.3):
    from dem.fibres import FibreSet, FibreSpec, lean_directions, tuft_layout
    from dem.materials import STEEL, FrictMat
    from dem.scene import Scene
    from geometry.builders import faceted_stud_surface, plate_surface
    from geometry.mesh import SurfaceMesh, merge
    sc = Scene(gravity_m_s2=(0.0, 0.0, -9.81), damping=0.2, skin_fraction=skin_fraction)
    steel = sc.add_material(STEEL)
    pe = sc.add_material(FrictMat(young_Pa=1e9, poisson=0.3, density_kg_m3=920.0, friction_deg=32.9612,
                                  name="fibre"))
    if friction_deg >= 0:
        sc.set_pair_friction(steel, pe, friction_deg)
    roots = tuft_layout(patch_m, 9e-3, 19.05e-3)
    spec = FibreSpec(young_Pa=1e9, density_kg_m3=920.0, radius_m=6e-4, height_m=0.022, segments=10)
    f = FibreSet(roots, spec, pe, direction=lean_directions(len(roots), 3.0, seed), damping=damping,
                 mass_scaling=scaling, wall_contact=wall_contact, tuft_contact=False)
    sc.add_fibres(f)
    stud = faceted_stud_surface("round")
    h = float(stud.points[:, 2].max())
    # the stud's share of the bracket plate: a disc on its base, as the tufts meet it in the case
    if plate_radius_m > 0:
        plate = plate_surface(radius_m=plate_radius_m, thickness_m=3e-3, z_bottom_m=h, mesh_size_m=3e-3)
        both = merge([stud, plate])
    else:
        both = stud
    x0 = -0.5 * patch_m + 2e-3  # over the patch's first column of tufts
    mesh = SurfaceMesh(both.points + np.array([x0, 0.0, tip_z0_m]), both.triangles)
    w = sc.add_wall(mesh, steel, name="stud", pivot=(0.0, 0.0, tip_z0_m))
    sc.set_time_step(2.5636e-4)
    return sc, f, w, len(mesh.triangles)


def run_one(scaling, a) -> dict:
    sc, f, w, n_tri = build(scaling, a.damping, a.friction_deg, a.wall_contact, a.patch_mm * 1e-3, a.seed,
                     a.tip_z0_mm * 1e-3, a.plate_mm * 1e-3, a.skin_fraction)
    t0 = time.perf_counter()
    depth = (a.tip_z0_mm - 2.94) * 1e-3
    v_low = a.lower_mm_s * 1e-3
    n_low = int(round(depth / v_low / sc.dt))
    sc.set_wall_motion(w, velocity_m_s=(0.0, 0.0, -v_low))
    low = sc.run(n_low)
    t_low = time.perf_counter() - t0
    sc.set_wall_motion(w, velocity_m_s=(0.0, 0.0, 0.0))
    sc.run(int(0.2 / sc.dt))  # settle 0.2 s
    v = a.speed_mm_s * 1e-3
    travel = a.travel_mm * 1e-3
    n_slide = int(round(travel / v / sc.dt))
    sc.set_wall_motion(w, velocity_m_s=(v, 0.0, 0.0))
    sl = sc.run(n_slide)
    wall_s = time.perf_counter() - t0
    F = sl.wall_force_N[:, w, :]
    s_mm = np.arange(1, n_slide + 1) * v * sc.dt * 1e3
    drag = -F[:, 0]
    half = n_slide // 4
    return {"scaling": scaling, "substeps": int(sc.fibre_substeps), "tufts": int(len(f.node_start) - 1), "triangles": n_tri,
            "lowering_final_up_N": float(low.wall_force_N[-1, w, 2]),
            "list_rebuilds": int(sc.n_rebuilds), "escapes": [int(e) for e in sc.fibre_escapes],
            "drag_mean_N": float(drag[half:].mean()), "drag_sd_N": float(drag[half:].std()),
            "lift_mean_N": float(F[half:, 2].mean()), "side_mean_N": float(F[half:, 1].mean()),
            "wall_s": wall_s, "lowering_wall_s": t_low, "s_mm": s_mm[::20].tolist(), "drag_N": drag[::20].tolist()}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scalings", default="1,10,100")
    p.add_argument("--speed-mm-s", type=float, default=1.55, help="slide speed (the case's tip speed at 3 deg/s on 29.6 mm: 1.55)")
    p.add_argument("--lower-mm-s", type=float, default=5.0)
    p.add_argument("--travel-mm", type=float, default=12.0)
    p.add_argument("--tip-z0-mm", type=float, default=23.0)
    p.add_argument("--patch-mm", type=float, default=40.0)
    p.add_argument("--plate-mm", type=float, default=12.0, help="radius of the plate disc on the stud's base; 0: none")
    p.add_argument("--skin-fraction", type=float, default=0.3, help="Verlet skin over the fibre radius (bare fibres)")
    p.add_argument("--damping", type=float, default=0.2)
    p.add_argument("--friction-deg", type=float, default=14.04, help="fibre-steel pair friction; -1: the smaller of the two")
    p.add_argument("--wall-contact", default="segments")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    rows = []
    for s in [float(x) for x in a.scalings.split(",")]:
        r = run_one(s, a)
        rows.append(r)
        print(f"x {s:6g}: {r['substeps']:4d} sub-steps, {r['tufts']} tufts, lowering {r['lowering_final_up_N']:8.3f} N, "
              f"drag {r['drag_mean_N']:8.4f} +- {r['drag_sd_N']:.4f} N (sd), lift {r['lift_mean_N']:8.4f} N, "
              f"side {r['side_mean_N']:8.4f} N, {r['list_rebuilds']} rebuilds, escapes {r['escapes']}  [{r['wall_s']:.1f} s, lowering {r['lowering_wall_s']:.1f} s]", flush=True)
    if a.out:
        out = Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "probe.json").write_text(json.dumps({"args": vars(a), "rows": rows}, indent=1))
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(figsize=(7, 4))
        for r in rows:
            ax.plot(r["s_mm"], r["drag_N"], lw=0.8, label=f"x {r['scaling']:g}")
        ax.set_xlabel("travel [mm]")
        ax.set_ylabel("drag on the stud [N]")
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / "probe.png", dpi=120)


if __name__ == "__main__":
    main()
    from dem.jit import end_process
    end_process(0)  # no wait on the threading layer's shutdown (dem.jit.end_process)
