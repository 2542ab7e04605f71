"""Yade's contact law, checked on every change without Yade: studsim runs the deterministic
scenes of ``validation/yade_parity.py`` and compares with the traces Yade 2023.02a recorded
(``tests/fixtures/yade_parity/``).  Nothing in these scenes is chaotic, so the engines agree
to round-off; the ``edge`` scene checks the one expected difference."""
import importlib.util
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("yade_parity", ROOT / "validation" / "yade_parity.py")
yp = importlib.util.module_from_spec(spec)
spec.loader.exec_module(yp)

#: largest difference over the trace's largest magnitude; round-off grows with the number of
#: rotations integrated (oblique: a spinning sphere), stays at ~1e-12 elsewhere; in stud-turn
#: the first sweep of the faces agrees to ~1e-9, and a sphere that rolls back and strikes the
#: stud again (Cundall damping's sign switches falling a step apart) carries it to ~3e-5
TOLERANCE = {"press": 1e-9, "slide": 1e-9, "oblique": 1e-7, "damped-fall": 1e-12, "column": 1e-8,
             "stud-turn": 2e-4}


@pytest.mark.parametrize("name", list(TOLERANCE))
def test_studsim_matches_yade(name):
    y = np.load(yp.FIXTURES / f"{name}.npz")
    assert str(y["version"]) == "2023.02a"
    s = yp.run_studsim(yp.scenes()[name])
    for key in ("pos", "vel", "angvel", "force", "torque"):
        if key not in s:
            continue
        a, b = np.asarray(y[key], float), s[key]
        assert a.shape == b.shape, key
        scale = float(np.abs(a).max()) or 1.0
        assert np.abs(a - b).max() <= TOLERANCE[name] * scale, (name, key, float(np.abs(a - b).max() / scale))
    if name != "damped-fall":
        assert np.abs(s["force"]).max() > 0  # the contact happened


@pytest.mark.parametrize("name, contacts, rtol_flat", [("edge", 2.0, 1e-12), ("vertex", 4.0, 1e-9)])
def test_yade_counts_one_contact_per_facet_studsim_one_per_surface(name, contacts, rtol_flat):
    """Yade's Ig2_Facet_Sphere_ScGeom makes one contact per facet whose nearest point the
    sphere reaches: a sphere pressed onto the edge two coplanar facets share feels twice the
    force of a flat face (``edge``), one under the apex of an inverted square pyramid four
    times (``vertex``: every face's nearest point is the apex); studsim's closest-feature rule
    keeps one contact with the surface, the force of a flat face at the same overlap."""
    y = np.load(yp.FIXTURES / f"{name}.npz")
    s = yp.run_studsim(yp.scenes()[name])
    fy, fs = np.asarray(y["force"])[:, 2], s["force"][:, 2]
    touching = np.abs(fs) > 1e-9
    assert touching.sum() > 10
    assert np.allclose(fy[touching], contacts * fs[touching], rtol=1e-9)
    flat = yp.run_studsim(yp.scenes()["press"])["force"][: len(fs), 2]  # the press scene's pressing half
    assert np.allclose(fs, flat, rtol=rtol_flat, atol=1e-15)


def test_the_torque_on_a_turning_stud_is_taken_at_the_contact_points():
    """The stud-turn torque compared above is Yade's from its contacts' points and forces.
    Yade's own facet torques (O.forces.t) put each contact's force at 2 r along the normal
    from the facet's position (Law2's sphere-sphere lever with Ig2_Facet_Sphere's radius1 =
    2 r), so summing them with the facets' force moments gives another torque: the fixture
    shows it ~1.6 times the contact-point torque here.  studsim's torque is the contact-point one."""
    y = np.load(yp.FIXTURES / "stud-turn.npz")
    t, ty = np.asarray(y["torque"])[:, 2], np.asarray(y["torque_yade_facets"])[:, 2]
    k = np.argmax(np.abs(t))
    assert abs(t[k]) > 1e-4 and abs(ty[k] / t[k] - 1) > 0.3
