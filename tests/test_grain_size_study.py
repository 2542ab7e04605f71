"""The grain-size analysis on rows with known statistics: the ensemble figures, the
jammed and pinch fractions, and the straight-line extrapolation to the real infill."""
import math

import numpy as np
import pytest

from studsim.studies.grain_size import PINCH_FRACTION, analyse, extrapolate, group


def _rows(variant, d50_mm, dist, averages, starts, pinches, seed0=1):
    return [{"variant": variant, "seed": seed0 + i, "grain_d50_mm": d50_mm, "grain_r_min_mm": d50_mm / 2,
             "grain_distribution": dist, "average_torque_Nmm": a, "maximum_torque_Nmm": 2 * a,
             "start_torque_Nmm": s, "lowering_final_force_up_N": 100.0 + d50_mm, "initial_slope_Nmm_per_deg": 1.0,
             "pinch_max_overlap_fraction": p, "pinched_spheres": int(p > PINCH_FRACTION), "spheres": 1000,
             "steps": 10, "wall_time_s": 5.0}
            for i, (a, s, p) in enumerate(zip(averages, starts, pinches))]


def test_group_figures():
    g = group(_rows("r4", 8.0, "monodisperse", [10, 20, 30, 40], [0, 300, -250, 100], [0.1, 0.5, 0.3, 0.05]),
              jam_Nmm=200.0)
    a = np.array([10, 20, 30, 40.0])
    assert g["average_torque_Nmm"]["mean"] == 25.0
    assert g["average_torque_Nmm"]["se"] == pytest.approx(a.std(ddof=1) / 2)
    assert g["start_torque_rms_Nmm"] == pytest.approx(math.sqrt((300 ** 2 + 250 ** 2 + 100 ** 2) / 4))
    assert (g["jammed"]["k"], g["jammed"]["n"]) == (2, 4)  # |start| > 200: 300 and -250
    assert g["pinch_exceeded"]["k"] == 2 and g["pinch_exceeded"]["se"] == pytest.approx(math.sqrt(0.25 / 4))
    assert g["cv_average"]["cv"] == pytest.approx(a.std(ddof=1) / 25)
    assert g["particle_steps"] == 10000 and g["seeds"] == [1, 2, 3, 4]


def test_extrapolation_recovers_a_straight_line_and_flags_a_curve():
    rng = np.random.default_rng(0)
    groups = {}
    for d in (8.0, 4.0, 2.0):  # average = 10 + 5 d, scatter of sd 1 over 6 seeds
        groups[f"d{d}"] = group(_rows(f"d{d}", d, "monodisperse", 10 + 5 * d + rng.normal(0, 1, 6), [0] * 6,
                                      [0.1] * 6), 200.0)
    groups["sieve"] = group(_rows("sieve", 3.0, "table-3.1", [999.0, 998.0], [0, 0], [0.1, 0.1]), 200.0)
    e = extrapolate(groups, "average_torque_Nmm", 1.0)
    assert e["sizes_mm"] == [8.0, 4.0, 2.0]  # the sieve curve is not in the fit
    assert abs(e["value"] - 15.0) < 3 * e["se"] and e["se"] < 1.0 and e["chi2_per_dof"] < 10
    for d in (8.0, 4.0, 2.0):  # a curve (100 / d): the chi^2 says the line does not hold
        groups[f"d{d}"] = group(_rows(f"d{d}", d, "monodisperse", 100 / d + rng.normal(0, 0.1, 6), [0] * 6,
                                      [0.1] * 6), 200.0)
    assert extrapolate(groups, "average_torque_Nmm", 1.0)["chi2_per_dof"] > 10
    del groups["d2.0"]
    assert extrapolate(groups, "average_torque_Nmm", 1.0) is None


def test_analysis_writes_its_table_and_plot(tmp_path):
    rows = _rows("r4", 8.0, "monodisperse", [50, 70, 60], [10, -20, 400], [0.9, 0.7, 0.8]) + \
        _rows("r2", 4.0, "monodisperse", [40, 45, 50], [5, -5, 0], [0.3, 0.1, 0.15]) + \
        _rows("x4", 3.9, "table-3.1", [30, 35], [1, 2], [0.1, 0.1])
    res = analyse(rows, tmp_path)
    md = (tmp_path / "grain_size.md").read_text()
    assert "| r4 | 8.00 | 3 (1,2,3) | 60.0 ± 5.8" in md and "| 1/3 |" in md
    assert (tmp_path / "grain_size.png").stat().st_size > 10_000
    f = res["finest_two"]["average_torque_Nmm"]
    assert f["d_mm"] == [4.0, 8.0] and f["difference"] == pytest.approx(-15.0) and f["within_2se"] is False  # 15 against 2 x 6.5


def test_the_extrapolation_is_tested_on_the_finest_set_and_the_halvings_reported():
    """On a straight line the coarser sets predict the finest one within 2 SE; on a curve
    (100 / d) they miss it, and the changes per halving grow as the curve does."""
    from studsim.studies.grain_size import finest_left_out, halvings
    rng = np.random.default_rng(1)
    line = {f"d{d}": group(_rows(f"d{d}", d, "monodisperse", 10 + 5 * d + rng.normal(0, 1, 6), [0] * 6, [0.1] * 6),
                           200.0) for d in (8.0, 4.0, 2.0, 1.0)}
    t = finest_left_out(line, "average_torque_Nmm")
    assert t["finest_mm"] == 1.0 and t["from_mm"] == [8.0, 4.0, 2.0] and t["within_2se"]
    assert abs(t["predicted"] - 15.0) < 3 * t["predicted_se"]
    curve = {f"d{d}": group(_rows(f"d{d}", d, "monodisperse", 100 / d + rng.normal(0, 0.5, 6), [0] * 6, [0.1] * 6),
                            200.0) for d in (8.0, 4.0, 2.0, 1.0)}
    t = finest_left_out(curve, "average_torque_Nmm")
    assert not t["within_2se"] and t["measured"] > t["predicted"]  # 100 against the line's ~70
    hs = halvings(curve, "average_torque_Nmm")
    assert [(h["from_mm"], h["to_mm"]) for h in hs] == [(8.0, 4.0), (4.0, 2.0), (2.0, 1.0)]
    assert [round(h["change"] / 12.5) for h in hs] == [1, 2, 4]  # 12.5, 25, 50: doubling each halving
    assert all(not h["within_2se_of_none"] for h in hs)
    del curve["d1.0"], curve["d2.0"]
    assert finest_left_out(curve, "average_torque_Nmm") is None  # two sets: nothing to test on
