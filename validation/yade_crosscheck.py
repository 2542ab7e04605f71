"""Cross-check the DEM against Yade on the thesis's rotation case.

Runs the same scene in Yade and in ``studsim``: the same packing, box and stud triangles,
materials, time step, 8000 settling steps (App. H's ``spheres_fall``), tips at 22 mm, lowering
19.06 mm at 0.444 mm/s, rotation 60 deg at 1 deg/s, and compares the filtered torque (average,
maximum, App. F), the vertical force while lowering and the spheres each engine loses.

    apt-get install yade                       # Yade 2023.02a on Debian 12; not a project dependency
    python validation/yade_crosscheck.py --out out/yade-crosscheck                 # thesis packing, 15220 kg/m3
    python validation/yade_crosscheck.py --out out/yade-crosscheck --facets 0      # the gmsh stud meshes
    python validation/yade_crosscheck.py --out out/yade-crosscheck --packing cut --seed 2

``--packing yade`` (default) makes the bed with Yade's own ``pack.randomDensePack`` called with
the arguments of App. H (``inAlignedBox`` 0-25 mm, ``spheresInCell=2732``, r = 4 mm), the
thesis's bed; ``--packing cut`` uses ``studsim``'s ``bed.packing = "cut"`` with ``--seed``.
Both engines start from that packing.  Writes ``crosscheck.json``, ``crosscheck.md`` and
``crosscheck.png`` (torque against angle, lowering force against depth) under ``--out``.
A run takes about 15 min of Yade (one thread) and 3-4 min of ``studsim`` (one thread) at
15220 kg/m3 with the faceted studs; the gmsh meshes make Yade about 3x slower.
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CASE = ROOT / "cases" / "infill-rotation"

# Yade's side: y is up in the thesis's scripts; here both engines use z up, floor at z = 0.
YADE_PACK = r'''
import sys
from yade import pack
pred = pack.inAlignedBox((-.10615, -.10615, 0), (.10615, .10615, .025))
sp = pack.randomDensePack(pred, spheresInCell=2732, radius=.004, returnSpherePack=True)  # App. H
with open(sys.argv[1], "w") as f:
    f.write("x_m,y_m,z_m,radius_m\n")
    for c, r in sp:
        f.write("%.9e,%.9e,%.9e,%.9e\n" % (c[0], c[1], c[2], r))
'''

#: Yade-side helper, pasted into the Yade scripts: the z torque about the origin of the contacts
#: on bodies ``ids``, from each contact's point and force [N m]
YADE_CONTACT_TORQUE = r'''
def contact_torque_z(ids):
    T = 0.0
    for i in ids:
        for I in O.bodies[i].intrs():
            if I.isReal:
                f = I.phys.normalForce + I.phys.shearForce
                f = -f if I.id1 == i else f
                c = I.geom.contactPoint
                T += c[0] * f[1] - c[1] * f[0]
    return T
'''

YADE_RUN = r'''
import sys, json, time
import numpy as np
from yade import utils
a = json.load(open(sys.argv[1]))
out = a["out"]
g = np.load(a["geometry"])
P = np.loadtxt(a["packing"], delimiter=",", skiprows=1)
rub = O.materials.append(FrictMat(frictionAngle=radians(a["infill_friction_deg"]), young=a["infill_young_Pa"],
                                  density=a["density_kg_m3"], poisson=a["infill_poisson"]))
steel = O.materials.append(FrictMat(young=200e9, density=8050, poisson=.3))  # App. H (friction: Yade's 0.5 rad)
for x, y, z, r in P:
    O.bodies.append(utils.sphere((x, y, z), r, material=rub))
def facets(pts, tris, dz):
    return [O.bodies.append(utils.facet([Vector3(pts[k][0], pts[k][1], pts[k][2] + dz) for k in t], fixed=True,
                                        material=steel)) for t in tris]
facets(g["box_p"], g["box_t"], 0.0)
O.dt = a["dt_s"]
O.engines = [ForceResetter(), InsertionSortCollider([Bo1_Sphere_Aabb(), Bo1_Facet_Aabb()]),
             InteractionLoop([Ig2_Sphere_Sphere_ScGeom(), Ig2_Facet_Sphere_ScGeom()],
                             [Ip2_FrictMat_FrictMat_FrictPhys()],
                             [Law2_ScGeom_FrictPhys_CundallStrack(sphericalBodies=a["facet_torque"] == "lever")]),
             NewtonIntegrator(damping=a["damping"], gravity=(0, 0, -9.81))]
t0 = time.time()
O.run(a["settle_steps"], True)
def spheres():
    return np.array([[b.state.pos[0], b.state.pos[1], b.state.pos[2], b.shape.radius] for b in O.bodies
                     if isinstance(b.shape, Sphere)])
np.save(out + "/yade_settled.npy", spheres())
studs = facets(g["st_p"], g["st_t"], a["tip_start_m"])
te = TranslationEngine(translationAxis=(0, 0, 1), velocity=-a["lower_speed_m_s"], ids=studs)
fr = ForceRecorder(ids=studs, file=out + "/yade_lower.dat", iterPeriod=1)
O.engines = O.engines + [te, fr]
O.run(a["lower_steps"], True)
np.save(out + "/yade_lowered.npy", spheres())
te.dead = True
fr.dead = True
re = RotationEngine(ids=studs, rotationAxis=(0, 0, 1), angularVelocity=a["omega_rad_s"], rotateAroundZero=True,
                    zeroPoint=(0, 0, 0))
tr = TorqueRecorder(ids=studs, file=out + "/yade_rotate.dat", iterPeriod=1, rotationAxis=(0, 0, 1),
                    zeroPoint=(0, 0, 0))
# the torque from each contact's point and force (what studsim records): under App. H's law
# TorqueRecorder sums O.forces.t, which Law2 takes with a 2 r lever along the normal for a facet
# contact (tests/test_yade_parity.py), so it is another torque
contact_torque = []
def record_contact_torque():
    contact_torque.append(contact_torque_z(studs))
O.engines = O.engines + [re, tr]
if a["facet_torque"] == "lever":
    O.engines = O.engines + [PyRunner(command="record_contact_torque()", iterPeriod=a["contact_torque_every"])]
O.run(a["rotate_steps"], True)
if contact_torque:
    np.save(out + "/yade_rotate_contact.npy", np.array(contact_torque))
np.save(out + "/yade_final.npy", spheres())
import yade.config
json.dump({"wall_time_s": time.time() - t0, "steps": O.iter, "version": yade.config.version}, open(out + "/yade_meta.json", "w"))
'''


def yade_exe() -> str:
    exe = shutil.which("yade")
    if not exe:
        sys.exit("yade_crosscheck: Yade is not installed (apt-get install yade)")
    return exe


def run_yade(script: str, args: list[str], log: Path):
    with open(log, "w") as f:
        subprocess.run([yade_exe(), "-n", "-x", script, *args], check=True, stdout=f, stderr=subprocess.STDOUT)


def lost(P, half: float) -> int:
    """Spheres out of the box: below the floor or beyond a side wall."""
    return int(np.sum((P[:, 2] < 0) | np.any(np.abs(P[:, :2]) > half, axis=1)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out/yade-crosscheck")
    ap.add_argument("--density", type=float, default=15220.0, help="infill density [kg/m3] (App. D: 15220, 1522)")
    ap.add_argument("--packing", choices=("yade", "cut", "grow"), default="yade",
                    help="yade: Yade's randomDensePack as App. H; cut / grow: studsim's bed.packing with --seed")
    ap.add_argument("--seed", type=int, default=1, help="--packing cut: the packing seed")
    ap.add_argument("--facets", type=int, default=32, help="studs.facets (0: gmsh meshes)")
    ap.add_argument("--fast", action="store_true", help="lower ten times faster (protocol.fast)")
    ap.add_argument("--rotation-deg", type=float, default=60.0, help="rotation (a short one checks the set-up)")
    ap.add_argument("--threads", type=int, default=1, help="studsim threads")
    ap.add_argument("--skip-yade", action="store_true", help="reuse the Yade results already in --out")
    ap.add_argument("--facet-torque", choices=("contact-point", "lever"), default="contact-point",
                    help="contact-point: Yade's Law2 with sphericalBodies=False, so that TorqueRecorder sums each "
                         "contact's point x force (what studsim records; the spheres move as with the default "
                         "law); lever: App. H's default law (a facet's contact torques on a 2 r lever), with the "
                         "contact-point torque recorded beside it by a Python loop (--contact-torque-every)")
    ap.add_argument("--contact-torque-every", type=int, default=1,
                    help="--facet-torque lever: record the contact-point torque every N steps (a Python loop over "
                         "the stud's contacts: every step makes Yade's rotation about 4x slower)")
    a = ap.parse_args(argv)
    from studsim import postprocess as pp
    from studsim.config import load_case
    from studsim.runner import run
    from studsim.scene_build import INFILL, STEEL, base_scene, time_step_for
    from studsim.specs import bracket_spec
    from studsim.stud_run import plan_phases
    from dem.packing import bed_top, cut_pack, grow_pack, load_packing, save_packing
    from geometry.builders import box_surface, bracket_surface

    tag = f"rho{a.density:g}_{a.packing}{a.seed if a.packing != 'yade' else ''}_f{a.facets}" + ("_fast" if a.fast else "") + (
        f"_rot{a.rotation_deg:g}" if a.rotation_deg != 60 else "")
    out = (Path(a.out) / tag).resolve()
    out.mkdir(parents=True, exist_ok=True)
    sets = [f"materials.infill.density_kg_m3={a.density}", f"studs.facets={a.facets}", "solver.settle_steps_min=8000",
            "solver.settle_steps_max=8000", f"solver.threads={a.threads}", f"protocol.fast={str(a.fast).lower()}",
            "record.field_interval_s=0", f"protocol.rotation_deg={a.rotation_deg}"]
    cfg, _ = load_case(CASE, sets)
    packing = out / "packing.csv"
    if not packing.exists():
        if a.packing == "yade":
            (out / "yade_pack.py").write_text(YADE_PACK)
            run_yade(str(out / "yade_pack.py"), [str(packing)], out / "yade_pack.log")
        else:
            b = cfg["bed"]
            L = b["box_inside_m"]
            scene = base_scene(cfg)
            pack = cut_pack if a.packing == "cut" else grow_pack
            frac = b["packing_fraction"] if a.packing == "cut" else 0.50  # grow: the earlier default bed
            pts, _ = pack((-L / 2, -L / 2, 0), (L / 2, L / 2, b["fill_height_m"]), b["radius_m"],
                          frac, a.seed, scene.materials[INFILL])
            save_packing(packing, pts, b["radius_m"])
    cfg, path = load_case(CASE, sets + ["bed.packing=\"file\"", f"bed.packing_file=\"{packing}\""])
    pos0, r0 = load_packing(packing)

    # the scene both engines run: time step and phases from studsim's own planning
    br = bracket_surface(bracket_spec(cfg))
    scene = base_scene(cfg)
    scene.add_spheres(pos0, r0, INFILL)
    box = box_surface(cfg["bed"]["box_inside_m"], cfg["bed"]["box_wall_height_m"])
    w = scene.add_wall(br, STEEL, name="studs", pivot=(0.0, 0.0, 0.0))
    tip = cfg["protocol"]["start_height_m"]
    scene.move_wall(w, (0.0, 0.0, tip))
    dt, _ = time_step_for(scene, cfg, 0.0)
    scene.set_time_step(dt)
    phases = {p.name: p for p in plan_phases(scene, cfg, w)}
    geom = out / "geometry.npz"
    np.savez(geom, box_p=box.points, box_t=box.triangles, st_p=br.points, st_t=br.triangles)
    m = cfg["materials"]["infill"]
    args = {"out": str(out), "geometry": str(geom), "packing": str(packing), "density_kg_m3": a.density,
            "infill_young_Pa": m["young_Pa"], "infill_poisson": m["poisson"], "infill_friction_deg": m["friction_deg"],
            "damping": cfg["solver"]["damping"], "dt_s": dt, "settle_steps": 8000, "tip_start_m": tip,
            "lower_speed_m_s": -phases["lower"].velocity[2], "lower_steps": phases["lower"].steps,
            "omega_rad_s": float(phases["rotate"].omega[2]), "rotate_steps": phases["rotate"].steps,
            "facet_torque": a.facet_torque, "contact_torque_every": a.contact_torque_every}
    for k in ("lower", "rotate"):
        if abs(phases[k].dt - dt) > 1e-15 * dt:
            sys.exit(f"yade_crosscheck: the {k} phase has its own dt ({phases[k].dt}); not supported here")
    (out / "yade_args.json").write_text(json.dumps(args, indent=1))
    if not (a.skip_yade and (out / "yade_meta.json").exists()):
        (out / "yade_run.py").write_text(YADE_CONTACT_TORQUE + YADE_RUN)
        t = time.time()
        run_yade(str(out / "yade_run.py"), [str(out / "yade_args.json")], out / "yade_run.log")
        print(f"Yade: {time.time() - t:.0f} s")
    s = run(cfg, out=out / "studsim", force=True, progress=False).summary

    # compare
    half = cfg["bed"]["box_inside_m"] / 2
    L = 2 * half
    fs = 1.0 / dt
    yr = np.loadtxt(out / "yade_rotate.dat")
    yl = np.loadtxt(out / "yade_lower.dat")
    ty = dt * np.arange(1, len(yr) + 1)
    Ty_rec = pp.lowpass(yr[:, 1] * 1e3, fs)  # TorqueRecorder: + resists the rotation here
    my_rec = pp.rotation_metrics(ty, Ty_rec)
    cpath = out / "yade_rotate_contact.npy"  # the contact-point torque (runs made before it lack it)
    yargs = json.loads((out / "yade_args.json").read_text())
    every = int(yargs.get("contact_torque_every", 1))
    contact_law = yargs.get("facet_torque") == "contact-point"  # TorqueRecorder is the contact-point torque
    if cpath.exists():
        tc = np.load(cpath)[: len(ty) // every]
        tyc = every * dt * np.arange(1, len(tc) + 1)  # PyRunner fires every `every` steps of the rotation
        Ty = pp.lowpass(-tc * 1e3, fs / every)  # the torque on the studs, negated: + resists, as TorqueRecorder writes it
        my = pp.rotation_metrics(tyc, Ty)
    else:
        Ty, my = Ty_rec, my_rec
    d = np.genfromtxt(out / "studsim" / "timeseries.csv", delimiter=",", names=True)
    rot = d[d["phase"] == 1]
    low = d[d["phase"] == 0]
    depth_y = (yl[:, 0] - yl[0, 0] + 1) * dt * args["lower_speed_m_s"] * 1e3
    bins = np.arange(2, 20, 2)
    force = [{"depth_mm": float(b), "yade_N": float(yl[np.abs(depth_y - b) < 1, 3].mean()),
              "studsim_N": float(low["force_z_N"][np.abs(low["depth_mm"] - b) < 1].mean())} for b in bins]
    ys = np.load(out / "yade_settled.npy")
    ymeta = json.loads((out / "yade_meta.json").read_text())
    res = {"density_kg_m3": a.density, "packing": a.packing, "seed": a.seed if a.packing != "yade" else None,
           "facets": a.facets, "fast": a.fast, "spheres": len(pos0), "dt_s": dt, "tip_start_m": tip,
           "stud_triangles": len(br.triangles),
           "yade": {"version": ymeta["version"], "average_torque_Nmm": my["average"], "maximum_torque_Nmm": my["maximum"],
                    "torque_from": "TorqueRecorder with Law2 sphericalBodies=False (the contact-point torque)"
                    if contact_law else ("contact points" + (f", every {every} steps" if every > 1 else ""))
                    if cpath.exists() else "TorqueRecorder",
                    "torque_recorder_average_Nmm": my_rec["average"], "torque_recorder_maximum_Nmm": my_rec["maximum"],
                    "bed_top_after_settling_m": bed_top(ys[:, :3], ys[:, 3], (-half, -half), (half, half)),
                    "spheres_lost": lost(np.load(out / "yade_final.npy"), half), "wall_time_s": ymeta["wall_time_s"]},
           "studsim": {"version": s["version"], "git_commit": s["git_commit"], "average_torque_Nmm": s["average_torque_Nmm"],
                       "maximum_torque_Nmm": s["maximum_torque_Nmm"], "bed_top_after_settling_m": s["bed_top_m"],
                       "spheres_lost": s["spheres_lost"], "wall_time_s": s["wall_time_s"], "threads": s["threads"]},
           "lowering_force": force}
    (out / "crosscheck.json").write_text(json.dumps(res, indent=1))
    rows = ["| | Yade | studsim |", "|---|---|---|"]
    for k, lab in (("average_torque_Nmm", "average torque [N.mm]"), ("maximum_torque_Nmm", "maximum torque [N.mm]"),
                   ("bed_top_after_settling_m", "levelled bed top after settling [m]"), ("spheres_lost", "spheres lost"),
                   ("wall_time_s", "wall time [s]")):
        rows.append(f"| {lab} | {res['yade'][k]:.4g} | {res['studsim'][k]:.4g} |")
    for f in force:
        rows.append(f"| vertical force at {f['depth_mm']:.0f} mm depth [N] | {f['yade_N']:.3g} | {f['studsim_N']:.3g} |")
    (out / "crosscheck.md").write_text(f"# {tag}: {len(pos0)} spheres, dt {dt:.5g} s, {len(br.triangles)} stud "
                                       f"triangles, Yade {ymeta['version']}\n\n" + "\n".join(rows) + "\n")
    print((out / "crosscheck.md").read_text())
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    ax[0].plot(np.degrees(args["omega_rad_s"] * (tyc if cpath.exists() else ty)[: len(Ty)]), Ty,
               label=f"Yade {ymeta['version']}")
    col = "resisting_torque_filtered_Nmm" if "resisting_torque_filtered_Nmm" in rot.dtype.names else "resisting_filtered"
    ax[0].plot(rot["angle_deg"], rot[col], label="studsim")
    ax[0].set(xlabel="rotation [deg]", ylabel="resisting torque, 20 Hz low-pass [N.mm]", title=tag)
    ax[1].plot(depth_y, pp.lowpass(yl[:, 3], fs), label="Yade")
    ax[1].plot(low["depth_mm"], low["force_z_filtered_N"], label="studsim")
    ax[1].set(xlabel="lowering depth [mm]", ylabel="vertical force on the studs [N]")
    for x in ax:
        x.legend()
        x.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "crosscheck.png", dpi=110)
    return res


if __name__ == "__main__":
    main()
    from dem.jit import end_process
    end_process(0)  # a hung exit would stall yade_ensemble.py, which waits on this process
