"""The coupling's deterministic benchmarks (coupling/verification.py): the staggered answer
against the monolithic one, the explicit scheme's stability against its prediction, and
the monolithic impact against the mass-spring solution."""
import math

import numpy as np
import pytest

from coupling import verification as V

from .conftest import needs_gmsh


def _static(sets, depth_m=5e-5, ramp=800, hold=800):
    from studsim.studies.coupling_benchmarks import driver, materials
    cfg, d = driver(sets)
    sc, w = V.fixed_spheres_under_tips(d, *materials(cfg))
    return V.static_press(d, sc, w, depth_m, ramp, hold)


def test_frozen_bed_rate_and_stability_agree():
    """The explicit scheme's contraction factor (the recurrence's spectral radius) is below 1
    exactly where omega lambda < 2 m / (m + 1), and the smallest stable n_sub is where it
    crosses."""
    rng = np.random.default_rng(3)
    for _ in range(300):
        g, n, w = rng.uniform(0.1, 4.0), int(rng.integers(1, 200)), rng.uniform(0.1, 1.5)
        rate = V.explicit_rate(g, n, w)
        if abs(w * g - 2 * n / (n + 1)) > 1e-6:
            assert (rate < 1.0) == V.explicit_stable(g, n, w)
    assert V.explicit_min_n_sub(1.5) == pytest.approx(3.0)
    assert V.explicit_rate(1.5, 4) < 1.0 < V.explicit_rate(1.5, 2)
    assert V.explicit_min_n_sub(2.5) == math.inf


@needs_gmsh
def test_static_press_staggered_equals_monolithic():
    """Fixed spheres under the three tips, the assembly lowered onto them and held: the
    explicit scheme ends at the monolithic answer to round-off, the implicit one to its
    tolerance; at the end of the ramp both lag by an error of first order in n_sub, the
    implicit one less."""
    base = ['coupling.scheme="explicit"', "fem.foot.young_Pa=2e5"]
    e20 = _static(base + ["coupling.n_sub=20"], hold=2000)
    e40 = _static(base + ["coupling.n_sub=40"], hold=2000)   # 50 coupling steps at a contraction of 0.5
    i40 = _static(['coupling.scheme="implicit"', "fem.foot.young_Pa=2e5", "coupling.n_sub=40",
                   "coupling.tolerance=1e-8", "coupling.max_iterations=60"])
    assert e20.loop_gain == pytest.approx(e40.loop_gain, rel=1e-6)
    assert 0.1 < e20.loop_gain < 1.0
    for r in (e20, e40):
        assert r.hold_error < 1e-10 and r.hold_force_error < 1e-10 and not r.diverged
    assert i40.hold_error < 1e-6
    assert e40.ramp_error / e20.ramp_error == pytest.approx(2.0, rel=0.05)   # first order
    assert 0 < i40.ramp_error < 0.5 * e40.ramp_error
    assert e40.force_N > 0 and e40.tip_deflection_m > 0


@needs_gmsh
def test_static_press_explicit_stability_limit_in_n_sub():
    """A softer foot proxy (loop gain between 1 and 2): with relaxation 1 the explicit scheme
    is unstable at n_sub = 2 and stable at 3, as the frozen-bed recurrence predicts, and where
    it is stable it contracts at the predicted rate."""
    base = ['coupling.scheme="explicit"', "fem.foot.young_Pa=6e4"]
    r2 = _static(base + ["coupling.n_sub=2"], ramp=400, hold=400)
    r3 = _static(base + ["coupling.n_sub=3"], ramp=600, hold=600)
    g = r3.loop_gain
    assert 1.0 < g < 2.0
    assert V.explicit_min_n_sub(g) > 2 and not V.explicit_stable(g, 2) and V.explicit_stable(g, 3)
    assert not r2.stable and r2.hold_rate > 0.999   # chatter: the tips lift off the spheres and come back
    assert r3.stable
    assert r3.hold_rate == pytest.approx(V.explicit_rate(g, 3), abs=0.003)


@needs_gmsh
def test_impact_monolithic_is_the_mass_spring_and_staggered_converges():
    """A sphere striking a tip: the monolithic integration rebounds elastically (the foot
    proxy is quasi-static, the contact frictionless) with the mass-spring's peak force
    v0 sqrt(m kn / (1 + lambda)); the staggered errors grow with n_sub, the implicit
    scheme's below the explicit one's."""
    from studsim.studies.coupling_benchmarks import impact_runs
    rows, ref = impact_runs(n_subs=(2, 8), dt_fraction=0.01, progress=lambda m: None)
    a = ref["analytic"]
    assert ref["rebound_speed_m_s"] == pytest.approx(0.5, rel=1e-3)
    assert ref["impulse_Ns"] == pytest.approx(a["impulse_Ns"], rel=1e-3)
    assert ref["peak_force_N"] == pytest.approx(a["peak_force_N"], rel=5e-3)
    err = {(r["scheme"], r["n_sub"]): r["peak_force_error"] for r in rows}
    tip = {(r["scheme"], r["n_sub"]): r["peak_tip_error"] for r in rows}
    for s in ("explicit", "implicit"):
        assert 0 < err[s, 2] < err[s, 8] < 0.1
        assert tip[s, 2] < tip[s, 8]
    assert err["implicit", 2] < err["explicit", 2] and err["implicit", 8] < err["explicit", 8]


@needs_gmsh
def test_pressed_sphere_explicit_stability_in_n_sub():
    """A sphere pushed onto a tip, loop gain 1.4: the explicit scheme is unstable at n_sub = 2,
    as the frozen-bed limit predicts (it needs n_sub >= 2.8), and stable at 8, where the wall
    force settles at the body force."""
    from studsim.studies.coupling_benchmarks import stability_runs
    quiet = lambda m: None  # noqa: E731
    r2, = stability_runs(feet_young_Pa=(1.5e4,), n_subs=(2,), min_steps=1200, progress=quiet)  # grows at once
    r8, = stability_runs(feet_young_Pa=(1.5e4,), n_subs=(8,), min_steps=4800, progress=quiet)
    assert 1.0 < r2["loop_gain"] < 2.0 and not V.explicit_stable(r2["loop_gain"], 2)
    assert not r2["stable"]
    assert r8["stable"] and r8["force_error"] < 1e-3


@needs_gmsh
def test_loop_gain_estimate_and_the_run_record():
    """The power-iteration estimate of the loop gain (what a coupled run records at each
    phase's first step) meets the exact spectral radius, and leaves the scene as it was."""
    from coupling.loop_gain import loop_gain, loop_gain_estimate
    from studsim.studies.coupling_benchmarks import driver, materials
    cfg, d = driver(['coupling.scheme="explicit"', "fem.foot.young_Pa=6e4"])
    sc, w = V.fixed_spheres_under_tips(d, *materials(cfg))
    sc.move_wall(w, (0.0, 0.0, -5e-5))
    u = np.zeros((len(d.nodes), 3))
    before = sc.snapshot()
    est = loop_gain_estimate(sc, w, d.C, u)
    exact = loop_gain(sc, w, d.C, u)
    assert est == pytest.approx(exact, rel=0.01)
    assert np.array_equal(sc.pos, before["pos"]) and np.array_equal(sc.u, before["u"])
    d.phase_started()
    d.run(sc, w, 200)
    rec = d.loop_gains
    assert len(rec) == 1 and rec[0]["loop_gain"] == pytest.approx(exact, rel=0.01)
    assert rec[0]["frozen_bed_stable"] == V.explicit_stable(exact, d.n_sub)
