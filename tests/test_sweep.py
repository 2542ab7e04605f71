"""Sweeps on dask.distributed: one row per run with the right parameters, stop and resume
without rerunning finished runs, a failing run recorded while the others complete."""
import csv
import json
import tomllib
from pathlib import Path

import pytest

from studsim.cli import main
from studsim.config import load_case
from studsim.errors import UserError
from studsim.studies.sweep import load_sweep, run_sweep

from .test_cases import CASES, SMOKE, STUDIES

METRIC_COLS = ("average_torque_Nmm", "maximum_torque_Nmm", "spheres", "steps", "packing_fraction")


def _write_sweep(folder: Path, shapes=("round", "square"), seeds=(1, 2)):
    folder.mkdir(parents=True, exist_ok=True)
    sets = ", ".join(json.dumps(s) for s in [*SMOKE, "record.field_interval_s=0", "solver.threads=1"])
    (folder / "sweep.toml").write_text(
        f'base = "{(CASES / "infill-rotation").as_posix()}"\nseeds = {list(seeds)}\nset = [{sets}]\n'
        f'analysis = "shapes"\n[grid]\n"studs.shape" = {json.dumps(list(shapes))}\n')
    return folder / "sweep.toml"


def _table(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def full_sweep(tmp_path_factory):
    f = _write_sweep(tmp_path_factory.mktemp("sweep_full"))
    r = run_sweep(f, workers=2, progress=False, log=lambda *a: None)
    return f, r


def test_tiny_sweep_one_row_per_run_with_its_parameters(full_sweep):
    f, r = full_sweep
    rows = _table(r["out"] / "sweep.csv")
    assert len(rows) == 4 and sorted(r["ran"]) == sorted(x["run_id"] for x in rows)
    assert {(x["studs.shape"], x["seed"]) for x in rows} == {(s, str(k)) for s in ("round", "square") for k in (1, 2)}
    for x in rows:
        assert x["status"] == "done" and x["shape"] == x["studs.shape"]
        cfg = tomllib.loads((r["out"] / "runs" / x["run_id"] / "config.resolved.toml").read_text())
        assert cfg["studs"]["shape"] == x["studs.shape"] and cfg["solver"]["seed"] == int(x["seed"])
        assert float(x["average_torque_Nmm"]) == json.loads(
            (r["out"] / "runs" / x["run_id"] / "summary.json").read_text())["average_torque_Nmm"]
    a = json.loads((r["out"] / "sweep.json").read_text())["analysis"]["shapes"]["all"]
    assert [t["shape"] for t in a["table"]] == ["round", "square"] and all(t["n"] == 2 for t in a["table"])
    assert a["table"][0]["average_vs_round_percent"] == 0.0
    assert (r["out"] / "shapes_all.png").exists()


def test_stop_and_resume_skips_finished_runs_same_table(full_sweep, tmp_path):
    f, full = full_sweep
    f2 = _write_sweep(tmp_path / "s")
    first = run_sweep(f2, workers=2, progress=False, limit=2, log=lambda *a: None)
    assert len(first["ran"]) == 2 and len(_table(first["out"] / "sweep.csv")) == 2
    # seed by seed: a sweep cut part-way holds whole seed sets (both shapes at seed 1)
    assert sorted(first["ran"]) == ["shape=round__seed1", "shape=square__seed1"]
    stamps = {rid: (first["out"] / "runs" / rid / "summary.json").stat().st_mtime_ns for rid in first["ran"]}
    second = run_sweep(f2, workers=2, progress=False, log=lambda *a: None)
    assert sorted(second["ran"]) == sorted(set(x["run_id"] for x in second["rows"]) - set(first["ran"]))
    for rid, t in stamps.items():  # not run again
        assert (second["out"] / "runs" / rid / "summary.json").stat().st_mtime_ns == t
    a, b = _table(full["out"] / "sweep.csv"), _table(second["out"] / "sweep.csv")
    assert [x["run_id"] for x in a] == [x["run_id"] for x in b]
    for x, y in zip(a, b):
        for c in METRIC_COLS:
            assert x[c] == y[c], (x["run_id"], c)


def test_killed_run_continues_from_its_checkpoint(full_sweep, tmp_path):
    """A run killed part-way (its .partial folder holds a checkpoint) is resumed by the
    next start of the sweep, and ends with the numbers of an uninterrupted run."""
    from studsim.config import load_case
    from .conftest import run_summary
    _, full = full_sweep
    f = _write_sweep(tmp_path / "s", shapes=("round",), seeds=(1,))
    run = load_sweep(f)["runs"][0]
    cfg, path = load_case(run["base"], run["sets"])
    out_dir = f.parent / "output" / "runs" / run["run_id"]
    assert run_summary(cfg, out_dir, force=True, progress=False, stop_after_steps=300) is None
    assert (out_dir.with_name(out_dir.name + ".partial") / "checkpoint.npz").exists()
    r = run_sweep(f, workers=1, progress=False, log=lambda *a: None)
    (row,) = _table(r["out"] / "sweep.csv")
    assert row["status"] == "done" and row["resumed"] == "True"
    ref = next(x for x in _table(full["out"] / "sweep.csv") if x["run_id"] == run["run_id"])
    for c in METRIC_COLS:
        assert row[c] == ref[c], c


def test_a_bad_grid_value_is_refused_before_any_run(tmp_path, capsys):
    f = _write_sweep(tmp_path / "s", shapes=("round", "oval"), seeds=(1, 2))
    assert main(["sweep", str(f), "--workers", "1", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "shape=oval__seed1" in err and "'oval'" in err and "studs.shape" in err
    assert "1 more run(s)" in err and not (tmp_path / "s" / "output").exists()


def test_failing_run_is_recorded_and_the_others_complete(tmp_path, capsys):
    """A run that fails while it runs (here: its bed settles below the level it is to be
    struck off at, found only after the settling) is a failed row; the others complete."""
    f = _write_sweep(tmp_path / "s", shapes=("round",), seeds=(1,))
    # a loose packing: the preflight's loosest settled top (0.40) is above 21 mm, the settled top is not
    text = f.read_text().replace('"solver.threads=1"', '"solver.threads=1", "bed.packing_fraction=0.3", '
                                 '"bed.fill_height_m=0.03"')
    f.write_text(text + '"bed.level_top_m" = [0.0, 0.021]\n')  # a second key of the [grid] table
    assert main(["sweep", str(f), "--workers", "1", "--quiet"]) == 4  # some runs failed
    rows = {x["bed.level_top_m"]: x for x in _table(tmp_path / "s" / "output" / "sweep.csv")}
    assert rows["0.0"]["status"] == "done" and rows["0.0"]["error"] == ""
    assert rows["0.021"]["status"] == "failed" and "bed.level_top_m" in rows["0.021"]["error"]
    assert "failed: shape=round__level_top_m=0.021__seed1" in capsys.readouterr().out


@pytest.mark.parametrize("text, match", [
    ('base = "x"\nseed = [1]\n', "unknown key 'seed'"),
    ('base = "nowhere"\n', "no case.toml"),
    (f'base = "{CASES.as_posix()}/infill-rotation"\nanalysis = "pie"\n', "'analysis' = 'pie'"),
    (f'base = "{CASES.as_posix()}/infill-rotation"\nrepeats = 0\n', "'repeats' = 0"),
    (f'base = "{CASES.as_posix()}/infill-rotation"\n[grid]\n"bed.radius_m" = 0.004\n', "grid.bed.radius_m"),
])
def test_bad_sweep_file_one_line_error(tmp_path, text, match):
    (tmp_path / "sweep.toml").write_text(text)
    with pytest.raises(UserError, match=match.replace("(", r"\(").replace(".", r"\.")):
        load_sweep(tmp_path / "sweep.toml")


@pytest.mark.parametrize("name", ["stud-shapes", "calibrate-density", "particle-size"])
def test_shipped_sweeps_parse(name):
    sw = load_sweep(STUDIES / name / "sweep.toml")
    n = {"stud-shapes": 6 * 3 * 10, "calibrate-density": 2 * 5, "particle-size": 4}[name]
    assert len(sw["runs"]) == n


@pytest.mark.parametrize("path", sorted(STUDIES.glob("*/sweep.toml")) + sorted(CASES.glob("*/sweep.toml")),
                         ids=lambda p: p.parent.name)
def test_every_shipped_sweep_parses(path):
    """Each sweep file under studies/ names keys that exist, with values its base case accepts."""
    sw = load_sweep(path)
    assert len(sw["runs"]) > 0


def _shape_runs(variant, kind, means, spread=0.05, seeds=3):
    """Synthetic run rows: each shape's seeds at mean x (1 - spread, 1, 1 + spread)."""
    key = "torque_Nmm" if kind == "rotation" else "force_N"
    rows = []
    for shape, m in means.items():
        for k in range(seeds):
            f = 1 + spread * (k - (seeds - 1) / 2)
            rows.append({"variant": variant, "kind": kind, "shape": shape, "seed": k + 1,
                         f"average_{key}": m * f, f"maximum_{key}": 2 * m * f})
    return rows


def test_thesis_checks_of_the_shape_study(tmp_path):
    """Each finding of the thesis is confirmed by seed means that say it, and refused by
    ones that do not; 'beyond 2 SE' needs separations above the seeds' noise."""
    from studsim.studies.shapes import shapes_analysis
    # the thesis's picture: round, hex lowest; square highest; cross 15 below square; bladed
    # +60 %, wedge +50 % force; round least force
    rot = {"round": 100, "hex": 104, "wedge": 110, "bladed": 112, "cross": 107, "square": 122}
    push = {"round": 50, "square": 60, "hex": 58, "wedge": 75, "cross": 62, "bladed": 80}
    rows = _shape_runs("rotation", "rotation", rot) + _shape_runs("push-two-stud", "push", push)
    res = shapes_analysis(rows, tmp_path)
    checks = {c["claim"]: c for c in res["thesis_checks"]}
    for claim in ("round and hex lowest in average torque", "square among the highest in average torque",
                  "cross about 15 N·mm below square in average torque", "average torque differs across shapes by about 22 %",
                  "bladed about 60 % more force than round (push-two-stud)",
                  "wedge about 50 % more force than round (push-two-stud)", "round least force (push-two-stud)"):
        assert checks[claim]["confirmed"], (claim, checks[claim])
    assert checks["round least force (push-two-stud)"]["significant"]
    assert (tmp_path / "shapes_thesis_checks.md").read_text().count("| yes |") >= 7
    # the opposite picture: square lowest, round the most force
    rot2 = dict(rot, square=90)
    push2 = dict(push, round=90)
    res2 = shapes_analysis(_shape_runs("rotation", "rotation", rot2, spread=0.5)
                           + _shape_runs("push-two-stud", "push", push2), tmp_path)
    c2 = {c["claim"]: c for c in res2["thesis_checks"]}
    assert not c2["round and hex lowest in average torque"]["confirmed"]
    assert not c2["square among the highest in average torque"]["confirmed"]
    assert not c2["cross about 15 N·mm below square in average torque"]["confirmed"]
    assert not c2["round least force (push-two-stud)"]["confirmed"]
    assert not c2["bladed about 60 % more force than round (push-two-stud)"]["confirmed"]


def test_shapes_are_also_compared_seed_by_seed(tmp_path):
    """Where every shape runs on the same seeds (the same beds), the difference to round is
    also paired: a bed effect shared by all shapes at a seed cancels from the paired standard
    error but not from Welch's."""
    from studsim.studies.shapes import shapes_analysis
    bed = {1: -30.0, 2: 0.0, 3: 30.0, 4: -10.0, 5: 10.0}   # what each seed's bed adds to every shape
    noise = {1: 0.5, 2: -0.5, 3: 0.0, 4: 0.3, 5: -0.3}
    rows = [{"variant": "rotation", "kind": "rotation", "shape": shape, "seed": k,
             "average_torque_Nmm": m + bed[k] + (noise[k] if shape == "square" else 0.0),
             "maximum_torque_Nmm": 2 * m + bed[k]}
            for shape, m in {"round": 100.0, "square": 110.0}.items() for k in bed]
    res = shapes_analysis(rows, tmp_path)
    c = res["rotation"]["vs_round"]["square"]["average"]
    assert c["paired_n"] == 5
    assert abs(c["paired_difference"] - 10.0) < 1e-9 and abs(c["difference"] - 10.0) < 1e-9
    assert c["paired_difference_se"] < 0.3 < 5.0 < c["difference_se"]
    assert "paired ± SE" in (tmp_path / "shapes_thesis_checks.md").read_text()


def test_unjammed_rotations_are_checked_apart(tmp_path):
    """Rotations that start with more than 200 N·mm on the studs (a lowering jam) are left
    out of the ``rotation-unjammed`` variant, on which the torque checks are made again: a
    jammed round seed hides the thesis's 'round and hex lowest' from the plain means only."""
    from studsim.studies.shapes import shapes_analysis
    rows = _shape_runs("rotation", "rotation", {"round": 100, "hex": 102, "square": 115, "wedge": 125}, spread=0.02,
                       seeds=5)
    for r in rows:
        r["start_torque_Nmm"] = 5.0
    jam = next(r for r in rows if r["shape"] == "round" and r["seed"] == 2)
    jam["start_torque_Nmm"], jam["average_torque_Nmm"] = -450.0, 300.0
    res = shapes_analysis(rows, tmp_path)
    rnd = next(t for t in res["rotation-unjammed"]["table"] if t["shape"] == "round")
    assert rnd["n"] == 4 and rnd["average_mean"] == pytest.approx(100.0, rel=0.02)
    checks = {c["claim"]: c for c in res["thesis_checks"]}
    assert not checks["round and hex lowest in average torque"]["confirmed"]
    assert checks["round and hex lowest in average torque (rotations starting below 200 N·mm)"]["confirmed"]
    md = (tmp_path / "shapes_thesis_checks.md").read_text()
    assert "rotation-unjammed: seeds" in md and (tmp_path / "shapes_rotation-unjammed.png").exists()
    # without a start torque on every rotation there is no such variant
    del rows[0]["start_torque_Nmm"]
    (tmp_path / "b").mkdir()
    assert "rotation-unjammed" not in shapes_analysis(rows, tmp_path / "b")


def test_shape_table_median_is_not_moved_by_one_jammed_run(tmp_path):
    """One seed in five that jams (5x the torque) moves the mean by 80 %, the median not at all;
    the checks file tabulates both."""
    from studsim.studies.shapes import shapes_analysis
    rows = _shape_runs("rotation", "rotation", {"round": 100, "square": 120}, spread=0.02, seeds=5)
    jam = next(r for r in rows if r["shape"] == "square" and r["seed"] == 5)
    jam["average_torque_Nmm"] *= 5
    res = shapes_analysis(rows, tmp_path)
    sq = next(t for t in res["rotation"]["table"] if t["shape"] == "square")
    assert sq["average_mean"] > 1.7 * 120
    assert sq["average_median"] == pytest.approx(120.0)
    assert sq["maximum_median"] == pytest.approx(240.0)
    md = (tmp_path / "shapes_thesis_checks.md").read_text()
    assert "| square | 5 | " in md and "| 120.0 |" in md


def test_a_sweep_reuses_the_same_runs_of_another(tmp_path):
    """``reuse``: a run of another sweep's archive with the same seed and resolved configuration
    (here: a value the base case already has, set explicitly, and other field frames) is taken
    as finished and copied into this sweep's archive; one with another value is not."""
    import shutil
    a = tmp_path / "cases"
    shutil.copytree(CASES / "infill-rotation", a / "infill-rotation")
    rho = load_case(a / "infill-rotation")[0]["materials"]["infill"]["density_kg_m3"]
    sets = ", ".join(json.dumps(s) for s in [*SMOKE, "record.field_interval_s=0", "solver.threads=1"])
    dst_sets = sets.replace("record.field_interval_s=0", "record.field_interval_s=0.5")  # output only: the same run
    for name, extra in (("src", ""), ("dst", f'reuse = ["../src"]\n[grid]\n"materials.infill.density_kg_m3" = [{rho}, {2 * rho}]\n')):
        (a / name).mkdir()
        (a / name / "sweep.toml").write_text(f'base = "../infill-rotation"\nseeds = [1]\n'
                                             f'set = [{sets if name == "src" else dst_sets}]\n'
                                             f'analysis = "table"\narchive = "results"\n{extra}')
    src = load_sweep(a / "src")["runs"][0]
    d = a / "src" / "results" / src["run_id"]
    d.mkdir(parents=True)
    (d / "summary.json").write_text(json.dumps({"kind": "rotation", "average_torque_Nmm": 12.5}))
    (d / "sweep_run.json").write_text(json.dumps({k: src[k] for k in ("run_id", "variant", "base", "base_rel",
                                                                          "params", "seed", "sets")}))
    res = run_sweep(a / "dst", progress=False, limit=0, log=lambda *x: None)
    same, other = load_sweep(a / "dst")["runs"]
    assert {r["run_id"]: r["status"] for r in res["rows"]} == {same["run_id"]: "done"}
    assert json.loads((a / "dst" / "results" / same["run_id"] / "summary.json").read_text())["average_torque_Nmm"] == 12.5
    assert "archived_from" in json.loads((a / "dst" / "results" / same["run_id"] / "sweep_run.json").read_text())
    assert not (a / "dst" / "results" / other["run_id"]).exists()


def test_listed_order_and_the_archive_resume_in_a_fresh_clone(tmp_path):
    """order = "listed" runs each variant's seeds before the next variant's; the archive
    keeps each finished run's summary, and a copy of the project without the outputs (a
    fresh clone elsewhere: other absolute paths) takes those runs as finished."""
    import shutil
    a = tmp_path / "a" / "cases"
    shutil.copytree(CASES / "infill-rotation", a / "infill-rotation")
    sets = ", ".join(json.dumps(s) for s in [*SMOKE, "record.field_interval_s=0", "solver.threads=1"])
    (a / "sw").mkdir()
    (a / "sw" / "sweep.toml").write_text(
        f'base = "../infill-rotation"\nseeds = [1, 2]\nset = [{sets}]\norder = "listed"\narchive = "results"\n'
        f'[grid]\n"studs.shape" = ["round", "square"]\n')
    first = run_sweep(a / "sw", workers=1, progress=False, limit=2, log=lambda *x: None)
    assert first["ran"] == ["shape=round__seed1", "shape=round__seed2"]
    for rid in first["ran"]:
        assert json.loads((a / "sw" / "results" / rid / "summary.json").read_text()) == \
            json.loads((first["out"] / "runs" / rid / "summary.json").read_text())
    # a truncated archive copy, with the run's own folder whole: the next start archives it again
    arch = a / "sw" / "results" / "shape=round__seed1" / "summary.json"
    whole = arch.read_text()
    arch.write_text(whole[:40])
    run_sweep(a / "sw", workers=1, progress=False, limit=0, log=lambda *x: None)
    assert arch.read_text() == whole
    b = tmp_path / "b" / "cases"  # the clone: the case files and the archive, no output folder
    shutil.copytree(a / "infill-rotation", b / "infill-rotation")
    (b / "sw").mkdir()
    shutil.copy(a / "sw" / "sweep.toml", b / "sw" / "sweep.toml")
    shutil.copytree(a / "sw" / "results", b / "sw" / "results")
    again = run_sweep(b / "sw", workers=1, progress=False, limit=0, log=lambda *x: None)
    assert again["ran"] == [] and not (b / "sw" / "output" / "runs" / "shape=round__seed1").exists()
    got = {r["run_id"]: r for r in again["rows"]}
    assert sorted(got) == sorted(first["ran"])
    for rid in first["ran"]:
        s = json.loads((a / "sw" / "results" / rid / "summary.json").read_text())
        assert got[rid]["status"] == "done" and got[rid]["average_torque_Nmm"] == s["average_torque_Nmm"]
    # an archived summary edited by hand is not the run's result: its SHA-256 in the marker
    # does not match, so it is run again, not reported
    edited = b / "sw" / "results" / "shape=round__seed2" / "summary.json"
    edited.write_text(edited.read_text().replace('"average_torque_Nmm": ', '"average_torque_Nmm": 1'))
    assert run_sweep(b / "sw", workers=1, progress=False, limit=0, log=lambda *x: None)["rows"][1:] == []
    edited.write_text((a / "sw" / "results" / "shape=round__seed2" / "summary.json").read_text())
    # another parameter set is another run: the archived summary is not taken for it
    (b / "sw" / "sweep.toml").write_text((b / "sw" / "sweep.toml").read_text().replace("seeds = [1, 2]",
                                                                                        "seeds = [3]"))
    assert run_sweep(b / "sw", workers=1, progress=False, limit=0, log=lambda *x: None)["rows"] == []


def test_bad_order_and_archive_keys(tmp_path):
    base = f'base = "{CASES.as_posix()}/infill-rotation"\n'
    (tmp_path / "sweep.toml").write_text(base + 'order = "random"\n')
    with pytest.raises(UserError, match="'order' = 'random'"):
        load_sweep(tmp_path)
    (tmp_path / "f").write_text("")
    (tmp_path / "sweep.toml").write_text(base + 'archive = "f"\n')
    with pytest.raises(UserError, match="not a folder"):
        load_sweep(tmp_path)


def test_a_sweep_owns_its_folder_and_holds_it_alone(tmp_path, capsys):
    """Into a user's folder that holds a sweep.csv: refused before anything is written, the file
    kept; a second sweep while one holds the folder: refused, naming the first (the folder's
    lock, as a run's); an empty folder becomes the sweep's (its marker)."""
    from studsim.io.rundir import RunLock
    from studsim.studies.sweep import SWEEP_MARKER
    f = _write_sweep(tmp_path / "s", shapes=("round",), seeds=(1,))
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "sweep.csv").write_text("my,table\n1,2\n")
    assert main(["sweep", str(f), "--out", str(mine), "--workers", "1", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "did not write" in err and "sweep.csv" in err
    assert (mine / "sweep.csv").read_text() == "my,table\n1,2\n" and sorted(p.name for p in mine.iterdir()) == ["sweep.csv"]
    out = tmp_path / "out"
    held = RunLock(out).acquire()  # a sweep in progress
    try:
        with pytest.raises(UserError, match="another run is writing there"):
            run_sweep(f, out=out, workers=1, progress=False, log=lambda *a: None, limit=0)
    finally:
        held.release()
    r = run_sweep(f, out=out, workers=1, progress=False, log=lambda *a: None, limit=0)
    assert r["ran"] == [] and (out / SWEEP_MARKER).is_file() and not (tmp_path / "out.lock").exists()


def test_a_users_folder_in_the_archive_is_left_alone(tmp_path, caplog):
    """A folder in the sweep's archive named like a run but not an archive copy (a summary.json
    of the user's, no sweep marker): the finished run is not archived over it (a warning says
    so) and it is not taken as the run's result; a damaged archive copy of the sweep's own is
    still replaced."""
    f = _write_sweep(tmp_path / "s", shapes=("round",), seeds=(1, 2))
    f.write_text(f.read_text().replace('analysis = "shapes"', 'analysis = "shapes"\narchive = "results"'))
    arch = tmp_path / "s" / "results"
    (arch / "shape=round__seed1").mkdir(parents=True)
    (arch / "shape=round__seed1" / "summary.json").write_text('{"mine": 1}')
    r = run_sweep(f, workers=1, progress=False, log=lambda *a: None)
    assert (arch / "shape=round__seed1" / "summary.json").read_text() == '{"mine": 1}'
    assert sorted(p.name for p in (arch / "shape=round__seed1").iterdir()) == ["summary.json"]
    assert "not an archive copy" in caplog.text and len(r["ran"]) == 2
    (arch / "shape=round__seed2" / "sweep_run.json").write_text('{"run_id": "shape=rou')  # truncated: its own
    run_sweep(f, workers=1, progress=False, log=lambda *a: None)
    assert json.loads((arch / "shape=round__seed2" / "sweep_run.json").read_text())["run_id"] == "shape=round__seed2"


def test_a_sweep_named_by_its_old_place_in_cases_says_where_it_is(capsys):
    assert main(["sweep", str(CASES / "stud-shapes"), "--workers", "1"]) == 2
    err = capsys.readouterr().err
    assert "moved from cases/ to studies/" in err and str(STUDIES / "stud-shapes") in err


def test_the_bar_shows_the_running_runs_own_progress(tmp_path, monkeypatch):
    # a run can take hours: the sweep's bar names each running run and how far it is (its progress file)
    from studsim.studies import sweep as sweep_mod
    said = []

    class Bar:
        def __init__(self, *a, **k):
            pass

        def status(self, text):
            said.append(text)

        def update(self, n):
            pass

        def close(self):
            pass

    read = []

    def progress_of(folder):  # what the run's progress file says (a smoke run is over before a tick sees it)
        read.append(Path(folder))
        return {"phase": "rotate", "steps_done": 300, "steps_total": 1000, "steps_per_s": 10.0}

    monkeypatch.setattr(sweep_mod, "Progress", Bar)
    monkeypatch.setattr(sweep_mod, "TICK_S", 0.05)
    monkeypatch.setattr(sweep_mod, "read_progress", progress_of)
    f = _write_sweep(tmp_path / "s", shapes=("round",), seeds=(1,))
    run_sweep(f, workers=1, progress=True, log=lambda *a: None)
    assert said[0] == "done 0, running 1 (shape=round__seed1 rotate 30 %, about 1 min left), failed 0"
    assert said[-1] == "done 1, running 0, failed 0"
    assert read and all(r.name == "shape=round__seed1.partial" for r in read)  # the run's staging folder


def test_the_next_run_is_one_whose_bed_no_running_run_is_building():
    from studsim.studies.sweep import next_run
    queue = [{"id": "square-s1", "bed": "s1"}, {"id": "hex-s1", "bed": "s1"}, {"id": "round-s2", "bed": "s2"},
             {"id": "repose", "bed": None}]
    key = lambda r: r["bed"]  # noqa: E731
    # round-s1 is building bed s1: the next core takes seed 2's first run, not a wait on s1
    assert next_run(queue, ["s1"], key, lambda k: False) == 2
    assert next_run(queue, ["s1"], key, lambda k: k == "s1") == 0  # s1 is in the cache now: the listed order
    assert next_run(queue, [], key, lambda k: False) == 0
    assert next_run(queue[:2], ["s1"], key, lambda k: False) == 0  # nothing else to run: wait on the bed
    assert next_run(queue, ["s1", "s2"], key, lambda k: False) == 3  # a run without a cached bed never waits
    assert next_run(queue, [None], key, lambda k: False) == 0


def test_a_dry_run_says_what_is_left_and_what_it_costs_writing_nothing(full_sweep, tmp_path, capsys):
    f, full = full_sweep
    assert main(["sweep", str(f), "--dry-run", "--workers", "2"]) == 0
    assert "4 runs, 4 finished, 0 to run" in capsys.readouterr().out
    fresh = _write_sweep(tmp_path / "s")
    assert main(["sweep", str(fresh), "--dry-run", "--workers", "2", "--threads-per-run", "1"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 5 and all("particle-steps" in line for line in out)
    assert out[0].startswith("shape=round__seed1: about ")  # (the leading spaces stripped above)
    assert "4 runs, 0 finished, 4 to run" in out[-1]
    # the runs' predictions add up to the total
    from studsim.studies.sweep import plan_sweep
    p = plan_sweep(fresh, workers=2, threads_per_run=1)
    assert p["particle_steps"] == pytest.approx(sum(q["particle_steps"] for _, q in p["todo"])) and p["workers"] == 2
    assert not (tmp_path / "s" / "output").exists()


def test_a_run_of_a_base_case_edited_since_runs_again(tmp_path, caplog):
    """A finished run's marker keeps its physics: after its base case changes a physical key
    the sweep runs it again (it is not that case's run any more) and says which key; a key
    added to the defaults since (absent from the record) and a changed description are not
    changes."""
    import shutil
    from studsim.studies import sweep as sweep_mod
    a = tmp_path / "cases"
    shutil.copytree(CASES / "infill-rotation", a / "infill-rotation")
    sets = ", ".join(json.dumps(s) for s in [*SMOKE, "record.field_interval_s=0", "solver.threads=1",
                                                 "protocol.rotation_deg=1"])
    (a / "sw").mkdir()
    (a / "sw" / "sweep.toml").write_text(f'base = "../infill-rotation"\nseeds = [1]\nset = [{sets}]\n'
                                         'archive = "results"\n')
    first = run_sweep(a / "sw", workers=1, progress=False, log=lambda *x: None)
    assert first["ran"] == ["seed1"]
    marker = a / "sw" / "results" / "seed1" / "sweep_run.json"
    rec = json.loads(marker.read_text())["physics"]
    assert rec["materials.infill.density_kg_m3"] == load_case(a / "infill-rotation")[0]["materials"]["infill"][
        "density_kg_m3"] and "solver.threads" not in rec
    # a key the record does not have (added to the defaults after the run) is not a change
    m = json.loads(marker.read_text())
    del m["physics"]["protocol.approach"]
    marker.write_text(json.dumps(m))
    (a / "sw" / "output" / "runs" / "seed1" / "sweep_run.json").write_text(json.dumps(m))
    case = a / "infill-rotation" / "case.toml"
    case.write_text(case.read_text().replace('description = "', 'description = "Edited. ', 1))
    assert run_sweep(a / "sw", workers=1, progress=False, limit=0, log=lambda *x: None)["rows"][0]["status"] == "done"
    # the density changed in the case: the run is another configuration's, both copies of it
    case.write_text(case.read_text() + "\n[materials.infill]\ndensity_kg_m3 = 99999.0\n")
    run_sets = json.loads(marker.read_text())["sets"]
    assert sweep_mod.physics_changes(rec, load_case(case, run_sets)[0]) == ["materials.infill.density_kg_m3"]
    with caplog.at_level("WARNING"):
        again = run_sweep(a / "sw", workers=1, progress=False, limit=0, log=lambda *x: None)
    assert again["rows"] == [] and "materials.infill.density_kg_m3" in caplog.text
