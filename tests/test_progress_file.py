"""A run keeps its progress in its staging folder (a sweep shows it for the runs it waits
on), and the finished run's folder does not keep it."""
import json
import time

from studsim.cli import main
from studsim.io.progress import PROGRESS_FILE, ProgressFile, describe_progress, read_progress

from .test_cases import CASES, SMOKE


def test_the_file_holds_the_phase_the_steps_and_the_rate_and_is_rate_limited(tmp_path):
    pf = ProgressFile(tmp_path, every_s=3600.0)
    pf.update("lower", 0, 1000)
    assert read_progress(tmp_path) == {"phase": "lower", "steps_done": 0, "steps_total": 1000, "steps_per_s": None}
    pf.update("lower", 500, 1000)  # within every_s: not written
    assert read_progress(tmp_path)["steps_done"] == 0
    time.sleep(0.01)
    pf.update("lower", 500, 1000, force=True)
    p = read_progress(tmp_path)
    assert p["steps_done"] == 500 and p["steps_per_s"] > 0
    assert describe_progress(p).startswith("lower 50 %, about ")
    assert describe_progress({"phase": "settle", "steps_done": 10, "steps_total": 40, "steps_per_s": 5.0}) == \
        "settle 25 %"
    assert describe_progress({"phase": "rotate", "steps_done": 0, "steps_total": 8000, "steps_per_s": 1.0}) == \
        "rotate 0 %, about 2.2 h left"
    assert describe_progress(None) == "starting"
    pf.remove()
    assert read_progress(tmp_path) is None
    (tmp_path / PROGRESS_FILE).write_text("{not json")
    assert read_progress(tmp_path) is None  # a half-written file is no progress, not an error


def test_a_running_run_shows_its_progress_and_the_finished_one_drops_it(tmp_path):
    import studsim
    out = tmp_path / "r"
    sets = [*SMOKE, "solver.threads=1", "record.field_interval_s=0"]
    studsim.run(str(CASES / "quick-rotation"), sets, out=out, progress=False, stop_after_steps=50)
    p = read_progress(tmp_path / "r.partial")
    assert p["phase"] == "lower" and p["steps_done"] == 50 and p["steps_total"] > 50
    assert main(["run", str(CASES / "quick-rotation"), "--out", str(out), "--resume", "--quiet",
                 *[x for s in sets for x in ("--set", s)]]) == 0
    assert not (out / PROGRESS_FILE).exists() and (out / "summary.json").is_file()
    assert PROGRESS_FILE not in json.loads((out / ".studsim-run.json").read_text())["files"]
