"""The engine comparison of ``validation/yade_ensemble.py`` on given cross-check results (no
Yade, no run): the statistics it reports are the ones the per-packing values give."""
import importlib.util
import json
import math
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("yade_ensemble", ROOT / "validation" / "yade_ensemble.py")
ye = importlib.util.module_from_spec(spec)
spec.loader.exec_module(ye)


def _crosscheck(avg_y, avg_s, force_y, force_s):
    eng = lambda a: {"average_torque_Nmm": a, "maximum_torque_Nmm": 2 * a, "spheres_lost": int(a) % 7,  # noqa: E731
                     "bed_top_after_settling_m": 0.017 + a * 1e-6, "wall_time_s": a, "version": "x", "git_commit": "y"}
    return {"yade": eng(avg_y), "studsim": eng(avg_s), "spheres": 1490, "dt_s": 3.2e-4,
            "lowering_force": [{"depth_mm": 16.0, "yade_N": 0.0, "studsim_N": 0.0},
                               {"depth_mm": 18.0, "yade_N": force_y, "studsim_N": force_s}]}


def test_engine_comparison_statistics(tmp_path):
    ya, st = [90.0, 70.0, 110.0, 80.0], [95.0, 60.0, 120.0, 100.0]
    fy, fs = [9.0, 11.0, 10.0, 12.0], [300.0, 250.0, 280.0, 310.0]
    runs = {s + 1: _crosscheck(ya[s], st[s], fy[s], fs[s]) for s in range(4)}
    cmp = ye.compare_engines(runs)
    assert cmp["seeds"] == [1, 2, 3, 4]
    a = cmp["difference"]["average_torque_Nmm"]
    se = math.hypot(np.std(ya, ddof=1) / 2, np.std(st, ddof=1) / 2)
    assert math.isclose(a["difference"], np.mean(st) - np.mean(ya)) and math.isclose(a["difference_se"], se)
    assert not a["exceeds_2se"]                              # 6.25 against an SE of 12
    f = cmp["difference"]["lowering_force_18mm_N"]           # the deepest bin, not the first
    assert math.isclose(f["difference"], np.mean(fs) - np.mean(fy)) and f["exceeds_2se"] and f["welch_p"] < 1e-3
    d = np.subtract(st, ya)
    p = cmp["paired"]["average_torque_Nmm"]
    assert math.isclose(p["mean"], d.mean()) and math.isclose(p["se"], d.std(ddof=1) / 2)
    assert math.isclose(cmp["difference"]["maximum_torque_Nmm"]["difference"], 2 * a["difference"])
    paths = ye.write_report(cmp, {"yade_version": "x", "scene": "a test"}, tmp_path)
    assert all(p.exists() for p in paths)
    back = json.loads(paths[0].read_text())
    assert back["studsim"]["average_torque_Nmm"]["values"] == st
    assert "| average torque [N.mm] | 87.5 ± 8.5 | 93.8 ± 12 |" in paths[1].read_text()
