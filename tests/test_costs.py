"""What a run will cost, before it runs (studsim/costs.py, ``studsim run --dry-run``)."""
import json

import pytest

from studsim import costs
from studsim.cli import main

from .test_cases import CASES


@pytest.fixture()
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("STUDSIM_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


def test_no_wall_time_without_a_measured_rate(cache):
    p = costs.predict(1000, 5000, 1)
    assert p["particle_steps"] == 5e6 and p["wall_s"] is None and "no earlier run" in p["basis"]


def test_rates_near_the_size_are_used_and_far_ones_are_not(cache):
    costs.record(1000, 1, 1e8, 10.0)      # 1e7 particle-steps/s
    costs.record(4000, 1, 4e8, 20.0)      # 2e7
    costs.record(1000, 2, 1e9, 10.0)      # another thread count: not used for 1 thread
    assert costs.predict(1000, 1e4, 1)["wall_s"] == pytest.approx(1.0)
    mid = costs.predict(2000, 1e4, 1)     # halfway in log(size): the geometric mean of the rates
    assert mid["particle_steps_per_s"] == pytest.approx((1e7 * 2e7) ** 0.5) and "interpolated" in mid["basis"]
    far = costs.predict(100000, 1e4, 1)
    assert far["wall_s"] is None and "similar size" in far["basis"] and "4000 spheres" in far["basis"]
    costs.record(1000, 1, 1e6, 1.0)       # a few seconds: start-up, not a rate; not recorded
    assert len(json.loads(costs.rates_file().read_text())["runs"]) == 3


def test_dry_run_prints_the_cost_and_runs_nothing(cache, tmp_path, capsys):
    out = tmp_path / "o"
    assert main(["run", str(CASES / "quick-rotation"), "--out", str(out), "--dry-run"]) == 0
    line = capsys.readouterr().out
    assert "particle-steps" in line and not out.exists()
    assert main(["run", str(CASES / "quick-rotation"), "--dry-run", "--set", "solver.seed=-1"]) == 2


def test_a_grass_run_predicts_from_grass_runs_alone(cache):
    """Flexible grass steps its fibres many times per DEM step: an infill run's rate would
    promise a grass + infill run a fraction of its wall time (and a grass run's would slow an
    infill run's), so each kind predicts from its own."""
    from studsim.config import load_case
    grass = costs.workload(load_case(CASES / "grass-infill-rotation-fine")[0])
    infill = costs.workload(load_case(CASES / "infill-rotation-fine")[0])
    assert infill == costs.SPHERES and "flexible grass" in grass
    costs.record(10000, 1, 1e9, 100.0)            # 1e7 particle-steps/s, spheres alone
    assert costs.predict(10000, 1e4, 1, grass)["wall_s"] is None
    assert "flexible grass" in costs.predict(10000, 1e4, 1, grass)["basis"]
    costs.record(10000, 1, 1e8, 100.0, grass)     # 1e6 with the fibres
    assert costs.predict(10000, 1e4, 1, grass)["wall_s"] == pytest.approx(100.0)
    assert costs.predict(10000, 1e4, 1)["wall_s"] == pytest.approx(10.0)
    # rolling resistance runs the general pair law: its own kind too
    rolling = costs.workload(load_case(CASES / "infill-rotation-fine", ["materials.infill.rolling_friction=0.14"])[0])
    assert rolling == "spheres + general contact law" and costs.predict(10000, 1e4, 1, rolling)["wall_s"] is None
