"""Fibre tufts: cantilever against beam theory and the elastica, first bending frequency
against Euler-Bernoulli, energy bounded with sub-cycling at the sphere time step."""
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from dem.fibres import FibreSet, FibreSpec, advance_alone, substeps_needed


def _relax(f, n_outer=400):
    """Dynamic relaxation: heavy Cundall damping until at rest."""
    h = 0.5 * f.critical_substep()
    for _ in range(n_outer):
        advance_alone(f, 1000 * h, 1, 1000, damping=0.7)
        if np.abs(f.v).max() < 1e-9:
            break
    return f


def elastica_tip(alpha):
    """Tip deflection / L of a cantilever under a dead tip load P perpendicular to its
    straight axis, alpha = P L^2 / (E I): phi'' = -alpha cos(phi) (s in units of L),
    phi(0) = 0, phi'(1) = 0; shooting on phi'(0)."""
    def shoot(k0):
        sol = solve_ivp(lambda s, y: [y[1], -alpha * math.cos(y[0]), math.sin(y[0]), math.cos(y[0])],
                        (0, 1), [0, k0, 0, 0], rtol=1e-11, atol=1e-12)
        return sol.y[:, -1]
    k0 = brentq(lambda k: shoot(k)[1], 1e-6, alpha * 1.0 + 1e-3)
    y = shoot(k0)
    return y[2], y[3]  # lateral and axial tip position / L


def test_cantilever_small_load_within_2_percent_of_PL3_3EI():
    spec = FibreSpec(segments=10)
    f = FibreSet([[0.0, 0.0]], spec, material=0)
    EI = spec.young_Pa * spec.second_moment_m4
    L = spec.height_m
    P = 1e-3 * EI / L ** 2  # PL^2/EI = 0.001: linear
    f.ext[f.tip_nodes()[0], 0] = P
    _relax(f)
    d = f.x[f.tip_nodes()[0], 0]
    assert d == pytest.approx(P * L ** 3 / (3 * EI), rel=0.02)
    assert d != pytest.approx(P * L ** 3 / (3 * EI), rel=1e-4)  # a discrete model, not the formula


@pytest.mark.parametrize("alpha", [2.0, 5.0])
def test_cantilever_large_load_within_3_percent_of_elastica(alpha):
    spec = FibreSpec(segments=20)
    f = FibreSet([[0.0, 0.0]], spec, material=0)
    EI = spec.young_Pa * spec.second_moment_m4
    L = spec.height_m
    f.ext[f.tip_nodes()[0], 0] = alpha * EI / L ** 2
    _relax(f, 1500)
    lat, ax = elastica_tip(alpha)
    tip = f.x[f.tip_nodes()[0]]
    assert lat < 0.9 * alpha / 3  # well beyond the linear estimate: the test means something
    assert tip[0] / L == pytest.approx(lat, rel=0.03)
    assert tip[2] / L == pytest.approx(ax, rel=0.03)


def test_first_bending_frequency_within_3_percent_of_euler_bernoulli():
    spec = FibreSpec(segments=20)
    f = FibreSet([[0.0, 0.0]], spec, material=0)
    EI = spec.young_Pa * spec.second_moment_m4
    L = spec.height_m
    f.ext[f.tip_nodes()[0], 0] = 1e-4 * EI / L ** 2
    _relax(f)
    f.ext[:] = 0.0
    f.v[:] = 0.0
    tip = f.tip_nodes()[0]
    f1 = 1.875104 ** 2 / (2 * math.pi) * math.sqrt(EI / (spec.density_kg_m3 * spec.area_m2 * L ** 4))
    h = 0.5 * f.critical_substep()
    n_per = 1.0 / f1 / h
    steps = int(6 * n_per / 50)
    xs = np.empty(steps)
    for k in range(steps):
        advance_alone(f, 50 * h, 1, 50, damping=0.0)
        xs[k] = f.x[tip, 0]
    t = 50 * h * np.arange(1, steps + 1)
    up = np.nonzero((xs[:-1] < 0) & (xs[1:] >= 0))[0]
    tc = t[up] - xs[up] * (t[up + 1] - t[up]) / (xs[up + 1] - xs[up])
    f_num = (len(tc) - 1) / (tc[-1] - tc[0])
    assert f_num == pytest.approx(f1, rel=0.03)


@pytest.mark.parametrize("spec", [FibreSpec(), FibreSpec(young_Pa=3e9, density_kg_m3=10.0)],
                         ids=["polyethylene", "thesis-3GPa-10kg"])
def test_energy_bounded_at_the_sphere_time_step_with_subcycling(spec):
    """Bent and released, no damping: total energy bounded over many periods, the DEM step
    being the thesis's sphere step (0.2 x Rayleigh of 4 mm rubber at 9615.2 kg/m3, App. F)."""
    dt = 2.5636e-4
    f = FibreSet([[0.0, 0.0]], spec, material=0)
    EI = spec.young_Pa * spec.second_moment_m4
    L = spec.height_m
    h_crit = f.critical_substep()
    assert dt > 10 * h_crit  # without sub-cycling the fibre would be unstable
    n_sub = substeps_needed(dt, h_crit)
    f.ext[f.tip_nodes()[0], 0] = 0.5 * EI / L ** 2
    _relax(f)
    f.ext[:] = 0.0
    f.v[:] = 0.0
    e0 = sum(f.energy().values())
    f1 = 1.875104 ** 2 / (2 * math.pi) * math.sqrt(EI / (spec.density_kg_m3 * spec.area_m2 * L ** 4))
    steps = max(int(math.ceil(50 / f1 / dt)), 300)  # at least 50 periods and 300 DEM steps
    chunks = min(100, steps)
    es = []
    for _ in range(chunks):
        advance_alone(f, dt, steps // chunks, n_sub, damping=0.0)
        es.append(sum(f.energy().values()))
    es = np.array(es)
    assert np.abs(es / e0 - 1).max() > 0  # it moved
    assert np.all(np.isfinite(es))
    assert np.abs(es / e0 - 1).max() < 0.01
    k = max(1, len(es) // 10)
    assert abs(es[-k:].mean() / es[:k].mean() - 1) < 0.002  # no drift


def test_unsafe_substep_refused():
    f = FibreSet([[0.0, 0.0]], FibreSpec(young_Pa=3e9, density_kg_m3=10.0), material=0)
    assert substeps_needed(2.5636e-4, f.critical_substep()) > 1000  # the thesis's fibre at its sphere step
    assert substeps_needed(2.5636e-4, FibreSet([[0, 0]], FibreSpec(), 0, rigid=True).critical_substep()) == 1
    heavy = FibreSet([[0.0, 0.0]], FibreSpec(), material=0, mass_scaling=100.0)
    light = FibreSet([[0.0, 0.0]], FibreSpec(), material=0)
    assert heavy.critical_substep() == pytest.approx(10 * light.critical_substep(), rel=1e-12)


def _scene_with_tuft(direction=(1.0, 0.0, 0.0), segments=10, gravity=(0.0, 0.0, -9.81), rigid=False):
    from dem.materials import FrictMat
    from dem.scene import Scene
    sc = Scene(gravity_m_s2=gravity, damping=0.0)
    rub = sc.add_material(FrictMat(young_Pa=3e6, poisson=0.3, density_kg_m3=1000.0, friction_deg=30, name="rubber"))
    pe = sc.add_material(FrictMat(young_Pa=1e9, poisson=0.3, density_kg_m3=920.0, friction_deg=20, name="fibre"))
    f = FibreSet([[0.0, 0.0, 0.02]], FibreSpec(segments=segments), pe, direction=direction, rigid=rigid)
    sc.add_fibres(f)
    return sc, f, rub


def test_sphere_dropped_on_a_tuft_bends_it_and_rebounds():
    sc, f, rub = _scene_with_tuft()
    tip = f.tip_nodes()[0]
    z_tip0 = f.x[tip, 2]
    r = 0.004
    sc.add_spheres([[0.012, 0.0, 0.02 + f.spec.radius_m + r + 0.001]], r, rub)
    sc.set_time_step(0.2 * sc.rayleigh_time_step())
    assert sc.fibre_substeps > 10  # sub-cycled
    vz, tz, nc = [], [], []
    for _ in range(150):
        sc.run(5)
        vz.append(sc.vel[0, 2])
        tz.append(f.x[tip, 2] - z_tip0)
        nc.append(sc.fibre_contact_counts()[0])
    vz, tz = np.array(vz), np.array(tz)
    hit = int(np.argmax(np.array(nc) > 0))
    assert hit > 0 and vz[hit - 1] < -0.05  # falling when it touched
    assert tz.min() < -1e-4  # the tuft bent under it
    assert vz[hit:].max() > 0.05  # and threw it back up
    assert max(nc) == 1  # one sphere, one contact


@pytest.mark.parametrize("where", ["node", "mid-segment"])
@pytest.mark.parametrize("rigid", [True, False], ids=["rigid", "flexible"])
def test_sphere_resting_where_two_segments_meet_gets_one_contact(where, rigid):
    sc, f, rub = _scene_with_tuft(gravity=(0.0, 0.0, 0.0), rigid=rigid)
    l0 = f.spec.height_m / f.spec.segments
    x = 4 * l0 if where == "node" else 4.5 * l0
    r = 0.004
    sc.add_spheres([[x, 0.0, 0.02 + f.spec.radius_m + r - 1e-5]], r, rub)
    sc.set_time_step(0.2 * sc.rayleigh_time_step())
    sc.run(1)
    Q = sc.contact_lists()["fibre_slots"]
    assert len(Q["seg"]) >= 2  # both neighbouring segments were candidates
    # ``valid`` counts the sub-steps each slot was in contact: never two at once
    # (at a node of a flexible tuft the owner may pass from one segment to the other)
    assert 0 < int(Q["valid"].sum()) <= sc.fibre_substeps
    if rigid:  # nodes fixed: one contact, the whole step, with the force of one contact
        assert sc.fibre_substeps == 1 and int((Q["valid"] > 0).sum()) == 1
        kn = 2 * 3e6 * r * 1e9 * f.spec.radius_m / (3e6 * r + 1e9 * f.spec.radius_m)
        assert sc.fibre_force[0, 2] == pytest.approx(kn * 1e-5, rel=1e-6)


def test_scene_refuses_a_fibre_needing_too_many_substeps():
    from dem.scene import TimeStepError
    sc, f, rub = _scene_with_tuft()
    sc.max_fibre_substeps = 5
    sc.add_spheres([[0.01, 0.0, 0.04]], 0.004, rub)
    with pytest.raises(TimeStepError, match="sub-steps per DEM step"):
        sc.set_time_step(0.2 * sc.rayleigh_time_step())


def test_wall_pushed_into_a_tuft_feels_its_bending_resistance():
    """A vertical plate (triangle wall) moving along +x into a tuft: the tuft bends and
    pushes back (force on the wall along -x), growing with the tip deflection at the rate
    of the cantilever stiffness 3 E I / a^3 for a contact at height a."""
    from dem.materials import FrictMat
    from dem.scene import Scene
    from geometry.mesh import SurfaceMesh
    sc = Scene(gravity_m_s2=(0.0, 0.0, 0.0), damping=0.0)
    steel = sc.add_material(FrictMat(young_Pa=200e9, poisson=0.3, density_kg_m3=8050.0, friction_deg=0.0, name="steel"))
    pe = sc.add_material(FrictMat(young_Pa=1e9, poisson=0.3, density_kg_m3=920.0, friction_deg=0.0, name="fibre"))
    spec = FibreSpec(segments=10)
    f = FibreSet([[0.0, 0.0, 0.0]], spec, pe, damping=0.5)
    sc.add_fibres(f)
    a = 0.0154  # the plate's lower edge: it touches the tuft from this height to the tip
    pts = np.array([[-0.002, -0.01, a], [-0.002, 0.01, a], [-0.002, 0.01, 0.03], [-0.002, -0.01, 0.03]])
    w = sc.add_wall(SurfaceMesh(pts, np.array([[0, 1, 2], [0, 2, 3]]), np.zeros(2, np.int64)), steel, name="plate")
    sc.set_time_step(2e-5)
    v = 0.05
    sc.set_wall_motion(w, velocity_m_s=(v, 0.0, 0.0))
    rec = sc.run(2000)  # 40 ms: the plate travels 2 mm, the last 1.4 mm against the tuft
    fx = rec.wall_force_N[:, w, 0]
    assert fx[:100].max() == 0.0 and fx[-1] < 0.0
    travel = v * 2000 * sc.dt - (0.002 - spec.radius_m)
    EI = spec.young_Pa * spec.second_moment_m4
    # the contact slides up the bent tuft to its tip region; bounds: a load at the tip (softest)
    # and at the plate's edge (stiffest), with room for the chatter of a stiff contact pushed at
    # 50 mm/s (100x the studs' speeds)
    k_tip, k_edge = 3 * EI / spec.height_m ** 3, 3 * EI / a ** 3
    assert k_tip * travel * 0.8 < -np.mean(fx[-100:]) < k_edge * travel * 1.6
    # held still, the tuft comes to rest on the plate's edge: a cantilever loaded where it
    # touches, F = 3 E I delta / z^3 at the contact's height z (node 8, 15.39 mm)
    sc.set_wall_motion(w, velocity_m_s=(0.0, 0.0, 0.0))
    fx = sc.run(4000).wall_force_N[:, w, 0]
    z, delta = f.x[8, 2], f.x[8, 0]
    assert -fx[-1] == pytest.approx(3 * EI * delta / z ** 3, rel=0.03)


@pytest.mark.parametrize("lean_deg, plumb", [(0.0, True), (3.0, False)])
def test_flat_stud_face_on_a_tuft_buckles_it_unless_plumb(lean_deg, plumb):
    """A flat face (friction holds the tip) pressed 9 mm down onto a 22 mm tuft: a leaning
    tuft buckles and carries about the clamped-pinned Euler load 2.046 pi^2 E I / L^2; a
    plumb one (no imperfection) is compressed along its axis at E A / L (which is why the
    grass cases lean their flexible tufts)."""
    from dem.fibres import lean_directions
    from dem.materials import FrictMat
    from dem.scene import Scene
    from geometry.mesh import SurfaceMesh
    sc = Scene(gravity_m_s2=(0.0, 0.0, 0.0), damping=0.0)
    steel = sc.add_material(FrictMat(young_Pa=200e9, poisson=0.3, density_kg_m3=8050.0, friction_deg=28.6, name="steel"))
    pe = sc.add_material(FrictMat(young_Pa=1e9, poisson=0.3, density_kg_m3=920.0, friction_deg=33.0, name="fibre"))
    spec = FibreSpec(segments=10)
    f = FibreSet([[0.0, 0.0, 0.0]], spec, pe, direction=lean_directions(1, lean_deg, 1), damping=0.2,
                 mass_scaling=100.0)
    sc.add_fibres(f)
    z = spec.height_m + 0.0005
    pts = np.array([[-0.01, -0.01, z], [0.01, -0.01, z], [0.01, 0.01, z], [-0.01, 0.01, z]])
    w = sc.add_wall(SurfaceMesh(pts, np.array([[0, 2, 1], [0, 3, 2]]), np.zeros(2, np.int64)), steel, name="plate")
    sc.set_time_step(2.56e-4)
    sc.set_wall_motion(w, velocity_m_s=(0.0, 0.0, -0.00444))
    rec = sc.run(8000)  # 9.1 mm down
    fz = rec.wall_force_N[-1, w, 2]
    EI = spec.young_Pa * spec.second_moment_m4
    euler = 2.046 * math.pi ** 2 * EI / spec.height_m ** 2
    if plumb:
        assert fz > 50 * euler
    else:
        assert fz == pytest.approx(euler, rel=0.5)  # post-buckling: near the Euler load, not the axial one
