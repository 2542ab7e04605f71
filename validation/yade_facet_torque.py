"""Yade's torque on a facet with and without ``Law2_ScGeom_FrictPhys_CundallStrack.sphericalBodies``.

    apt-get install yade && python validation/yade_facet_torque.py

A rubber sphere (r = 4 mm) pressed onto a steel facet that lies off the origin, sliding and
spinning, 50 steps of 1e-5 s.  With the default law (``sphericalBodies=True``, App. H) Yade puts
a facet contact's force on a 2 r lever along the normal, so the torque ``TorqueRecorder`` sums
(the facet's ``O.forces.t`` plus its position x force) is not the contact-point torque
(each contact's ``geom.contactPoint`` x its force, what studsim records); with
``sphericalBodies=False`` the law applies the force at the contact point and the two agree.
The script runs both laws, prints both torques and the sphere's state at every tenth step,
and exits 1 unless (a) the contact-point law's recorder torque equals the contact-point sum
to 1e-12 relative, (b) the default law's does not, and (c) the sphere moves the same under
both laws (positions and spins to 1e-12 relative).  ``yade_crosscheck.py --facet-torque
contact-point`` (its default) relies on it."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from yade_crosscheck import YADE_CONTACT_TORQUE  # noqa: E402  (the contact-point torque, Yade side)

YADE = r'''
import sys, json
from yade import utils
sb = sys.argv[1] == "1"
rub = O.materials.append(FrictMat(frictionAngle=radians(38), young=3e6, density=1522, poisson=.48))
steel = O.materials.append(FrictMat(young=200e9, density=8050, poisson=.3))
f = O.bodies.append(utils.facet([Vector3(0.01, -0.02, 0), Vector3(0.05, -0.02, 0), Vector3(0.03, 0.03, 0)],
                                fixed=True, material=steel))
s = O.bodies.append(utils.sphere((0.03, 0.0, 0.0039), 0.004, material=rub))
O.bodies[s].state.vel = Vector3(0.05, 0.02, -0.01)
O.bodies[s].state.angVel = Vector3(1, 2, 3)
O.engines = [ForceResetter(), InsertionSortCollider([Bo1_Sphere_Aabb(), Bo1_Facet_Aabb()]),
             InteractionLoop([Ig2_Sphere_Sphere_ScGeom(), Ig2_Facet_Sphere_ScGeom()], [Ip2_FrictMat_FrictMat_FrictPhys()],
                             [Law2_ScGeom_FrictPhys_CundallStrack(sphericalBodies=sb)]),
             NewtonIntegrator(damping=0.2, gravity=(0, 0, -9.81))]
O.dt = 1e-5
rows = []
for k in range(50):
    O.step()
    rec = (O.forces.t(f) + O.bodies[f].state.pos.cross(O.forces.f(f)))[2]
    b = O.bodies[s].state
    rows.append([k, rec, contact_torque_z([f])] + list(b.pos) + list(b.angVel))
json.dump(rows, open(sys.argv[2], "w"))
'''


def main() -> int:
    exe = shutil.which("yade")
    if not exe:
        sys.exit("yade_facet_torque: Yade is not installed (apt-get install yade)")
    with tempfile.TemporaryDirectory() as d:
        script = Path(d) / "facet_torque.py"
        script.write_text(YADE_CONTACT_TORQUE + YADE)
        rows = {}
        for sb in ("1", "0"):
            out = Path(d) / f"rows{sb}.json"
            subprocess.run([exe, "-n", "-x", str(script), sb, str(out)], check=True, capture_output=True)
            rows[sb] = json.loads(out.read_text())
    lever, point = rows["1"], rows["0"]
    print("step | default law: recorder / contact points [N m] | sphericalBodies=False: recorder / contact points")
    for a, b in zip(lever[9::10], point[9::10]):
        print(f"{a[0]:4d} | {a[1]:.6e} / {a[2]:.6e} | {b[1]:.6e} / {b[2]:.6e}")
    scale = max(abs(r[2]) for r in point)
    ok_point = all(abs(r[1] - r[2]) <= 1e-12 * scale for r in point)
    lever_differs = any(abs(r[1] - r[2]) > 1e-3 * scale for r in lever)
    state = max(max(abs(x - y) / max(abs(x), 1e-30) for x, y in zip(a[3:], b[3:]) if abs(x) > 1e-12)
                for a, b in zip(lever, point))
    print(f"sphericalBodies=False: recorder = contact points: {ok_point}; the default law's recorder differs: "
          f"{lever_differs}; the sphere's state under the two laws differs by {state:.1e} (relative)")
    return 0 if ok_point and lever_differs and state <= 1e-12 else 1


if __name__ == "__main__":
    sys.exit(main())
