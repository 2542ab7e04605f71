"""The benchmarks that time a case's run from a checkpoint (benchmarks/case_state.py, used by
bench_dem.py --scene case and bench_grass.py) still make, load and resume their states: they
live outside the package and would otherwise break unseen when a run's checkpoint or output
folder changes."""
import sys
from pathlib import Path

import numpy as np

from .test_cases import CASES, SMOKE
from .test_grass_cases import GRASS_SMOKE

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import bench_dem  # noqa: E402
import bench_grass  # noqa: E402
from case_state import load_scene, make_state  # noqa: E402


def test_a_case_state_loads_as_the_scene_its_run_left_and_times(tmp_path):
    state = make_state(str(CASES / "quick-rotation"), [*SMOKE, "solver.threads=1"], 300, tmp_path / "s.npz")
    assert state.is_file() and state.with_suffix(".toml").is_file()
    sc = load_scene(state)
    ck = np.load(state, allow_pickle=True)
    assert sc.step_count == int(ck["scene.step_count"]) and sc.n_spheres == len(ck["scene.pos"])
    assert sc.fibres is None and "studs" in sc.wall_names
    assert np.abs(sc.wall_v).max() > 0.0  # the studs still move as the run left them
    m = bench_dem.measure(sc, 40)
    assert m["spheres"] == sc.n_spheres and m["particle_steps_per_s"] > 0
    assert set(m["phase_ms"]) >= {"contacts + wall vertices", "wall contacts + integration"}


def test_a_grass_state_resumes_as_a_run_and_splits_its_step(tmp_path):
    import studsim
    state = tmp_path / "g.npz"
    sets = [*GRASS_SMOKE, "record.field_interval_s=0"]
    out = bench_grass.state_run(tmp_path / "a", state, sets, 200, CASES / "grass-only-rotation")
    # the copied checkpoint is a run's staging folder (its marker): a resume takes it
    studsim.run(str(out.parent / "run.partial" / "config.resolved.toml"), out=out, resume=True, progress=False,
                stop_after_steps=20)
    ph = bench_grass.phase_times(state, steps=20)
    assert ph["substeps"] >= 1 and ph["ms_per_step"] > 0 and ph["phase_ms"]["fibre sub-steps"] > 0
