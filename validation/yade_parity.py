"""Yade parity suite: small deterministic scenes in which studsim's DEM and Yade must agree,
because nothing in them is chaotic.  Yade's traces are recorded once and committed under
``tests/fixtures/yade_parity/`` (with the Yade version and this script's scene parameters);
``tests/test_yade_parity.py`` runs studsim on the same scenes in CI and compares, so
"Yade's contact law" is a claim checked on every change, without Yade installed.

    apt-get install yade                              # Yade 2023.02a on Debian 12; not a dependency
    python validation/yade_parity.py --record         # run Yade, write the fixtures
    python validation/yade_parity.py                  # compare studsim with the fixtures, print a table

Scenes (SI units; Yade's FrictMat / Ip2_FrictMat_FrictMat_FrictPhys / Law2_ScGeom_FrictPhys_CundallStrack,
NewtonIntegrator; studsim's dem.engine):

- ``press``: a sphere held fixed, a horizontal facet pair lowered onto it at 0.05 m/s and
  raised again: the normal force against the overlap (kn of eq. 2.1, linear);
- ``slide``: a sphere released on a facet tilted 35 degrees, friction 20 degrees: it slides
  and spins up (the Coulomb cap, the shear history, the contact-point torque);
- ``oblique``: a spinning sphere thrown obliquely at a fixed one, no gravity: the normal and
  tangential forces and torques of a sphere-sphere contact (eqs 2.1-2.6);
- ``damped-fall``: a sphere falling with Cundall's damping 0.2 and no contact (Yade's
  non-viscous damping, F (1 - d sign(F v)), component by component);
- ``edge``: a sphere pressed onto the shared edge of two coplanar facets: Yade's
  one-contact-per-facet rule sums one contact per facet, twice the force of a flat face,
  while studsim's closest-feature rule keeps one contact with the surface; the suite checks
  that the ratio is 2, the expected difference, not that the forces agree.

- ``vertex``: an inverted square pyramid lowered onto a fixed sphere directly under its apex:
  every one of the four faces' nearest point is the apex, so Yade makes four contacts (four
  times the force) where studsim makes one; the suite checks the ratio 4;
- ``column``: three spheres stacked on a floor settle under gravity (Cundall damping 0.2),
  then a plate is lowered 0.2 mm onto them at 0.02 m/s and held: force against displacement
  through four contacts in series (two sphere-facet, two sphere-sphere);
- ``stud-turn``: a square stud (a 10 mm prism of triangles) turned 6 degrees at 2 rad/s
  about its axis among four spheres resting on a floor against its faces: the torque on the
  stud about its axis, one sphere's path; the contacts stay on face interiors, 2.8 mm from the
  faces' diagonals, so both engines make one contact per sphere and face.

Each trace holds, every ``record_every`` steps: the free sphere's position, velocity and
angular velocity, and the force on the facets (or on the fixed sphere); with
``measure_torque``, the torque on the facets about the origin.  ``floor``: a second, fixed
facet set (its forces not measured).
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = ROOT / "tests" / "fixtures" / "yade_parity"

RUBBER = {"young_Pa": 3.0e6, "poisson": 0.48, "density_kg_m3": 9615.2, "friction_deg": 20.0}
STEEL = {"young_Pa": 200e9, "poisson": 0.3, "density_kg_m3": 8050.0, "friction_deg": 28.6479}
R = 0.004


def _square(half, z=0.0):
    """Two triangles of a square of half width ``half`` in the plane z, normal +z."""
    p = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]])
    return p, np.array([[0, 1, 2], [0, 2, 3]])


def _tilt_y(p, deg):
    a = np.radians(deg)
    rot = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    return p @ rot.T


def scenes() -> dict:
    """The scenes, as plain data both engines build from."""
    out = {}
    # the facet pair 0.2 mm above the sphere's top; the sphere under one triangle, 5.7 mm from
    # the shared diagonal (a contact on the diagonal is the edge scene's)
    p, t = _square(0.01, R + 0.0002)
    out["press"] = dict(gravity=[0, 0, 0], damping=0.0, dt=2e-6, record_every=20,
                        spheres=[dict(pos=[0.004, -0.004, 0], radius=R, vel=[0, 0, 0], angvel=[0, 0, 0], fixed=True,
                                      mat="rubber")],
                        facets=dict(points=p.tolist(), triangles=t.tolist(), mat="steel"),
                        motion=[dict(steps=6000, velocity=[0, 0, -0.05]), dict(steps=6000, velocity=[0, 0, 0.05])],
                        measure="facet_force")
    p, t = _square(0.05)
    p = _tilt_y(p, 35.0)
    n = _tilt_y(np.array([[0.0, 0.0, 1.0]]), 35.0)[0]
    start = _tilt_y(np.array([[0.02, -0.03, 0.0]]), 35.0)[0]  # in one triangle, clear of the diagonal all the way
    # released at the overlap that carries its weight's normal part (kn = E R for rubber on rubber),
    # with Cundall's damping: a sphere dropped onto an undamped contact would bounce for ever, and
    # a force sampled on an oscillation tells the phase, not the law
    m = RUBBER["density_kg_m3"] * 4.0 / 3.0 * np.pi * R**3
    delta = m * 9.81 * np.cos(np.radians(35.0)) / (RUBBER["young_Pa"] * R)
    out["slide"] = dict(gravity=[0, 0, -9.81], damping=0.2, dt=2e-6, record_every=100,
                        spheres=[dict(pos=(start + n * (R - delta)).tolist(), radius=R, vel=[0, 0, 0], angvel=[0, 0, 0],
                                      fixed=False, mat="rubber")],
                        facets=dict(points=p.tolist(), triangles=t.tolist(), mat="rubber"),
                        motion=[dict(steps=40000, velocity=[0, 0, 0])], measure="facet_force")
    out["oblique"] = dict(gravity=[0, 0, 0], damping=0.0, dt=2e-6, record_every=20,
                          spheres=[dict(pos=[0, 0, 0], radius=R, vel=[0, 0, 0], angvel=[0, 0, 0], fixed=True,
                                        mat="rubber"),
                                   dict(pos=[-0.0085, 0.0, 0.003], radius=0.003, vel=[0.5, 0.05, -0.12],
                                        angvel=[10.0, -40.0, 25.0], fixed=False, mat="rubber")],
                          facets=None, motion=[dict(steps=6000, velocity=[0, 0, 0])], measure="sphere0_force")
    out["damped-fall"] = dict(gravity=[0, 0, -9.81], damping=0.2, dt=1e-5, record_every=50,
                              spheres=[dict(pos=[0, 0, 0.5], radius=R, vel=[0.3, 0, 0.1], angvel=[0, 0, 0],
                                            fixed=False, mat="rubber")],
                              facets=None, motion=[dict(steps=5000, velocity=[0, 0, 0])], measure=None)
    p = np.array([[-0.01, -0.01, R + 0.0002], [0.0, -0.01, R + 0.0002], [0.0, 0.01, R + 0.0002],
                  [-0.01, 0.01, R + 0.0002], [0.01, -0.01, R + 0.0002], [0.01, 0.01, R + 0.0002]])
    t = np.array([[0, 1, 2], [0, 2, 3], [1, 4, 5], [1, 5, 2]])  # the edge x = 0 shared by triangles 0 and 2
    # an inverted pyramid, apex 0.2 mm above the sphere's top, faces at 45 degrees
    h = 0.004
    apex = [0.0, 0.0, R + 0.0002]
    base = [[x, y, R + 0.0002 + h] for x, y in ((-h, -h), (h, -h), (h, h), (-h, h))]
    out["vertex"] = dict(gravity=[0, 0, 0], damping=0.0, dt=2e-6, record_every=20,
                         spheres=[dict(pos=[0, 0, 0], radius=R, vel=[0, 0, 0], angvel=[0, 0, 0], fixed=True,
                                       mat="rubber")],
                         facets=dict(points=[apex, *base], triangles=[[0, 2, 1], [0, 3, 2], [0, 4, 3], [0, 1, 4]],
                                     mat="steel"),
                         motion=[dict(steps=6000, velocity=[0, 0, -0.05])], measure="facet_force")
    # three spheres stacked on a floor (inside one triangle of each square, off the diagonals),
    # the plate 0.1 mm above the top one
    x0, y0 = 0.003, -0.003
    fp, ft = _square(0.01, 0.0)
    pp_, pt = _square(0.01, 6 * R + 0.0001)
    out["column"] = dict(gravity=[0, 0, -9.81], damping=0.2, dt=2e-6, record_every=50,
                         spheres=[dict(pos=[x0, y0, (2 * k + 1) * R], radius=R, vel=[0, 0, 0], angvel=[0, 0, 0],
                                       fixed=False, mat="rubber") for k in range(3)],
                         facets=dict(points=pp_.tolist(), triangles=pt.tolist(), mat="steel"),
                         floor=dict(points=fp.tolist(), triangles=ft.tolist(), mat="steel"),
                         motion=[dict(steps=5000, velocity=[0, 0, 0]), dict(steps=15000, velocity=[0, 0, -0.02]),
                                 dict(steps=5000, velocity=[0, 0, 0])], measure="facet_force")
    out["stud-turn"] = _stud_turn()
    out["edge"] = dict(gravity=[0, 0, 0], damping=0.0, dt=2e-6, record_every=20,
                       spheres=[dict(pos=[0, 0, 0], radius=R, vel=[0, 0, 0], angvel=[0, 0, 0], fixed=True,
                                     mat="rubber")],
                       facets=dict(points=p.tolist(), triangles=t.tolist(), mat="steel"),
                       motion=[dict(steps=6000, velocity=[0, 0, -0.05])], measure="facet_force")
    return out


def _stud_turn() -> dict:
    """A square stud (half width 5 mm, 0.5-10.5 mm above the floor) among four rubber
    spheres on a steel floor, each touching one side face at 2.5 mm from its centre line,
    turned about the z axis."""
    a, z0, z1 = 0.005, 0.0005, 0.0105
    pts, tris = [], []
    for k in range(4):  # side face k: outward normal at angle 90 k degrees
        c, sn = np.cos(np.pi / 2 * k), np.sin(np.pi / 2 * k)

        def P(u, z):  # u along the face (counter-clockwise), z up
            return [a * c - u * sn, a * sn + u * c, z]
        i = len(pts)
        pts += [P(-a, z0), P(a, z0), P(a, z1), P(-a, z1)]
        tris += [[i, i + 1, i + 3], [i + 1, i + 2, i + 3]]  # the diagonal from (a, z0) to (-a, z1)
    i = len(pts)
    pts += [[-a, -a, z0], [a, -a, z0], [a, a, z0], [-a, a, z0]]
    tris += [[i, i + 2, i + 1], [i, i + 3, i + 2]]  # the bottom, facing down
    spheres = []
    for k in range(4):
        c, sn = np.cos(np.pi / 2 * k), np.sin(np.pi / 2 * k)
        # 2.5 mm behind the face's centre line (u = -0.0025: the turning face sweeps into it), at
        # z = R: in the face's lower triangle, 2.8 mm from its diagonal; touching the face
        d, u = a + R, -0.0025
        spheres.append(dict(pos=[d * c - u * sn, d * sn + u * c, R], radius=R, vel=[0, 0, 0], angvel=[0, 0, 0],
                            fixed=False, mat="rubber"))
    fp, ft = _square(0.03, 0.0)
    fp[:, 0] += 0.0011  # the floor's diagonal clear of the spheres
    return dict(gravity=[0, 0, -9.81], damping=0.2, dt=2e-6, record_every=100, spheres=spheres,
                facets=dict(points=pts, triangles=tris, mat="steel"),
                floor=dict(points=fp.tolist(), triangles=ft.tolist(), mat="steel"),
                motion=[dict(steps=3000, velocity=[0, 0, 0]),
                        dict(steps=26000, velocity=[0, 0, 0], angular_velocity=[0, 0, 2.0])],
                measure="facet_force", measure_torque=True)


# ----------------------------------------------------------------------------- studsim's side
def run_studsim(sc: dict) -> dict:
    """The scene in studsim: the traces (see the module)."""
    from dem.engine import BLOCK_ALL
    from dem.materials import FrictMat
    from dem.scene import Scene
    from geometry.mesh import SurfaceMesh
    s = Scene(gravity_m_s2=sc["gravity"], damping=sc["damping"])
    mats = {}
    for name, m in (("rubber", RUBBER), ("steel", STEEL)):
        mats[name] = s.add_material(FrictMat(m["young_Pa"], m["poisson"], m["density_kg_m3"], m["friction_deg"],
                                             name=name))
    for b in sc["spheres"]:
        s.add_spheres([b["pos"]], b["radius"], mats[b["mat"]], vel=[b["vel"]], blocked=BLOCK_ALL if b["fixed"] else 0)
        s.angvel[-1] = b["angvel"]
    w = None
    if sc["facets"]:
        f = sc["facets"]
        w = s.add_wall(SurfaceMesh(np.array(f["points"]), np.array(f["triangles"])), mats[f["mat"]], name="facets")
    if sc.get("floor"):
        f = sc["floor"]
        s.add_wall(SurfaceMesh(np.array(f["points"]), np.array(f["triangles"])), mats[f["mat"]], name="floor")
    s.domain = (np.array([-1.0, -1.0, -1.0]), np.array([1.0, 1.0, 1.0]))
    s.set_time_step(sc["dt"])
    free = next(k for k, b in enumerate(sc["spheres"]) if not b["fixed"]) if any(
        not b["fixed"] for b in sc["spheres"]) else 0
    k = sc["record_every"]
    rows = {"pos": [], "vel": [], "angvel": [], "force": []}
    if sc.get("measure_torque"):
        rows["torque"] = []
    for ph in sc["motion"]:
        if w is not None:
            s.set_wall_motion(w, ph["velocity"], ph.get("angular_velocity", (0.0, 0.0, 0.0)))
        for _ in range(ph["steps"] // k):
            rec = s.run(k)
            rows["pos"].append(s.pos[free].copy())
            rows["vel"].append(s.vel[free].copy())
            rows["angvel"].append(s.angvel[free].copy())
            if "torque" in rows:  # about the wall's pivot, the origin
                rows["torque"].append(rec.wall_torque_Nm[-1, w].copy())
            if sc["measure"] == "facet_force":
                rows["force"].append(rec.wall_force_N[-1, w].copy())
            elif sc["measure"] == "sphere0_force":
                rows["force"].append(s.sphere_force[0].copy())
            else:
                rows["force"].append(np.zeros(3))
    return {key: np.array(v) for key, v in rows.items()}


# ----------------------------------------------------------------------------- Yade's side
YADE = r'''
import sys, json
import numpy as np
from yade import utils
sc = json.load(open(sys.argv[1]))
mats = {}
for name, m in json.load(open(sys.argv[2])).items():
    mats[name] = O.materials.append(FrictMat(young=m["young_Pa"], poisson=m["poisson"], density=m["density_kg_m3"],
                                             frictionAngle=radians(m["friction_deg"])))
ids = []
for b in sc["spheres"]:
    i = O.bodies.append(utils.sphere(b["pos"], b["radius"], material=mats[b["mat"]], fixed=False))
    O.bodies[i].state.vel = Vector3(*b["vel"])
    O.bodies[i].state.angVel = Vector3(*b["angvel"])
    if b["fixed"]:
        O.bodies[i].state.blockedDOFs = "xyzXYZ"
    ids.append(i)
def facets(f):
    P = f["points"]
    return [O.bodies.append(utils.facet([Vector3(*P[k]) for k in t], fixed=True, material=mats[f["mat"]]))
            for t in f["triangles"]]
fac = facets(sc["facets"]) if sc["facets"] else []
if sc.get("floor"):
    facets(sc["floor"])
O.dt = sc["dt"]
te = TranslationEngine(translationAxis=(0, 0, 1), velocity=0.0, ids=fac) if fac else None
# one kinematic engine: each zeroes its bodies' velocities before it sets its own
turns = any(ph.get("angular_velocity", [0, 0, 0])[2] for ph in sc["motion"])
re = RotationEngine(rotationAxis=(0, 0, 1), angularVelocity=0.0, rotateAroundZero=True, zeroPoint=(0, 0, 0),
                    ids=fac) if fac else None
O.engines = [ForceResetter(), InsertionSortCollider([Bo1_Sphere_Aabb(), Bo1_Facet_Aabb()]),
             InteractionLoop([Ig2_Sphere_Sphere_ScGeom(), Ig2_Facet_Sphere_ScGeom()],
                             [Ip2_FrictMat_FrictMat_FrictPhys()], [Law2_ScGeom_FrictPhys_CundallStrack()]),
             ] + ([re if turns else te] if te else []) + [NewtonIntegrator(damping=sc["damping"], gravity=sc["gravity"])]
# (the facets' velocity is set before the integrator moves them, as studsim moves a wall in the step it is given)
free = [i for i, b in zip(ids, sc["spheres"]) if not b["fixed"]]
free = free[0] if free else ids[0]
k = sc["record_every"]
rows = {"pos": [], "vel": [], "angvel": [], "force": []}
if sc.get("measure_torque"):
    rows["torque"] = []
for ph in sc["motion"]:
    if te is not None:
        v = ph["velocity"]
        n = sum(x * x for x in v) ** 0.5
        te.velocity = n
        te.translationAxis = (v[0] / n, v[1] / n, v[2] / n) if n else (0, 0, 1)
        w = ph.get("angular_velocity", [0, 0, 0])
        assert w[0] == 0 and w[1] == 0  # turns about z only
        re.angularVelocity = w[2]
    for _ in range(ph["steps"] // k):
        O.run(k, True)
        st = O.bodies[free].state
        rows["pos"].append(list(st.pos)); rows["vel"].append(list(st.vel)); rows["angvel"].append(list(st.angVel))
        if "torque" in rows:
            # about the origin, from each contact's point and force; and Yade's own facet torques
            # (O.forces.t: Law2 takes them with the sphere-sphere lever, radius1 = 2 r along the
            # normal from the facet's position, not at the contact point) with their forces' moments
            T, Ty, F = Vector3(0, 0, 0), Vector3(0, 0, 0), Vector3(0, 0, 0)
            for i in fac:
                Ty += O.forces.t(i) + O.bodies[i].state.pos.cross(O.forces.f(i))
                for I in O.bodies[i].intrs():
                    if not I.isReal:
                        continue
                    f = I.phys.normalForce + I.phys.shearForce
                    f = -f if I.id1 == i else f
                    F += f
                    T += I.geom.contactPoint.cross(f)
            Fo = Vector3(0, 0, 0)
            for i in fac:
                Fo += O.forces.f(i)
            assert (F - Fo).norm() <= 1e-9 * (1 + Fo.norm()), (F, Fo)  # the contacts' forces are the facets'
            rows["torque"].append(list(T))
            rows.setdefault("torque_yade_facets", []).append(list(Ty))
        if sc["measure"] == "facet_force":
            F = Vector3(0, 0, 0)
            for i in fac:
                F += O.forces.f(i)
            rows["force"].append(list(F))
        elif sc["measure"] == "sphere0_force":
            rows["force"].append(list(O.forces.f(ids[0])))
        else:
            rows["force"].append([0.0, 0.0, 0.0])
import yade.config
np.savez(sys.argv[3], version=yade.config.version, **{key: np.array(v) for key, v in rows.items()})
'''


def record(names=None):
    exe = shutil.which("yade")
    if not exe:
        sys.exit("yade_parity: Yade is not installed (apt-get install yade)")
    FIXTURES.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        script = Path(tmp) / "parity.py"
        script.write_text(YADE)
        mats = Path(tmp) / "mats.json"
        mats.write_text(json.dumps({"rubber": RUBBER, "steel": STEEL}))
        for name, sc in scenes().items():
            if names and name not in names:
                continue
            js = Path(tmp) / f"{name}.json"
            js.write_text(json.dumps(sc))
            out = FIXTURES / f"{name}.npz"
            subprocess.run([exe, "-n", "-x", str(script), str(js), str(mats), str(out)], check=True,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            print(out)


def compare(name: str) -> dict:
    """studsim against the fixture of scene ``name``: the largest difference of each trace over
    its largest magnitude."""
    y = np.load(FIXTURES / f"{name}.npz")
    s = run_studsim(scenes()[name])
    out = {"yade_version": str(y["version"])}
    for key in ("pos", "vel", "angvel", "force", "torque"):
        if key not in s:
            continue
        a, b = np.asarray(y[key], float), s[key]
        scale = float(np.abs(a).max()) or 1.0
        out[key] = float(np.abs(a - b).max() / scale)
        out[key + "_scale"] = scale
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--record", action="store_true", help="run Yade and write the fixtures")
    ap.add_argument("scenes", nargs="*", help="only these scenes")
    a = ap.parse_args(argv)
    if a.record:
        record(a.scenes)
        return
    for name in a.scenes or scenes():
        print(name, json.dumps(compare(name)))


if __name__ == "__main__":
    main()
    from dem.jit import end_process
    end_process(0)  # no wait on the threading layer's shutdown (dem.jit.end_process)
