"""DEM physics checks against analytic solutions."""
import math

import numpy as np
import pytest

from dem.engine import BLOCK_RX, BLOCK_RY, BLOCK_RZ
from dem.materials import FrictMat, contact_stiffness, rayleigh_time_step
from dem.scene import Scene, TimeStepError
from tests.dem_scenes import closed_box_mesh, plane_mesh, rot_y

G = 9.81
BLOCK_ROT = BLOCK_RX | BLOCK_RY | BLOCK_RZ


def test_rayleigh_time_step_matches_thesis():
    dt = 0.2 * rayleigh_time_step(4e-3, 9615.2, 3e6, 0.48)
    assert dt == pytest.approx(2.5636e-4, rel=2e-5)  # thesis App. F: 0.000256359572832


def test_free_fall_leapfrog():
    s = Scene(damping=0.0)
    m = s.add_material(FrictMat(1e6, 0.3, 1000, 30))
    s.add_spheres([[0, 0, 1.0]], 0.01, m, vel=[[0.3, 0, 2.0]])
    s.set_time_step(1e-4)
    n = 3000
    s.run(n)
    t = n * 1e-4
    # velocities live at half steps and are exact: v = v0 + g t
    assert s.vel[0, 2] == pytest.approx(2.0 - G * t, abs=1e-12)
    assert s.vel[0, 0] == pytest.approx(0.3, abs=1e-15)
    # position = v0 t + g t^2 / 2, shifted by the leapfrog's half step g t dt / 2
    assert s.pos[0, 2] == pytest.approx(1.0 + 2.0 * t - 0.5 * G * t * t - 0.5 * G * t * 1e-4, abs=1e-12)
    assert s.pos[0, 0] == pytest.approx(0.3 * t, abs=1e-12)


def _head_on(e=1.0, steps_per_contact=2000):
    s = Scene(gravity_m_s2=(0, 0, 0), damping=0.0)
    m = s.add_material(FrictMat(1e6, 0.3, 1000, 30, restitution=e))
    r = 0.01
    s.add_spheres([[-0.0101, 0, 0], [0.0101, 0, 0]], r, m, vel=[[0.1, 0, 0], [-0.1, 0, 0]])
    kn, _ = contact_stiffness(1e6, r, 0.3, 1e6, r, 0.3)
    tc = math.pi * math.sqrt(s.mass[0] / 2 / kn)
    s.set_time_step(tc / steps_per_contact)
    rec = s.run(3 * steps_per_contact)
    return s, rec, tc


def test_head_on_elastic_duration_and_energy():
    s, rec, tc = _head_on()
    duration = rec.contacts[:, 0].sum() * s.dt
    assert duration == pytest.approx(tc, rel=0.01)
    ke0 = 2 * 0.5 * s.mass[0] * 0.1**2
    assert s.kinetic_energy() == pytest.approx(ke0, rel=1e-3)
    assert s.vel[0, 0] == pytest.approx(-0.1, rel=1e-3)


@pytest.mark.parametrize("e", [0.3, 0.7])
def test_head_on_restitution(e):
    s, rec, tc = _head_on(e)
    assert -s.vel[0, 0] / 0.1 == pytest.approx(e, rel=0.01)
    assert s.vel[1, 0] / 0.1 == pytest.approx(e, rel=0.01)


@pytest.mark.parametrize("where", ["face", "edge", "diagonal", "vertex"])
def test_rest_on_triangulated_floor_carries_weight_once(where):
    h = 0.1 / 4
    xy = {"face": (-0.05 + 0.7 * h, -0.05 + 0.2 * h), "edge": (-0.05 + 0.5 * h, -0.05 + h),
          "diagonal": (-0.05 + 0.5 * h, -0.05 + 0.5 * h), "vertex": (0.0, 0.0)}[where]
    s = Scene(damping=0.3)
    m = s.add_material(FrictMat(1e6, 0.3, 1000, 30))
    s.add_wall(plane_mesh(), m)
    r = 0.005
    s.add_spheres([[xy[0], xy[1], r - 1e-6]], r, m)
    s.set_time_step(0.1 * s.critical_time_step()[0])
    rec = s.run(20000)
    assert rec.contacts[-1, 1] == 1
    weight = s.mass[0] * G
    assert -rec.wall_force_N[-1, 0, 2] == pytest.approx(weight, rel=1e-3)
    assert np.allclose(rec.wall_force_N[-1, 0, :2], 0, atol=1e-6 * weight)
    # per-triangle forces add up to the wall's force
    assert np.allclose(s.triangle_forces().sum(0), rec.wall_force_N[-1, 0], rtol=1e-12, atol=1e-15)
    # per-vertex split conserves force and moment
    vf = s.vertex_forces()
    assert np.allclose(vf.sum(0), rec.wall_force_N[-1, 0], rtol=1e-12, atol=1e-15)
    mom = np.cross(s.xv, vf).sum(0)
    assert np.allclose(mom, rec.wall_torque_Nm[-1, 0], rtol=1e-10, atol=1e-15)


def _incline(theta_deg, friction_deg, blocked, steps=20000):
    th = math.radians(theta_deg)
    R = rot_y(th)
    s = Scene(damping=0.0)
    m = s.add_material(FrictMat(1e7, 0.5, 1000, friction_deg))
    s.add_wall(plane_mesh(20, 4, 1.0, 0.1, x0=0.0).transformed(rotation=R), m)
    r = 0.01
    n = R @ [0, 0, 1.0]
    kn = 4 / 3 * 1e7 * r  # 2 E r E 2r / (E r + E 2r): the wall's side has twice the radius (Yade)
    mass = 4 / 3 * math.pi * r**3 * 1000
    overlap = mass * G * math.cos(th) / kn  # placed at static equilibrium normally
    s.add_spheres([R @ [0.9123, 0.0123, 0.0] + n * (r - overlap)], r, m, blocked=blocked)
    s.set_time_step(0.05 * s.critical_time_step()[0])
    downhill = -(R @ [1.0, 0, 0])
    t, v = [], []
    for _ in range(20):
        s.run(steps // 20)
        t.append(s.time_s)
        v.append(s.vel[0] @ downhill)
    a = np.polyfit(t[2:], v[2:], 1)[0]
    return a, th, s, t[-1]


def test_incline_rolls_without_slip_at_five_sevenths():
    a, th, _, _ = _incline(20, 60, 0)
    assert a == pytest.approx(5 / 7 * G * math.sin(th), rel=0.02)


def test_incline_blocked_rotation_slides():
    a, th, _, _ = _incline(20, 10, BLOCK_ROT)
    mu = math.tan(math.radians(10))
    assert a == pytest.approx(G * (math.sin(th) - mu * math.cos(th)), rel=0.02)


def test_incline_blocked_rotation_sticks():
    a, th, s, t = _incline(20, 30, BLOCK_ROT)
    R = rot_y(th)
    start = R @ [0.9123, 0.0123, 0.0]
    moved = np.linalg.norm((s.pos[0] - start) - ((s.pos[0] - start) @ (R @ [0, 0, 1.0])) * (R @ [0, 0, 1.0]))
    free_slide = 0.5 * G * math.sin(th) * t**2
    assert moved < 1e-4 * free_slide


def test_closed_box_momentum_balance():
    """No gravity, no damping: sphere momentum + impulse taken by the walls is constant, and
    without wall contacts the spheres' momentum is conserved to round-off."""
    rng = np.random.default_rng(3)
    s = Scene(gravity_m_s2=(0, 0, 0), damping=0.0)
    m = s.add_material(FrictMat(1e6, 0.4, 1000, 25))
    s.add_wall(closed_box_mesh(0.1), m)
    g = np.linspace(-0.03, 0.03, 4)
    X = np.array(np.meshgrid(g, g, g)).reshape(3, -1).T + rng.uniform(-2e-3, 2e-3, (64, 3))
    s.add_spheres(X, rng.uniform(6e-3, 9e-3, 64), m, vel=rng.normal(0, 0.5, (64, 3)))
    s.set_time_step(0.1 * s.critical_time_step()[0])
    p0 = (s.mass[:, None] * s.vel).sum(0)
    rec = s.run(4000)
    p1 = (s.mass[:, None] * s.vel).sum(0)
    impulse = rec.wall_force_N[:, 0].sum(0) * s.dt
    assert rec.contacts[:, 1].sum() > 0 and rec.contacts[:, 0].sum() > 0
    scale = (s.mass[:, None] * np.abs(s.vel)).sum()
    assert np.allclose(p1 + impulse, p0, atol=1e-12 * scale)


def test_momentum_conserved_without_walls():
    rng = np.random.default_rng(4)
    s = Scene(gravity_m_s2=(0, 0, 0), damping=0.0)
    m = s.add_material(FrictMat(1e6, 0.4, 1000, 25))
    g = np.linspace(-0.02, 0.02, 3)
    X = np.array(np.meshgrid(g, g, g)).reshape(3, -1).T
    s.add_spheres(X, 0.011, m, vel=rng.normal(0, 0.3, (27, 3)))
    s.set_time_step(0.1 * s.critical_time_step()[0])
    p0 = (s.mass[:, None] * s.vel).sum(0)
    rec = s.run(3000)
    assert rec.contacts[:, 0].max() > 10
    p1 = (s.mass[:, None] * s.vel).sum(0)
    assert np.allclose(p1, p0, atol=1e-14 * np.abs(s.mass[:, None] * s.vel).sum())


def test_time_step_above_critical_is_refused():
    s = Scene()
    m = s.add_material(FrictMat(3e6, 0.48, 9615.2, 38))
    w = s.add_material(FrictMat(200e9, 0.3, 8050, 30))
    s.add_wall(plane_mesh(), w, name="floor")
    s.add_spheres([[0, 0, 0.01]], 4e-3, m)
    crit, who = s.critical_time_step()
    assert "floor" in who
    with pytest.raises(TimeStepError, match="largest safe dt"):
        s.set_time_step(1.01 * crit)
    s.set_time_step(0.2 * s.rayleigh_time_step())


def test_closest_point_on_triangle_matches_brute_force():
    from dem.contact_geometry import FACE, closest_point_triangle
    rng = np.random.default_rng(7)
    tri = np.array([[0.0, 0, 0], [1.0, 0.2, 0], [0.3, 0.9, 0.1]])
    u, v = np.meshgrid(np.linspace(0, 1, 201), np.linspace(0, 1, 201))
    m = u + v <= 1
    samples = tri[0] + u[m, None] * (tri[1] - tri[0]) + v[m, None] * (tri[2] - tri[0])
    for _ in range(60):
        p = rng.uniform(-1, 2, 3)
        qx, qy, qz, f, wa, wb, wc = closest_point_triangle(*p, *tri[0], *tri[1], *tri[2])
        q = np.array([qx, qy, qz])
        best = samples[np.argmin(np.linalg.norm(samples - p, axis=1))]
        assert np.linalg.norm(p - q) <= np.linalg.norm(p - best) + 1e-12
        assert np.allclose(wa * tri[0] + wb * tri[1] + wc * tri[2], q)
        assert (f == FACE) == (min(wa, wb, wc) > 0)


def test_contact_maths_runs_without_jit():
    """The per-contact functions are plain Python under NUMBA_DISABLE_JIT=1 (dem.jit)."""
    import subprocess
    import sys
    code = ("from dem.contact_geometry import closest_point_triangle as c\n"
            "from dem.contact_law import shear_update as s\n"
            "q = c(0.2, 0.2, 1.0, 0, 0, 0, 1, 0, 0, 0, 1, 0)\n"
            "assert q[3] == 0 and abs(q[2]) < 1e-15\n"
            "f = s(0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.5, 1.0)\n"
            "assert f[3] and abs(f[0] + 0.5) < 1e-12\n"
            "import numba; print(numba.config.DISABLE_JIT)\n")
    env = dict(__import__("os").environ, NUMBA_DISABLE_JIT="1")
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "1"
