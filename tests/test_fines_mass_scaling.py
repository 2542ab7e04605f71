"""Fines mass scaling (``bed.fines_mass_scaling_radius_m``): the scaled grains' mass and
inertia, the time step it gives, and that it travels with the bed (checkpoint, cache)."""
import json

import numpy as np
import pytest

from dem.materials import FrictMat
from dem.scene import Scene

CASE = "cases/infill-rotation"
SIEVE = ["bed.size_distribution=\"table-3.1\"", "bed.coarse_graining=6.0", "bed.box_inside_m=0.08",
         "studs.ring_radius_m=0.015", "bed.fill_height_m=0.02", "solver.settle_steps_min=300",
         "solver.settle_steps_max=600", "solver.threads=1"]


def _two_spheres():
    sc = Scene(gravity_m_s2=(0.0, 0.0, -9.81))
    m = sc.add_material(FrictMat(young_Pa=3e6, poisson=0.48, density_kg_m3=1000.0, friction_deg=30.0))
    sc.add_spheres(np.array([[0, 0, 0.01], [0.01, 0, 0.01]]), np.array([0.001, 0.004]), m)
    return sc


def test_density_scaling_scales_mass_and_inertia_together_and_the_step_as_its_root():
    sc = _two_spheres()
    m0, i0, dt0 = sc.mass.copy(), sc.inertia.copy(), sc.rayleigh_time_step()
    crit0 = sc.critical_time_step()[0]
    sc.scale_density([16.0, 1.0])  # the small grain: (4 mm / 1 mm)^2
    assert sc.mass[0] == pytest.approx(16 * m0[0]) and sc.mass[1] == m0[1]
    assert sc.inertia[0] / sc.mass[0] == pytest.approx(i0[0] / m0[0])  # 0.4 r^2: inertia follows the mass
    # the Rayleigh step goes as r sqrt(rho): the 1 mm grain now steps as the 4 mm one
    assert sc.rayleigh_time_step() == pytest.approx(4 * dt0, rel=1e-12)
    assert sc.critical_time_step()[0] > 3.5 * crit0
    with pytest.raises(ValueError):
        sc.scale_density([0.0, 1.0])


def test_the_scaling_survives_a_state_and_a_removal():
    sc = _two_spheres()
    sc.scale_density([9.0, 1.0])
    sc.set_time_step(1e-6)
    st = sc.to_state()
    other = _two_spheres().from_state(st)
    assert np.array_equal(other.mass, sc.mass)
    sc.add_spheres(np.array([[0.02, 0, 0.01]]), 0.002, 0)  # a sphere added later keeps the others' scales
    assert sc.mass_scale.tolist() == [9.0, 1.0, 1.0]
    sc.remove_spheres(np.array([False, True, True]))
    assert sc.mass_scale.tolist() == [9.0]
    plain = _two_spheres()
    plain.set_time_step(1e-6)
    assert "mass_scale" not in plain.to_state()  # an unscaled scene's state is as it always was


def test_a_scaled_sieve_bed_steps_as_its_cut_and_says_so(tmp_path):
    from studsim.config import load_case
    from studsim.scene_build import build_bed
    cfg, _ = load_case(CASE, SIEVE)
    plain, _, _, _ = build_bed(cfg)
    cut = 2.0 * float(plain.radius.min())
    cfg_s, _ = load_case(CASE, [*SIEVE, f"bed.fines_mass_scaling_radius_m={cut}"])
    scaled, _, _, _ = build_bed(cfg_s)
    small = scaled.radius < cut
    assert small.any() and np.allclose(scaled.mass_scale[small], (cut / scaled.radius[small]) ** 2)
    assert np.all(scaled.mass_scale[~small] == 1.0)
    # the smallest grain no longer sets the step: every grain below the cut steps as the cut
    assert scaled.dt / plain.dt == pytest.approx(2.0, rel=0.02)


def test_a_run_with_scaled_fines_reports_them(tmp_path):
    from studsim.cli import main
    cut = 0.0045
    sets = [*SIEVE, f"bed.fines_mass_scaling_radius_m={cut}", 'protocol.start="bed-top"', "protocol.lower_depth_m=0.004",
            "protocol.lower_speed_m_s=0.05", "protocol.rotation_deg=2", "protocol.rotation_rate_deg_s=50",
            "record.plots=false", "record.field_interval_s=0", "record.sample_rate_hz=2000"]
    out = tmp_path / "r"
    assert main(["run", CASE, "--out", str(out), "--quiet", *sum((["--set", s] for s in sets), [])]) == 0
    s = json.loads((out / "summary.json").read_text())
    fm = s["grains"]["fines_mass_scaling"]
    assert fm["radius_m"] == cut and fm["spheres_scaled"] > 0 and fm["largest_factor"] > 1
    assert 0 < fm["added_mass_fraction"] and "density-scaled" in s["phases"][0]["dt_limited_by"]
