"""The protocol's time scale and the independence analysis: the inertial number in the
summary against a hand computation, what a time scale changes in a run (steps, filter,
rows per degree, slopes per degree), and the independence tables on ensembles whose
differences are known."""
import csv
import json
import math

import numpy as np
import pytest

import studsim
from studsim.errors import UserError
from studsim.studies.independence import analyse, compare, settings

from .test_cases import CASES, SMOKE, STUDIES

SMOKE_DEEP = [*SMOKE, "protocol.lower_depth_m=0.011", "record.field_interval_s=0", "solver.threads=1"]


@pytest.fixture(scope="module")
def scaled_runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("rate")
    one = studsim.run(CASES / "infill-rotation", SMOKE_DEEP, d / "k1", progress=False)
    two = studsim.run(CASES / "infill-rotation", [*SMOKE_DEEP, "protocol.time_scale=2"], d / "k2", progress=False)
    return one, two


def test_inertial_number_matches_a_hand_computation(scaled_runs):
    _, r = scaled_runs
    s = r.summary
    # by hand from the case's inputs and the bed the run reports: the rotation's fastest
    # point is the ring radius plus the stud's reach, at 50 deg/s x 2
    omega = math.radians(50.0) * 2.0
    v = omega * (0.015 + s["studs"]["reach_mm"] * 1e-3)
    h = s["bed_top_m"] - (s["tip_start_m"] - 0.011)
    assert h > 0.008  # deeper than a grain: the depth is the tips' own
    p = s["bed_packing_fraction"] * 9615.2 * 9.81 * h / 2
    gamma_dot = v / (10 * 0.008)
    hand = gamma_dot * 0.008 / math.sqrt(p / 9615.2)
    # (the DEM wall is the 32-sided equal-area frustum: its farthest vertex lies 1e-4 of the
    # reach from the design's round edge)
    assert s["inertial_number"] == pytest.approx(hand, rel=1e-3)
    ph = s["motion"]["phases"]
    assert ph["rotate"]["pressure_Pa"] == pytest.approx(p, rel=1e-12)
    assert ph["lower"]["inertial_number"] == pytest.approx(0.05 * 2 / (10 * math.sqrt(p / 9615.2)), rel=1e-9)
    assert s["motion"]["time_scale"] == 2.0 and ph["rotate"]["time_scale"] == 2.0
    # both phases are far above the bound at this smoke speed: both warned
    assert [w.split(":")[0] for w in s["warnings"]] == ["lower", "rotate"]


def test_time_scale_runs_the_same_travel_in_a_kth_of_the_time(scaled_runs):
    a, b = (r.summary for r in scaled_runs)
    assert a["bed_top_m"] == b["bed_top_m"]  # the same seed settles the same bed
    pa, pb = ({p["name"]: p for p in s["phases"]} for s in (a, b))
    for name in ("lower", "rotate"):
        ta, tb = pa[name]["steps"] * pa[name]["dt_s"], pb[name]["steps"] * pb[name]["dt_s"]
        assert tb == pytest.approx(ta / 2, rel=0.01)
    rows = []
    for r in scaled_runs:
        with open(r.out / "timeseries.csv") as fh:
            rows.append([x for x in csv.DictReader(fh) if x["phase_name"] == "rotate"])
    # the record rate follows the time scale: the same rows per degree of rotation
    assert len(rows[0]) > 10 and abs(len(rows[0]) - len(rows[1])) <= 1
    for s in (a, b):
        rate = 50.0 * (2.0 if s is b else 1.0)
        assert s["initial_slope_Nmm_per_deg"] == pytest.approx(s["initial_slope_Nmm_per_s"] / rate, rel=1e-12)
        assert s["angle_of_maximum_deg"] == pytest.approx(s["time_of_maximum_s"] * rate, rel=1e-12)


def test_time_scale_out_of_range_is_refused_before_any_work(tmp_path):
    with pytest.raises(UserError, match="protocol.time_scale"):
        studsim.run(CASES / "infill-rotation", [*SMOKE_DEEP, "protocol.time_scale=0"], tmp_path / "x", progress=False)
    assert not (tmp_path / "x").exists()


def _rows(values_by_setting: dict, key="protocol.time_scale"):
    rows = []
    for v, vals in values_by_setting.items():
        for seed, x in enumerate(vals, 1):
            rows.append({"variant": "", key: v, "seed": seed, "average_torque_Nmm": x,
                         "spheres": 100, "steps": 1000 / v, "wall_time_s": 10.0 / v})
    return rows


def test_independence_difference_and_its_standard_errors():
    ref = {1: 10.0, 2: 12.0, 3: 14.0}
    a = {1: 11.0, 2: 13.0, 3: 16.0}
    c = compare(a, ref, 5.0)
    se_ref = np.std([10, 12, 14], ddof=1) / math.sqrt(3)
    se_a = np.std([11, 13, 16], ddof=1) / math.sqrt(3)
    assert c["difference"] == pytest.approx(40 / 3 - 12)
    assert c["difference_se"] == pytest.approx(math.hypot(se_a, se_ref))
    assert c["paired_difference"] == pytest.approx(4 / 3)
    assert c["paired_difference_se"] == pytest.approx(np.std([1, 1, 2], ddof=1) / math.sqrt(3))
    assert c["within_2se"] and not c["within_tolerance"] and not c["resolves_tolerance"]


def test_independence_accepts_the_last_value_of_an_unbroken_run_of_passes(tmp_path):
    rng = np.random.default_rng(3)
    base = rng.normal(100.0, 1.0, 8)
    data = {1.0: base, 3.0: base + rng.normal(0, 0.3, 8), 10.0: base + 40.0, 30.0: base + 0.1}
    cfg = {"key": "protocol.time_scale", "reference": 1.0, "accept": "largest", "tolerance_percent": 5.0,
           "metrics": ["average_torque_Nmm"]}
    res = analyse(_rows(data), cfg, tmp_path)
    v = res["variants"][""]
    # 30 is back within 2 SE, but 10 is not: a broken run stops the acceptance at 3
    assert [t["passes"] for t in v["table"]] == [True, True, False, True]
    assert v["accepted"] == 3.0 and v["accepted_within_tolerance"] == 3.0
    assert v["table"][1]["cost_ratio"] == pytest.approx(1 / 3)
    assert (tmp_path / "independence.md").exists() and (tmp_path / "independence.png").exists()
    assert "**3**" in (tmp_path / "independence.md").read_text()


def test_a_grass_only_ensemble_is_costed_by_its_fibre_node_substeps(tmp_path):
    from studsim.studies.sweep import summary_metrics
    # a grass-only run has no spheres: its work is the fibres' (free nodes x sub-steps x steps)
    summary = {"spheres": 0, "steps": 1000, "grass": {"tufts": 6, "segments_per_tuft": 10, "substeps_per_step": 8}}
    assert summary_metrics(summary)["fibre_node_substeps"] == 6 * 10 * 8 * 1000
    assert "fibre_node_substeps" not in summary_metrics({"spheres": 100, "steps": 1000})
    rows = []
    for scaling, substeps in ((1.0, 80), (10.0, 25), (100.0, 8)):
        for seed in (1, 2, 3):
            rows.append({"variant": "", "grass.mass_scaling": scaling, "seed": seed, "average_torque_Nmm": 60.0 + seed,
                         "spheres": 0, "steps": 1000, "wall_time_s": 5.0 * seed,
                         "fibre_node_substeps": 60 * substeps * 1000})
    cfg = {"key": "grass.mass_scaling", "reference": 1.0, "accept": "largest", "tolerance_percent": 5.0,
           "metrics": ["average_torque_Nmm"]}
    v = analyse(rows, cfg, tmp_path)["variants"][""]
    assert [t["cost_ratio"] for t in v["table"]] == pytest.approx([1.0, 25 / 80, 8 / 80])
    assert {t["cost_basis"] for t in v["table"]} == {"fibre node-substeps"}
    assert "cost per run / reference (fibre node-substeps)" in (tmp_path / "independence.md").read_text()


def test_independence_section_is_checked_against_the_grid(tmp_path):
    grid = {"bed.box_inside_m": [0.2123, 0.12]}
    assert settings("s.toml", {"reference": 0.2123, "accept": "smallest"}, grid)["key"] == "bed.box_inside_m"
    with pytest.raises(UserError, match=r"independence.reference' = 0.3"):
        settings("s.toml", {"reference": 0.3}, grid)
    with pytest.raises(UserError, match="independence.accept"):
        settings("s.toml", {"reference": 0.2123, "accept": "cheapest"}, grid)
    with pytest.raises(UserError, match="independence.colour"):
        settings("s.toml", {"reference": 0.2123, "colour": 1}, grid)


def test_observed_order_uses_only_differences_above_two_standard_errors(tmp_path):
    rng = np.random.default_rng(7)
    n_subs = [25, 50, 100, 200, 400]
    noise = {n: rng.normal(0.0, 0.5, 6) for n in n_subs}
    rows = []
    for n in n_subs:
        for seed in range(1, 7):
            e = noise[n][seed - 1]
            # first order in the coupling step; a metric that does not move; one moved only at the coarsest
            rows.append({"variant": "", "coupling.n_sub": n, "seed": seed, "spheres": 100, "steps": 1000,
                         "average_torque_Nmm": 50.0 + 0.1 * n + e, "maximum_torque_Nmm": 80.0 + 10 * e,
                         "start_torque_Nmm": 20.0 + e + (30.0 if n == 400 else 0.0)})
    metrics = ["average_torque_Nmm", "maximum_torque_Nmm", "start_torque_Nmm"]
    cfg = settings("s.toml", {"reference": 25, "fit_order": True, "metrics": metrics},
                   {"coupling.n_sub": n_subs})
    v = analyse(rows, cfg, tmp_path)["variants"][""]
    orders = v["orders"]
    mean = {n: np.mean([r["average_torque_Nmm"] for r in rows if r["coupling.n_sub"] == n]) for n in n_subs}
    hand = np.polyfit(np.log(n_subs[1:]), np.log([abs(mean[n] - mean[25]) for n in n_subs[1:]]), 1)[0]
    assert orders["average_torque_Nmm"]["order"] == pytest.approx(hand, rel=1e-12)
    assert len(orders["average_torque_Nmm"]["points"]) == 4
    # inside the noise: no order, rather than the slope of noise
    assert not np.isfinite(orders["maximum_torque_Nmm"]["order"])
    assert not np.isfinite(orders["start_torque_Nmm"]["order"]) and len(orders["start_torque_Nmm"]["points"]) == 1
    md = (tmp_path / "independence.md").read_text()
    assert "Observed order" in md and "start_torque_Nmm n/a (1 of 4 above 2 SE)" in md
    with pytest.raises(UserError, match="fit_order"):
        settings("s.toml", {"reference": "rigid", "fit_order": True}, {"coupling.scheme": ["rigid", "explicit"]})


def test_independence_of_a_named_setting_compares_without_accepting(tmp_path):
    # coupling.scheme = "rigid" against "explicit": the same tables, a plot with one position per
    # name, and no accepted value (names have no cheaper direction)
    rows = [{"variant": "", "coupling.scheme": sch, "seed": seed, "average_torque_Nmm": 60.0 + seed + 3.0 * (sch == "rigid"),
             "spheres": 10, "steps": 100, "wall_time_s": 1.0} for sch in ("rigid", "explicit") for seed in (1, 2, 3)]
    cfg = {"key": "coupling.scheme", "reference": "rigid", "accept": "largest", "tolerance_percent": 5.0,
           "metrics": ["average_torque_Nmm"]}
    res = analyse(rows, cfg, tmp_path)
    t = {r["value"]: r for r in res["variants"][""]["table"]}
    assert t["explicit"]["metrics"]["average_torque_Nmm"]["paired_difference"] == pytest.approx(-3.0)
    assert t["explicit"]["metrics"]["average_torque_Nmm"]["paired_difference_se"] == pytest.approx(0.0)
    assert not t["explicit"]["passes"]  # 3 N.mm apart with a spread of 1: beyond 2 SE
    md = (tmp_path / "independence.md").read_text()
    assert "| explicit | 3 |" in md and "nothing is accepted" in md and "Accepted (" not in md
    assert (tmp_path / "independence.png").exists()

def test_shipped_independence_sweeps_compare_with_the_thesis_setting():
    from studsim.config import defaults
    from studsim.studies.sweep import load_sweep
    d = defaults()
    for name, key, thesis in (("rate-independence", "protocol.time_scale", d["protocol"]["time_scale"]),
                              ("domain-independence", "bed.box_inside_m", d["bed"]["box_inside_m"])):
        sw = load_sweep(STUDIES / name)
        assert sw["analysis"] == "independence" and len(sw["seeds"]) >= 5
        assert sw["independence"]["key"] == key and sw["independence"]["reference"] == thesis


def test_fast_preset_changes_only_the_verified_keys_and_the_thesis_cases_keep_the_thesis_rate():
    from studsim.config import load_case

    def flat(d, prefix=""):
        out = {}
        for k, v in d.items():
            out.update(flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
        return out
    thesis, _ = load_case(CASES / "infill-rotation")
    fast, _ = load_case(CASES / "infill-rotation-fast")
    a, b = flat(thesis), flat(fast)
    assert {k for k in a if a[k] != b[k]} == {"protocol.time_scale", "bed.box_inside_m"}
    assert b["protocol.time_scale"] > 1 and b["bed.box_inside_m"] < a["bed.box_inside_m"]
    for case in ("infill-rotation", "infill-push-two-stud", "infill-push-three-stud", "coupled-rotation",
                 "grass-infill-rotation"):
        cfg, _ = load_case(CASES / case)
        assert cfg["protocol"]["time_scale"] == 1.0 and not cfg["protocol"]["fast"], case


def test_fine_preset_is_the_grain_size_reference_with_only_the_tested_reductions():
    """cases/infill-rotation-fine: the set-up of the 1 mm reference ensemble (studies/fine-preset-1mm's
    "reference" variant, the grain-size-levelled study's r = 1 mm set) but for the reductions its
    ensembles test: the time scale (3 -> 6) and the graded bed (its zone and the fill its coarse
    outer zone needs to settle above the level), at the reference's time step."""
    from studsim.config import load_case
    from studsim.studies.sweep import load_sweep, physics_of
    from studsim.tables import flatten
    sw = load_sweep(STUDIES / "fine-preset-1mm")
    ref = next(r for r in sw["runs"] if r["variant"] == "reference" and r["seed"] == 1)
    pre = next(r for r in sw["runs"] if r["variant"] == "preset" and r["seed"] == 1)
    a = flatten(physics_of(load_case(ref["base"], ref["sets"])[0]))
    b = flatten(physics_of(load_case(pre["base"], pre["sets"])[0]))
    assert {k for k in a if a[k] != b[k]} == {"protocol.time_scale", "bed.fine_zone_radius_m", "bed.fill_height_m"}
    assert (a["protocol.time_scale"], b["protocol.time_scale"]) == (3.0, 6.0)
    assert a["bed.fine_zone_radius_m"] == 0 and b["bed.fine_zone_radius_m"] > 0
    assert b["solver.time_step_factor"] == 0.2 and b["bed.radius_m"] == 0.001 and b["protocol.start"] == "light-contact"


def test_pinch_measure_reads_the_overlap_under_a_wall():
    from dem.materials import FrictMat
    from dem.scene import Scene
    from geometry.mesh import SurfaceMesh
    from studsim.scene_build import pinch
    sc = Scene(gravity_m_s2=(0, 0, 0))
    m = sc.add_material(FrictMat(3e6, 0.48, 9615.2, 38.0))
    r = 0.004
    # two spheres held in place under a flat plate: one pressed 0.3 r into it, one 0.1 r
    sc.add_spheres(np.array([[0.0, 0.0, 0.0], [0.02, 0.0, -0.0008]]), r, m, blocked=63)
    plate = SurfaceMesh(np.array([[-0.05, -0.05, 0.0], [0.05, -0.05, 0.0], [0.05, 0.05, 0.0], [-0.05, 0.05, 0.0]]),
                        np.array([[0, 1, 2], [0, 2, 3]]))
    w = sc.add_wall(plate, m, name="plate")
    sc.move_wall(w, (0.0, 0.0, 0.7 * r))
    sc.set_time_step(1e-6)
    sc.run(1)
    worst, n = pinch(sc, w)
    assert worst == pytest.approx(0.3, rel=1e-9) and n == 1


def test_independence_subset_compares_like_with_like(tmp_path):
    rng = np.random.default_rng(5)
    rows = []
    for v in (1.0, 3.0):
        for seed in range(1, 9):
            jammed = seed % 2 == 0  # half the runs of each setting sit in another population
            rows.append({"variant": "", "protocol.time_scale": v, "seed": seed, "spheres": 10, "steps": 10,
                         "wall_time_s": 1.0, "lowering_final_force_up_N": 300.0 if jammed else 185.0,
                         "average_torque_Nmm": (400.0 if jammed else 50.0) + rng.normal(0, 1.0) + 0.5 * v})
    cfg = settings("s.toml", {"reference": 1.0, "metrics": ["average_torque_Nmm"],
                              "subset": {"metric": "lowering_final_force_up_N", "max": 215.0}},
                   {"protocol.time_scale": [1.0, 3.0]})
    res = analyse(rows, cfg, tmp_path)
    full = res["variants"][""]["table"][1]["metrics"]["average_torque_Nmm"]
    sub = res["subset"]["variants"][""]["table"][1]["metrics"]["average_torque_Nmm"]
    assert sub["n"] == 4 and full["n"] == 8
    # the populations' spread hides the 1 N.mm shift in the whole ensembles; the subset resolves it
    assert full["difference_se"] > 50 and sub["difference_se"] < 1.5
    assert sub["difference"] == pytest.approx(1.0, abs=3 * sub["difference_se"])
    assert "The subset" in (tmp_path / "independence.md").read_text() and (tmp_path / "independence_subset.png").exists()


def test_each_phase_can_have_its_own_time_scale(tmp_path):
    """protocol.time_scale_lower / time_scale_rotate set one phase's rate, the other keeps
    protocol.time_scale: the lowering's steps and the rotation's follow, and the summary's
    motion block says each phase's factor."""
    base = studsim.run(CASES / "infill-rotation", [*SMOKE_DEEP, "protocol.time_scale=2"], tmp_path / "a", progress=False)
    own = studsim.run(CASES / "infill-rotation", [*SMOKE_DEEP, "protocol.time_scale=2", "protocol.time_scale_lower=4"],
                      tmp_path / "b", progress=False)
    pa = {p["name"]: p for p in base.summary["phases"]}
    pb = {p["name"]: p for p in own.summary["phases"]}
    assert abs(pb["lower"]["steps"] - pa["lower"]["steps"] / 2) <= 1 and pb["rotate"]["steps"] == pa["rotate"]["steps"]
    m = own.summary["motion"]["phases"]
    assert m["lower"]["time_scale"] == 4.0 and m["rotate"]["time_scale"] == 2.0


def test_graded_preset_is_the_reference_with_only_the_reductions_verified_alone():
    """cases/infill-rotation-graded: the 1 mm reference set-up (studies/fine-preset-surface-1mm's
    "reference", the grain-size-levelled r = 1 mm set) but for the graded bed levelled by its
    surface (its zone, the fill its outer zone needs, the strike and its level) and the lowering's
    own time scale; and it is the configuration its ensemble was measured on (the study's
    "candidate" runs)."""
    from studsim.config import load_case
    from studsim.studies.sweep import load_sweep, physics_of
    from studsim.tables import flatten
    sw = load_sweep(STUDIES / "fine-preset-surface-1mm")
    ref = next(r for r in sw["runs"] if r["variant"] == "reference" and r["seed"] == 1)
    cand = next(r for r in sw["runs"] if r["variant"] == "candidate" and r["seed"] == 1)
    a = flatten(physics_of(load_case(ref["base"], ref["sets"])[0]))
    b = flatten(physics_of(load_case(CASES / "infill-rotation-graded", ["solver.seed=1"])[0]))
    assert {k for k in a if a[k] != b[k]} == {"bed.fine_zone_radius_m", "bed.fill_height_m", "bed.level_by",
                                              "bed.level_top_m", "protocol.time_scale_lower"}
    assert (a["protocol.time_scale"], b["protocol.time_scale"], b["protocol.time_scale_lower"]) == (3.0, 3.0, 6.0)
    assert b["bed.level_by"] == "surface" and b["solver.time_step_factor"] == 0.2 and b["bed.radius_m"] == 0.001
    assert flatten(physics_of(load_case(cand["base"], cand["sets"])[0])) == b
