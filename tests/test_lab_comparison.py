"""The ensemble-against-lab table: the lab's Table 4.1 statistics, the 2 SE rule and the
spread's chi-square interval, on known numbers and on a shipped ensemble file."""
import math

import numpy as np
import pytest

from studsim.studies.lab_comparison import LAB, LAB_INITIAL_SLOPE_NMM_S, compare, from_ensemble


def test_table_4_1_statistics_and_the_2se_rule():
    per = {"average_torque_Nmm": [100.0, 110.0, 120.0, 130.0, 140.0],
           "maximum_torque_Nmm": [300.0, 350.0, 400.0, 450.0, 500.0],
           "initial_slope_Nmm_per_deg": [40.0, 41.0, 42.0, 43.0, 44.0]}
    r = compare(per, [1, 2, 3, 4, 5])
    lab = np.array(LAB_INITIAL_SLOPE_NMM_S)
    assert r["lab_initial_slope"]["mean"] == pytest.approx(41.13)
    assert r["lab_initial_slope"]["se"] == pytest.approx(lab.std(ddof=1) / math.sqrt(10))
    avg, mx, sl = r["rows"]
    assert avg["model_mean"] == 120.0 and avg["difference"] == pytest.approx(120.0 - 113.6)
    assert avg["within_2se"] is True  # 6.4 against 2 x 7.07
    assert mx["within_2se"] is True and sl["within_lab_range"] is True and sl["within_2se"] is True
    sd = r["spread"][0]
    assert sd["model_sd_ci95"][0] < sd["model_sd"] < sd["model_sd_ci95"][1]
    per["average_torque_Nmm"] = [200.0, 201.0, 202.0, 203.0, 204.0]
    assert compare(per, [1, 2, 3, 4, 5])["rows"][0]["within_2se"] is False


def test_descending_slope_and_the_grass_column():
    """Table 4.1 gives a descending slope (2-60 s) only for grass+infill: the infill comparison
    shows the model's without a lab figure; the grass+infill one compares both slopes with that
    column's repeats and uses its targets and Table 5.1 row."""
    per = {"average_torque_Nmm": [900.0, 1000.0, 950.0, 1050.0, 980.0],
           "maximum_torque_Nmm": [1900.0, 2000.0, 1950.0, 2100.0, 1800.0],
           "initial_slope_Nmm_per_deg": [200.0, 230.0, 210.0, 250.0, 220.0],
           "descending_slope_Nmm_per_s": [40.0, 44.0, 42.0, 46.0, 48.0]}
    inf = compare(per, [1, 2, 3, 4, 5], rate_deg_s=2.0)
    d = inf["rows"][-1]
    assert d["figure"].startswith("descending") and d["lab"] is None and d["within_2se"] is None
    assert d["model_mean"] == pytest.approx(22.0)            # per second at 2 deg/s -> at 1 deg/s
    g = compare(per, [1, 2, 3, 4, 5], rate_deg_s=2.0, turf="grass+infill")
    avg, mx, ini, desc = g["rows"]
    lab_desc = np.array(LAB["grass+infill"]["descending_slope"])
    assert desc["lab"] == pytest.approx(lab_desc.mean()) and desc["lab_range"] == [14.6, 33.5]
    assert desc["within_2se"] is True                          # 22.0 against 23.5 ± 2.0
    assert ini["lab"] == pytest.approx(np.mean(LAB["grass+infill"]["initial_slope"])) and ini["within_2se"] is True
    assert avg["lab"] == 967.2 and g["spread"][0]["lab_sd_17mm"] == 276.0
    with pytest.raises(ValueError):
        compare(per, [1], turf="grass")


def test_from_a_shipped_ensemble(tmp_path):
    res = from_ensemble("validation/results/main_job_ensemble_5seeds.json", tmp_path)
    assert res["model"]["average"]["n"] == 5
    assert (tmp_path / "lab_comparison.png").stat().st_size > 10_000
    md = (tmp_path / "lab_comparison.md").read_text()
    assert "Table 4.1" in md and "descending slope" in md and "not in Table 4.1 for this turf" in md
