"""The ensemble-against-lab table: the lab's Table 4.1 statistics, the 2 SE rule and the
spread's chi-square interval, on known numbers and on a shipped ensemble file."""
import math

import numpy as np
import pytest

from studsim.studies.lab_comparison import LAB_INITIAL_SLOPE_NMM_S, compare, from_ensemble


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


def test_from_a_shipped_ensemble(tmp_path):
    res = from_ensemble("benchmarks/results/main_job_ensemble_5seeds.json", tmp_path)
    assert res["model"]["average"]["n"] == 5
    assert (tmp_path / "lab_comparison.png").stat().st_size > 10_000
    assert "Table 4.1" in (tmp_path / "lab_comparison.md").read_text()
