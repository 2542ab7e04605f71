"""A pair of materials with its own friction angle: the contact law caps the tangential
force at that angle's tangent instead of the smaller of the two materials' (Yade's rule),
checked on a sphere sliding down a tilted facet (a = g (sin t - mu cos t)) and in the
case keys."""
import math

import numpy as np
import pytest

from dem.contact_physics import material_table, mixed_friction
from dem.materials import FrictMat
from dem.scene import Scene
from geometry.mesh import SurfaceMesh
from studsim.errors import UserError
from studsim.runner import resolve


def test_pair_angle_replaces_the_min_rule_for_that_pair_only():
    mats = [FrictMat(3e6, 0.48, 1000.0, 20.0), FrictMat(200e9, 0.3, 8050.0, 28.6479), FrictMat(1e9, 0.3, 920.0, 33.0)]
    t = material_table(mats, {(2, 1): 14.04})
    assert mixed_friction(t, 2, 1) == mixed_friction(t, 1, 2) == pytest.approx(math.tan(math.radians(14.04)))
    assert mixed_friction(t, 0, 1) == pytest.approx(math.tan(math.radians(20.0)))  # the min rule elsewhere
    assert mixed_friction(t, 0, 2) == pytest.approx(math.tan(math.radians(20.0)))
    with pytest.raises(ValueError):
        material_table(mats, {(0, 3): 10.0})


def _slide(pair_deg=None, tilt_deg=20.0, steps=20000, dt=2e-6):
    """A fibre-material sphere on a steel facet tilted tilt_deg: its speed along the slope
    after ``steps`` [m/s], and the time [s]."""
    s = Scene(gravity_m_s2=(0.0, 0.0, -9.81), damping=0.0)
    mf = s.add_material(FrictMat(1e9, 0.3, 920.0, 32.96, name="fibre"))
    ms = s.add_material(FrictMat(200e9, 0.3, 8050.0, 28.6479, name="steel"))
    if pair_deg is not None:
        s.set_pair_friction(mf, ms, pair_deg)
    a = math.radians(tilt_deg)
    R = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    p = np.array([[-0.05, -0.05, 0], [0.05, -0.05, 0], [0.05, 0.05, 0], [-0.05, 0.05, 0]]) @ R.T
    s.add_wall(SurfaceMesh(p, np.array([[0, 1, 2], [0, 2, 3]])), ms)
    n = R @ np.array([0.0, 0.0, 1.0])
    r = 0.002
    m = 920.0 * 4 / 3 * math.pi * r ** 3
    kn = 2 * 1e9 * r * 200e9 * 2 * r / (1e9 * r + 200e9 * 2 * r)  # Ip2 with the facet's 2 r
    start = R @ np.array([0.02, -0.03, 0.0]) + n * (r - m * 9.81 * math.cos(a) / kn)  # resting on the contact
    s.add_spheres([start], r, mf)
    s.domain = (np.array([-1.0, -1.0, -1.0]), np.array([1.0, 1.0, 1.0]))
    s.set_time_step(dt)
    s.run(steps)
    down = R @ np.array([1.0, 0.0, 0.0])  # the slope's downhill direction
    return float(s.vel[0] @ down), steps * dt


def test_a_sphere_slides_at_the_pairs_friction_and_rolls_at_the_min_rule():
    """A solid sphere on a slope of angle t rolls without slipping (a = 5/7 g sin t) while
    mu >= 2/7 tan t (0.104 at 20 deg), and slides (a = g (sin t - mu cos t)) below it."""
    a = math.radians(20.0)
    v, t = _slide(pair_deg=14.04)  # mu = 0.25: rolls
    assert v == pytest.approx(5 / 7 * 9.81 * math.sin(a) * t, rel=1e-3)
    v0, _ = _slide(pair_deg=None)  # the min rule, 28.65 deg: rolls too
    assert v0 == pytest.approx(v, rel=1e-3)
    v5, t5 = _slide(pair_deg=5.0)  # mu = 0.0875 < 0.104: slides at the pair's angle
    assert v5 == pytest.approx(9.81 * (math.sin(a) - math.tan(math.radians(5.0)) * math.cos(a)) * t5, rel=1e-3)
    assert v5 > 1.05 * v0  # (sin t - mu cos t) / (5/7 sin t) = 1.064


def test_the_case_key_and_its_checks():
    cfg, _ = resolve("cases/grass-only-rotation", [])
    assert cfg["material_pairs"]["fibre_steel_friction_deg"] == pytest.approx(14.04)
    thesis, _ = resolve("cases/grass-infill-rotation", [])
    assert thesis["material_pairs"]["fibre_steel_friction_deg"] == -1  # App. J: Yade's rule
    with pytest.raises(UserError, match="fibre_steel_friction_deg"):
        resolve("cases/grass-only-rotation", ["material_pairs.fibre_steel_friction_deg=95"])
