"""A bed levelled to a chosen top (``bed.level_top_m``): the straightedge's cut, the bed it
leaves, and the refusals before any work."""
import json

import numpy as np
import pytest

from dem.packing import bed_top, strike_off

CASE = "cases/infill-rotation"
SMALL = ["bed.box_inside_m=0.08", "studs.ring_radius_m=0.015", "bed.radius_m=0.004", "solver.settle_steps_min=500", "solver.settle_steps_max=3000",
         "solver.threads=1"]


def _loose_lattice(r=0.002, n_xy=20, n_z=12, seed=3):
    """Spheres on a jittered cubic lattice (not a packing: a bed top to cut)."""
    rng = np.random.default_rng(seed)
    g = np.stack(np.meshgrid(np.arange(n_xy), np.arange(n_xy), np.arange(n_z), indexing="ij"), -1).reshape(-1, 3)
    pos = (g + 0.5) * 2.2 * r + rng.uniform(-0.05, 0.05, g.shape) * r
    pos[:, :2] -= n_xy * 1.1 * r
    return pos, np.full(len(pos), r), (-n_xy * 1.1 * r,) * 2, (n_xy * 1.1 * r,) * 2


@pytest.mark.parametrize("target_mm", [12.0, 20.0, 33.3])
def test_strike_off_leaves_the_top_asked_for(target_mm):
    pos, r, lo, hi = _loose_lattice()
    cut = strike_off(pos, r, lo, hi, target_mm * 1e-3)
    kept = ~cut
    top = bed_top(pos[kept], r[kept], lo, hi)
    # the probe's reading moves in steps of one layer's jitter: within a tenth of a radius
    assert abs(top - target_mm * 1e-3) < 0.1 * r[0]
    # a straightedge: every grain kept lies below every grain removed
    assert pos[kept, 2].max() < pos[cut, 2].min()


def test_strike_off_refuses_a_bed_below_the_level():
    pos, r, lo, hi = _loose_lattice(n_z=4)
    with pytest.raises(ValueError, match="below the level"):
        strike_off(pos, r, lo, hi, 0.05)


def test_levelled_bed_reads_its_level_and_resettles():
    from studsim.config import load_case
    from studsim.scene_build import build_bed, settled_fraction
    cfg, _ = load_case(CASE, [*SMALL, "bed.fill_height_m=0.036"])
    free, free_top, _, _ = build_bed(cfg)
    cfg_l, _ = load_case(CASE, [*SMALL, "bed.fill_height_m=0.036", "bed.level_top_m=0.02"])
    lev, top, steps, _ = build_bed(cfg_l)
    assert free_top > 0.024                      # the fill settles well above the level
    assert abs(top - 0.02) < 0.1 * 0.004         # and the levelled bed reads the level
    assert lev.n_spheres < free.n_spheres
    assert steps >= 500 + 500                    # the settling and a second one after the cut
    # at rest again, nothing left standing a grain above the level
    assert lev.kinetic_energy() / lev.n_spheres < cfg_l["solver"]["settle_ke_per_sphere_J"]
    assert (lev.pos[:, 2] + lev.radius).max() < 0.02 + 2 * 0.004
    # the bed below the cut is the same bed: its solid fraction within a few percent of the free one's
    f_free = settled_fraction(free, 0.08, 0.02)
    f_lev = settled_fraction(lev, 0.08, top)
    assert abs(f_lev - f_free) < 0.05 * f_free
    # the preflight's count (the cost it prints before work) is the levelled bed's: within 15 %
    # on this bed ten grains across, whose wall layers are looser than the study beds' (3 %)
    from studsim.preflight import expected_kept_spheres
    assert abs(expected_kept_spheres(cfg_l) - lev.n_spheres) < 0.15 * lev.n_spheres


@pytest.mark.parametrize("sets, words", [
    (["bed.fill_height_m=0.025", "bed.level_top_m=0.02"], "needs a fill at least one grain"),
    (["bed.fill_height_m=0.036", "bed.level_top_m=0.02", "bed.packing_fraction=0.2"], "nothing to strike off"),
])
def test_level_refused_before_work(tmp_path, capsys, sets, words):
    from studsim.cli import main
    code = main(["run", CASE, "--out", str(tmp_path / "r"), "--quiet", "--set", "solver.threads=1",
                 *sum((["--set", s] for s in sets), [])])
    err = capsys.readouterr().err
    assert code == 2 and words in err and "bed.level_top_m" in err, err
    assert not (tmp_path / "r").exists()


def test_levelled_run_summary_reports_the_level(tmp_path):
    from studsim.cli import main
    out = tmp_path / "lv"
    sets = [*SMALL, "bed.fill_height_m=0.036", "bed.level_top_m=0.02", 'protocol.start="light-contact"',
            "protocol.lower_depth_m=0.004", "protocol.lower_speed_m_s=0.05", "protocol.rotation_deg=2",
            "protocol.rotation_rate_deg_s=50", "record.plots=false",
            "record.field_interval_s=0", "record.sample_rate_hz=2000"]
    assert main(["run", CASE, "--out", str(out), "--quiet", *sum((["--set", s] for s in sets), [])]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert abs(s["bed_top_m"] - 0.02) < 0.1 * 0.004 and s["tip_start_m"] >= s["bed_top_m"]


def test_a_bed_that_blows_up_while_it_settles_is_refused(tmp_path, capsys):
    """A time step below the single contact's critical one (the preflight lets it through)
    but unstable for a packing: grains leave the box while the bed settles, and the run is
    refused in one line naming solver.time_step_factor before any stud moves."""
    from studsim.cli import main
    code = main(["run", "cases/quick-rotation", "--out", str(tmp_path / "r"), "--quiet", "--set", "solver.threads=1",
                 "--set", "solver.time_step_factor=0.38"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "blew up while it settled" in err and "solver.time_step_factor" in err, err
    assert not (tmp_path / "r").exists()
    assert main(["run", "cases/quick-rotation", "--out", str(tmp_path / "ok"), "--quiet", "--set", "solver.threads=1",
                 "--set", "solver.time_step_factor=0.2"]) == 0
