"""Reliability: a run never deletes what it did not write, one writer per output folder, a
publish that a kill at any step cannot strand, damaged checkpoints and bad packings refused,
bad values stopped before any work with one line naming the key.

Each test is one of the probes of a careless or hostile user; the run-level ones use the
smoke configuration of ``test_cases`` (a few seconds each)."""
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dem.packing import save_packing
from studsim.cli import main
from studsim.io.rundir import MARKER, RunLock, aside_of, recover, staging_of


def asides(out: Path) -> list:
    """The hidden folders a publish moves an earlier run to (aside_of)."""
    return sorted(out.parent.glob(f".{out.name}.studsim-aside-*"))

ROOT = Path(__file__).resolve().parents[1]
CASE = ROOT / "cases" / "infill-rotation"
SMOKE = ["bed.box_inside_m=0.1", "protocol.start=\"bed-top\"", "studs.ring_radius_m=0.015", "bed.fill_height_m=0.02",
         "solver.settle_steps_min=200", "solver.settle_steps_max=300", "protocol.lower_depth_m=0.006",
         "protocol.lower_speed_m_s=0.05", "protocol.rotation_deg=4", "protocol.rotation_rate_deg_s=50",
         "record.plots=false", "record.field_interval_s=0"]


def sets(*extra):
    out = []
    for s in [*SMOKE, *extra]:
        out += ["--set", s]
    return out


def cli(capsys, *args):
    """(exit code, stderr) of ``studsim ARGS``, in this process."""
    rc = main([str(a) for a in args])
    return rc, capsys.readouterr().err.strip()


def run_cli(capsys, out, *extra, case=CASE, flags=()):
    return cli(capsys, "run", case, "--out", out, "--quiet", *flags, *sets(*extra))


def one_line(err: str) -> str:
    assert err.count("\n") == 0 and "Traceback" not in err, err
    return err


# ----------------------------------------------------------------------- 1. data loss
def test_out_holding_foreign_files_is_refused_and_kept(tmp_path, capsys):
    d = tmp_path / "d"
    (d / "sub").mkdir(parents=True)
    (d / "notes.txt").write_text("x")
    for flags in ((), ("--force",)):
        rc, err = run_cli(capsys, d, flags=flags)
        assert rc == 2 and "holds files that studsim did not write (notes.txt, sub/)" in one_line(err)
    assert (d / "notes.txt").read_text() == "x" and (d / "sub").is_dir()
    assert not staging_of(d).exists() and not (tmp_path / "d.lock").exists()


def test_out_equal_to_the_case_folder_or_a_file_is_refused(tmp_path, capsys):
    case = tmp_path / "case"
    case.mkdir()
    (case / "case.toml").write_text((CASE / "case.toml").read_text())
    rc, err = run_cli(capsys, case, case=case, flags=("--force",))
    assert rc == 2 and "case.toml" in one_line(err)
    assert (case / "case.toml").is_file()
    f = tmp_path / "afile"
    f.write_text("keep")
    rc, err = run_cli(capsys, f)
    assert rc == 2 and "is a file, not a folder" in one_line(err) and f.read_text() == "keep"
    rc, err = run_cli(capsys, f / "below")
    assert rc == 2 and "is a file, not a folder" in one_line(err)
    rc, err = run_cli(capsys, ".")
    assert rc == 2 and "is the folder you are in" in one_line(err)


def test_force_replaces_a_run_folder_and_an_older_versions_run_folder(tmp_path, capsys):
    out = tmp_path / "r"
    assert run_cli(capsys, out)[0] == 0
    m = json.loads((out / MARKER).read_text())
    assert m["tool"] == "studsim" and m["state"] == "finished"
    rc, err = run_cli(capsys, out)
    assert rc == 2 and "earlier run" in one_line(err)
    (out / MARKER).unlink()  # a run folder written before the marker existed
    assert run_cli(capsys, out, flags=("--force",))[0] == 0
    assert (out / MARKER).is_file() and not asides(out) and not staging_of(out).exists()


# ----------------------------------------------------------------------- 2. two runs, one folder
def test_a_second_writer_is_refused(tmp_path, capsys):
    out = tmp_path / "r"
    lock = RunLock(out.resolve()).acquire()  # a run in progress (flock: per open file, so in-process too)
    try:
        rc, err = run_cli(capsys, out)
        assert rc == 2 and f"another run is writing there (PID {os.getpid()}" in one_line(err)
        assert not out.exists() and not staging_of(out).exists()
    finally:
        lock.release()
    # a lock file left by a killed run is not held: the next run takes it
    (tmp_path / "r.lock").write_text(json.dumps({"pid": 999999, "host": "elsewhere", "since": "then"}))
    assert run_cli(capsys, out)[0] == 0 and not (tmp_path / "r.lock").exists()


def test_two_processes_one_folder(tmp_path):
    """Started together into one folder with different seeds: one runs, the other is refused
    before writing, and the published folder is wholly the winner's."""
    out = tmp_path / "r"
    procs = [subprocess.Popen([sys.executable, "-m", "studsim", "run", str(CASE), "--out", str(out), "--quiet",
                               *sets(f"solver.seed={seed}")], cwd=ROOT, stderr=subprocess.PIPE, text=True)
             for seed in (1, 2)]
    res = [(p.wait(timeout=300), p.stderr.read()) for p in procs]
    assert sorted(rc for rc, _ in res) == [0, 2], res
    winner = 1 + [rc for rc, _ in res].index(0)
    loser_err = res[2 - winner][1]
    assert "another run is writing there" in loser_err or "earlier run" in loser_err
    assert f"seed = {winner}" in (out / "config.resolved.toml").read_text()
    assert json.loads((out / MARKER).read_text())["pid"] == procs[winner - 1].pid
    assert not staging_of(out).exists()


def test_an_empty_out_folder_is_used_and_nothing_is_left_beside_it(tmp_path, capsys):
    out = tmp_path / "r"
    out.mkdir()
    assert run_cli(capsys, out)[0] == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r"]


# ----------------------------------------------------------------------- 3. misspelled sections
def _tree(folder: Path) -> dict:
    """Every file under ``folder`` with its bytes (what a test checks was left alone)."""
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_a_users_backup_beside_the_output_is_never_touched(tmp_path, capsys):
    """A copy of a run beside it (``cp -r r r.old``, with the user's notes), and a run moved
    away (``mv r r.old``): neither a refused run, nor ``--force``, nor a run into the empty
    place deletes, moves or changes them."""
    import shutil
    out = tmp_path / "r"
    assert run_cli(capsys, out)[0] == 0
    backup = tmp_path / "r.old"
    shutil.copytree(out, backup)
    (backup / "notes.txt").write_text("n\n")
    before = _tree(backup)
    rc, err = run_cli(capsys, out)
    assert rc == 2 and "earlier run" in one_line(err) and _tree(backup) == before
    assert run_cli(capsys, out, "solver.seed=2", flags=("--force",))[0] == 0
    assert _tree(backup) == before and "seed = 2" in (out / "config.resolved.toml").read_text()
    shutil.rmtree(backup)
    out.rename(backup)  # mv r r.old
    before = _tree(backup)
    assert run_cli(capsys, out, "solver.seed=3")[0] == 0
    assert _tree(backup) == before and "seed = 3" in (out / "config.resolved.toml").read_text()
    assert run_cli(capsys, out, "solver.seed=4", flags=("--force",))[0] == 0
    assert _tree(backup) == before and not asides(out)


def test_a_folder_with_the_asides_name_is_kept_and_said(tmp_path, capsys):
    """A folder named as the publish would name the earlier run's move aside (a user's copy of
    the run under that hidden name, or any folder there): ``--force`` refuses with one line
    naming it, before any work, and neither it nor the run is changed."""
    import shutil
    out = tmp_path / "r"
    assert run_cli(capsys, out)[0] == 0
    rid = json.loads((out / ".studsim-run.json").read_text())["run_id"]
    twin = tmp_path / f".r.studsim-aside-{rid}"
    shutil.copytree(out, twin)
    before, run_before = _tree(twin), _tree(out)
    rc, err = run_cli(capsys, out, "solver.seed=2", flags=("--force",))
    assert rc == 2 and str(twin) in one_line(err) and "move or remove it" in err
    assert _tree(twin) == before and _tree(out) == run_before and not (tmp_path / "r.partial").exists()


def test_resume_into_a_finished_run_of_another_config_is_refused(tmp_path, capsys):
    """``--resume`` into a finished run reports that run; asked with another configuration it
    refuses in one line (the finished figures are not the answer to the config asked)."""
    out = tmp_path / "r"
    assert run_cli(capsys, out)[0] == 0
    before = _tree(out)
    assert run_cli(capsys, out, flags=("--resume",))[0] == 0
    rc, err = run_cli(capsys, out, "solver.seed=2", flags=("--resume",))
    assert rc == 2 and "another configuration" in one_line(err) and _tree(out) == before


def test_a_users_lock_file_or_link_is_never_written(tmp_path, capsys):
    victim = tmp_path / "victim.txt"
    victim.write_text("mine\n")
    (tmp_path / "r2.lock").symlink_to(victim)
    rc, err = run_cli(capsys, tmp_path / "r2")
    assert rc == 2 and "symbolic link" in one_line(err)
    assert victim.read_text() == "mine\n" and (tmp_path / "r2.lock").is_symlink()
    (tmp_path / "r3.lock").write_text("my lab notes\n")
    rc, err = run_cli(capsys, tmp_path / "r3")
    assert rc == 2 and "not a studsim lock" in one_line(err)
    assert (tmp_path / "r3.lock").read_text() == "my lab notes\n" and not (tmp_path / "r3").exists()


def test_folders_that_only_look_like_runs_are_kept(tmp_path, capsys):
    """A user's ``r5.partial`` with a config and a CSV; a folder with a summary and a config and
    the user's own files; a real run folder with the user's notes added: refused (naming what
    is there), kept byte for byte, with and without --force."""
    part = tmp_path / "r5.partial"
    part.mkdir()
    (part / "config.resolved.toml").write_text("x = 1\n")
    (part / "measurements.csv").write_text("a,b\n1,2\n")
    before = _tree(part)
    for flags in ((), ("--force",)):
        rc, err = run_cli(capsys, tmp_path / "r5", flags=flags)
        assert rc == 2 and "did not write" in one_line(err) and _tree(part) == before
    look = tmp_path / "r6"
    (look / "fields").mkdir(parents=True)
    for name in ("summary.json", "config.resolved.toml", "my_analysis.csv", "fields/chapter3.docx"):
        (look / name).write_text("{}")
    before = _tree(look)
    rc, err = run_cli(capsys, look, flags=("--force",))
    assert rc == 2 and "did not write" in one_line(err) and _tree(look) == before
    run = tmp_path / "r7"
    assert run_cli(capsys, run)[0] == 0
    (run / "notes.txt").write_text("n\n")
    (run / "figs").mkdir()
    (run / "figs" / "a.png").write_bytes(b"png")
    before = _tree(run)
    rc, err = run_cli(capsys, run, flags=("--force",))
    assert rc == 2 and "figs/a.png" in one_line(err) and "notes.txt" in err and _tree(run) == before


def test_out_the_root_or_the_folder_one_is_in_is_refused(tmp_path, capsys, monkeypatch):
    """``--out /`` and ``--out .`` (or ``..``) in an empty folder: one line, exit 2, and the
    shell's folder is the same folder afterwards (a publish would have replaced it)."""
    here = tmp_path / "empty"
    here.mkdir()
    monkeypatch.chdir(here)
    ino = here.stat().st_ino
    for out in ("/", ".", ".."):
        rc, err = run_cli(capsys, out)
        assert rc == 2 and one_line(err) and ("--out" in err), (out, err)
    assert here.stat().st_ino == ino and list(here.iterdir()) == [] and sorted(p.name for p in tmp_path.iterdir()) == ["empty"]


@pytest.mark.parametrize("args, message", [
    (("--seeds", ""), "expected seeds such as"),
    (("--seeds", "1-100000000"), "more than 10000 seeds"),
    (("--seeds", "1,4294967297"), "above 4294967295"),
    (("--set", "solver.settle_steps_min=5000", "--set", "solver.settle_steps_max=300"), "above solver.settle_steps_max"),
    (("--set", "record.field_interval_s=1e-9"), "field frames"),
    (("--set", "bed.box_wall_height_m=100"), "must lie in [0, 2]"),
    (("--set", 'bed.radius_m="0.1"'), "got a string (write numbers without quotes)"),
    (("--set", 'solver.seed="3"'), "expected an integer, got a string"),
])
def test_runaway_inputs_are_refused_before_any_work(tmp_path, capsys, args, message):
    rc, err = cli(capsys, "run", CASE, "--out", tmp_path / "o", "--quiet", *sets(), *args)
    assert rc == 2 and message in one_line(err), err
    assert not (tmp_path / "o").exists() and not staging_of(tmp_path / "o").exists()


def test_misspelled_material_section_is_refused(tmp_path, capsys):
    rc, err = run_cli(capsys, tmp_path / "o", "materials.infil.density_kg_m3=15220")
    assert rc == 2 and "unknown key 'materials.infil.density_kg_m3'" in one_line(err)
    assert "did you mean 'materials.infill.density_kg_m3'" in err
    case = tmp_path / "c.toml"
    case.write_text("[materials.rubber]\ndensity_kg_m3 = 1522.0\n")
    rc, err = cli(capsys, "run", case, "--out", tmp_path / "o", "--quiet")
    assert rc == 2 and "unknown key 'materials.rubber.density_kg_m3'" in one_line(err)
    case.write_text("[materials.infil]\n")  # a section with no keys is a name to check too
    rc, err = cli(capsys, "run", case, "--out", tmp_path / "o", "--quiet")
    assert rc == 2 and "unknown section 'materials.infil' (did you mean 'materials.infill'?)" in one_line(err)


# ----------------------------------------------------------------------- 4. damaged checkpoints
def _killed_run(tmp_path, capsys, *extra):
    from studsim import run
    out = tmp_path / "k"
    assert run(CASE, SMOKE + ["solver.chunk_steps=200", *extra], out, progress=False, stop_after_steps=600) is None
    ckpt = staging_of(out) / "checkpoint.npz"
    assert ckpt.is_file()
    return out, ckpt


@pytest.mark.parametrize("damage", ["truncated", "empty", "flipped"])
def test_damaged_checkpoint_is_one_line_and_force_starts_again(tmp_path, capsys, damage):
    out, ckpt = _killed_run(tmp_path, capsys)
    b = ckpt.read_bytes()
    if damage == "truncated":
        b = b[: len(b) // 2]
    elif damage == "empty":
        b = b""
    else:  # one bit in the middle of the file: zip's CRC or the checksum catches it
        k = len(b) // 2
        b = b[:k] + bytes([b[k] ^ 0x10]) + b[k + 1:]
    ckpt.write_bytes(b)
    rc, err = run_cli(capsys, out, "solver.chunk_steps=200", flags=("--resume",))
    assert rc == 2 and f"checkpoint {ckpt} is damaged" in one_line(err)
    assert "start again with --force or delete it" in err
    assert run_cli(capsys, out, "solver.chunk_steps=200", flags=("--force",))[0] == 0


def test_checksum_catches_a_changed_array(tmp_path, capsys):
    """A checkpoint rewritten whole (valid zip, valid CRCs) with one value changed."""
    out, ckpt = _killed_run(tmp_path, capsys)
    d = dict(np.load(ckpt))
    d["scene.pos"] = d["scene.pos"] + 1e-9
    np.savez(ckpt, **d)
    rc, err = run_cli(capsys, out, "solver.chunk_steps=200", flags=("--resume",))
    assert rc == 2 and "checksum does not match" in one_line(err)


def test_sweep_restarts_a_run_with_a_damaged_checkpoint(tmp_path, capsys):
    from studsim.studies.sweep import run_one
    out, ckpt = _killed_run(tmp_path, capsys, "solver.threads=1")
    ckpt.write_bytes(ckpt.read_bytes()[:100])
    run = {"run_id": "r", "variant": "v", "base": str(CASE), "params": {}, "seed": 1,
           "sets": SMOKE + ["solver.chunk_steps=200", "solver.threads=1"]}
    row = run_one(run, str(out), threads=1)
    assert row["status"] == "done", row
    assert "is damaged" in row["restarted"] and row["resumed"] is False


# ----------------------------------------------------------------------- 5. the publish window
def _fake_run(folder: Path, label: str, state: str, run_id: str):
    folder.mkdir()
    (folder / "summary.json").write_text(json.dumps({"label": label}))
    (folder / MARKER).write_text(json.dumps({"tool": "studsim", "state": state, "run_id": run_id}))


@pytest.mark.parametrize("point", ["publish:marked", "publish:aside", "publish:in"])
def test_publish_killed_at_each_step_is_completed_by_the_next_call(tmp_path, point):
    out = tmp_path / "r"
    _fake_run(out, "earlier", "finished", "a" * 32)
    _fake_run(staging_of(out), "new", "running", "b" * 32)
    code = ("import sys; from pathlib import Path; from studsim.io.rundir import publish; "
            "publish(Path(sys.argv[1]), Path(sys.argv[2]))")
    p = subprocess.run([sys.executable, "-c", code, str(staging_of(out)), str(out)], cwd=ROOT,
                       env={**os.environ, "STUDSIM_CRASH_AT": point})
    assert p.returncode == -signal.SIGKILL  # killed at that point
    labels = {f.name: json.loads((f / "summary.json").read_text())["label"]
              for f in (out, staging_of(out), *asides(out)) if (f / "summary.json").is_file()}
    assert "new" in labels.values() and ("earlier" in labels.values() or point == "publish:in")
    recover(out)
    assert json.loads((out / "summary.json").read_text())["label"] == "new"
    assert not staging_of(out).exists() and not asides(out)


def test_publish_rolls_back_when_only_the_aside_copy_is_left(tmp_path):
    out = tmp_path / "r"
    _fake_run(aside_of(out, "c" * 32), "earlier", "finished", "c" * 32)
    assert "restored" in recover(out)
    assert json.loads((out / "summary.json").read_text())["label"] == "earlier"


def test_a_real_run_killed_in_its_publish(tmp_path, capsys):
    """Killed between moving the earlier run aside and moving the new one in: ``--resume``
    finishes the publish, and a plain rerun afterwards refuses to replace it."""
    out = tmp_path / "r"
    assert run_cli(capsys, out)[0] == 0
    cmd = [sys.executable, "-m", "studsim", "run", str(CASE), "--out", str(out), "--quiet", "--force",
           *sets("solver.seed=2")]
    p = subprocess.run(cmd, cwd=ROOT, env={**os.environ, "STUDSIM_CRASH_AT": "publish:aside"})
    assert p.returncode == -signal.SIGKILL and not out.exists() and len(asides(out)) == 1
    rc, err = run_cli(capsys, out, "solver.seed=2", flags=("--resume",))
    assert rc == 0, err
    assert "seed = 2" in (out / "config.resolved.toml").read_text()
    assert not asides(out) and not staging_of(out).exists()
    rc, err = run_cli(capsys, out, "solver.seed=2")
    assert rc == 2 and "earlier run" in err


# ----------------------------------------------------------------------- 6. packing files
def _packing_case(tmp_path, pos, r, header=None):
    f = tmp_path / "pack.csv"
    save_packing(f, pos, r)
    if header is not None:
        lines = f.read_text().splitlines()
        f.write_text("\n".join([header, *lines[1:]]) + "\n")
    case = tmp_path / "case.toml"
    case.write_text('[bed]\npacking = "file"\npacking_file = "pack.csv"\nbox_inside_m = 0.1\nfill_height_m = 0.02\n'
                    '[protocol]\nstart = "bed-top"\nlower_depth_m = 0.001\n[studs]\nring_radius_m = 0.015\n')
    return case


def _grid(n=4, r=0.004):
    g = (np.arange(n) - (n - 1) / 2) * 2.2 * r
    x, y = np.meshgrid(g, g)
    return np.column_stack([x.ravel(), y.ravel(), np.full(x.size, r)]), np.full(x.size, r)


@pytest.mark.parametrize("defect, message", [
    ("overlap", "spheres 1 and 2 overlap by"),
    ("duplicate", "spheres 1 and 2 are the same sphere"),
    ("above", "reaches above the box walls"),
    ("outside", "does not lie inside the box"),
    ("header", "the header must name the columns"),
    ("nan", "every value must be finite"),
])
def test_bad_packing_files_are_refused(tmp_path, capsys, defect, message):
    pos, r = _grid()
    header = None
    if defect == "overlap":
        pos[1] = pos[0] + [0.004, 0, 0]
    elif defect == "duplicate":
        pos[1] = pos[0]
    elif defect == "above":
        pos[3, 2] = 0.049
    elif defect == "outside":
        pos[3, 0] = 0.2
    elif defect == "header":
        header = "z_m,y_m,x_m"
    else:
        pos[2, 1] = np.nan
    case = _packing_case(tmp_path, pos, r, header)
    rc, err = cli(capsys, "run", case, "--out", tmp_path / "o", "--quiet")
    assert rc == 2 and message in one_line(err) and "bed.packing_file" in err


def test_packing_columns_are_read_by_name(tmp_path):
    from studsim.config import load_case
    pos, r = _grid()
    pos[0] = [0.03, 0.035, 0.005]
    case = _packing_case(tmp_path, pos, r)
    lines = (tmp_path / "pack.csv").read_text().splitlines()
    swapped = ["radius_m,z_m,y_m,x_m"] + [",".join(reversed(ln.split(","))) for ln in lines[1:]]
    (tmp_path / "pack.csv").write_text("\n".join(swapped) + "\n")
    from dem.packing import load_packing
    cfg, _ = load_case(case)
    p, rr = load_packing(cfg["bed"]["packing_file"])
    assert np.allclose(p[0], [0.03, 0.035, 0.005]) and np.allclose(rr, r)


# ----------------------------------------------------------------------- 7. values stopped before any work
def _threads_over():
    from numba import config
    return int(config.NUMBA_NUM_THREADS) + 1


PROBES = [
    ("protocol.filter_order", "record.filter_order=60", "must lie in"),
    ("protocol.rotation_deg", "protocol.rotation_deg=1e-9", "it needs at least"),
    ("protocol.rotation_rate_deg_s", "protocol.rotation_rate_deg_s=1e300", "must lie in"),
    ("bed.box_inside_m", "bed.box_inside_m=1e300", "solver.max_memory_GiB"),
    ("bed.radius_m", "bed.radius_m=1e-5", "solver.max_memory_GiB"),
    ("solver.threads", f"solver.threads={_threads_over()}", "at most"),
    ("solver.seed", "solver.seed=-1", ">= 0"),
    ("studs.facets", "studs.facets=1", "at least 3 sides"),
    ("studs.facets", "studs.facets=2", "at least 3 sides"),
    ("studs.facets", "studs.facets=100000", "must lie in"),  # was an out-of-memory crash after the settling
    ("materials.infill.restitution", "materials.infill.restitution=0", "must lie in"),
    ("materials.infill.young_Pa", "materials.infill.young_Pa=1e300", "must lie in"),
    ("materials.infill.poisson", "materials.infill.poisson=1e300", "must lie in"),
    ("materials.infill.density_kg_m3", "materials.infill.density_kg_m3=1e-300", "must lie in"),
    ("protocol.rotation_deg", "protocol.rotation_deg=1e300", "solver.max_total_steps"),
    ("solver.settle_steps_max", "solver.settle_steps_max=1e300", "solver.max_total_steps"),
    ("time_step_factor", "solver.time_step_factor=1e-12", "solver.max_total_steps"),
    ("protocol.lower_speed_m_s", "protocol.lower_speed_m_s=1e-300", "solver.max_total_steps"),
    ("record.sample_rate_hz", "record.sample_rate_hz=1e-6", "rows in timeseries.csv"),
    ("bed.box_wall_height_m", "bed.box_wall_height_m=0.001", "must reach"),
    ("time_step_factor", "solver.time_step_factor=0.9", "infill-infill contact needs dt"),
]


@pytest.mark.parametrize("key, setting, message", PROBES, ids=[p[1] for p in PROBES])
def test_bad_values_are_refused_before_any_work(tmp_path, capsys, monkeypatch, key, setting, message):
    import studsim.scene_build
    monkeypatch.setattr(studsim.scene_build, "base_scene", lambda *a: pytest.fail("work started"))
    rc, err = run_cli(capsys, tmp_path / "o", setting)
    assert rc == 2, err
    one_line(err)
    assert key.split(".")[-1] in err and message in err, err
    assert not (tmp_path / "o").exists() and not staging_of(tmp_path / "o").exists()


def test_stud_deeper_than_the_bed_can_settle_is_refused_before_settling(tmp_path, capsys, monkeypatch):
    import studsim.scene_build
    monkeypatch.setattr(studsim.scene_build, "settle", lambda *a, **k: pytest.fail("settling started"))
    rc, err = run_cli(capsys, tmp_path / "o", "bed.packing=\"grow\"", "bed.packing_fraction=0.1",
                      "protocol.lower_depth_m=0.015")
    assert rc == 2 and "settle to a top of at most" in one_line(err) and "lower_depth_m" in err


def test_case_files_that_do_not_read(tmp_path, capsys):
    d = tmp_path / "c"
    (d / "case.toml").mkdir(parents=True)
    rc, err = cli(capsys, "run", d, "--out", tmp_path / "o", "--quiet")
    assert rc == 2 and "is not a file" in one_line(err)
    f = tmp_path / "latin1.toml"
    f.write_bytes('description = "r\xe9sum\xe9"\n'.encode("latin-1"))
    rc, err = cli(capsys, "run", f, "--out", tmp_path / "o", "--quiet")
    assert rc == 2 and "not UTF-8" in one_line(err)


# ----------------------------------------------------------------------- OS errors
def test_a_full_disk_is_one_line_and_leaves_no_temporary_files(tmp_path):
    """RLIMIT_FSIZE stands in for a full disk (writes past it fail with EFBIG)."""
    import resource
    out = tmp_path / "r"

    def limit():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, 20_000))

    cmd = [sys.executable, "-m", "studsim", "run", str(CASE), "--out", str(out), "--quiet",
           *sets("record.sample_rate_hz=20000")]
    # (no bed cache: its own write would fail too, with a warning line of its own)
    p = subprocess.run(cmd, cwd=ROOT, preexec_fn=limit, capture_output=True, text=True,
                       env={**os.environ, "STUDSIM_BED_CACHE": "0"})
    assert p.returncode == 3, p.stderr
    err = p.stderr.strip().splitlines()
    assert len(err) == 1 and "File too large" in err[0], p.stderr
    assert str(staging_of(out)) in err[0]  # the message names the file it could not write
    left = [q for q in tmp_path.rglob("*") if ".tmp" in q.name]
    # nothing left: no temporary file, no output, and no staging folder (it held no checkpoint)
    assert not left and not out.exists() and not staging_of(out).exists()


def test_a_read_only_folder_is_one_line(tmp_path, capsys, monkeypatch):
    import errno

    def refuse(self, *a, **k):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(self))
    monkeypatch.setattr(Path, "mkdir", refuse)
    rc, err = run_cli(capsys, tmp_path / "new" / "r")
    assert rc == 2 and "Read-only file system" in one_line(err)


_EXIT_PROBE = r"""
import sys, time
import numpy as np
from dem import engine
from dem.jit import end_process, set_threads, threading_layer
set_threads(2)
x = np.random.default_rng(1).random(200_000)
for _ in range(300):  # the pool's threads busy, as a run's last steps leave them
    engine.max_of(x)
print(threading_layer(), time.time(), flush=True)
end_process(0)
"""


def test_a_parallel_process_ends_within_seconds_of_its_work_on_a_busy_host():
    """The threading layer's shutdown must not hold a finished run: with a CPU-bound
    competitor on the machine, a process that ran the parallel kernels on two threads exits
    (status 0) within 5 s of its last line, three times over; and the layer is tbb when its
    library is installed (the one that keeps half its speed on a busy host)."""
    import time
    try:
        import numba.np.ufunc.tbbpool  # noqa: F401
        expect = "tbb"
    except Exception:
        expect = None
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("NUMBA_THREADING_LAYER", None)
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        for _ in range(3):
            p = subprocess.Popen([sys.executable, "-c", _EXIT_PROBE], stdout=subprocess.PIPE, text=True, env=env)
            line = p.stdout.readline().split()
            t_done = time.time()
            try:
                rc = p.wait(timeout=60)
            except subprocess.TimeoutExpired:
                p.kill()
                raise AssertionError("the process did not exit within 60 s of its work")
            assert rc == 0
            assert time.time() - t_done < 5.0
            if expect:
                assert line[0] == expect
    finally:
        busy.kill()
        busy.wait()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_sigterm_is_one_line_and_the_run_resumes(tmp_path, capsys, sig):
    """SIGTERM (a scheduler's stop, a shutdown) or SIGHUP (the terminal closed) mid-run: one
    line naming it, exit 128 + the signal, the checkpoint kept; --resume then finishes the run."""
    import time
    out = tmp_path / "r"
    extra = ["solver.chunk_steps=40", "record.checkpoint_interval_s=0.001", "solver.threads=1", "protocol.rotation_deg=8"]
    cmd = [sys.executable, "-m", "studsim", "run", str(CASE), "--out", str(out), "--quiet", *sets(*extra)]
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    ckpt = staging_of(out) / "checkpoint.npz"
    t0 = time.time()
    while time.time() - t0 < 120 and p.poll() is None and not ckpt.exists():
        time.sleep(0.05)
    assert p.poll() is None, "the run finished before it could be stopped"
    p.send_signal(sig)
    err = p.communicate(timeout=60)[1].strip()
    # the run's stderr in the message, so that a rare other exit status shows what the run printed
    assert p.returncode == 128 + sig and sig.name in one_line(err.splitlines()[-1]) and "--resume" in err, err[-4000:]
    assert ckpt.exists() and not (tmp_path / "r.lock").exists()
    rc, err = run_cli(capsys, out, *extra, flags=("--resume",))
    assert rc == 0, err
    assert (out / "summary.json").is_file() and not staging_of(out).exists()


def test_a_stop_raised_inside_a_compiled_call_is_still_the_stop(monkeypatch, capsys):
    """A signal whose handler runs while a Numba kernel calls back into Python (it unpickles
    a constant) surfaces as the kernel's SystemError with the stop as its cause: still one
    line and 128 + the signal (a SIGTERM sent right after a checkpoint hit it about one run in
    25); an error without a stop behind it is not taken for one."""
    import studsim.cli as cli

    def stopped_in_kernel(args):
        try:
            raise cli.Terminated(int(signal.SIGTERM))
        except cli.Terminated as t:
            raise SystemError("CPUDispatcher(build_wall_slots) returned a result with an exception set") from t

    monkeypatch.setattr(cli, "cmd_run", stopped_in_kernel)
    rc = cli.main(["run", str(CASE), "--out", "unused"])
    err = capsys.readouterr().err
    assert rc == 128 + signal.SIGTERM and "stopped by SIGTERM" in one_line(err.strip()) and "--resume" in err

    def broken(args):
        raise SystemError("a kernel's own failure")

    monkeypatch.setattr(cli, "cmd_run", broken)
    with pytest.raises(SystemError):
        cli.main(["run", str(CASE), "--out", "unused"])


def test_a_stop_inside_a_sweep_run_stops_the_sweep(monkeypatch, tmp_path):
    """A sweep's run records a failure and the sweep goes on, but a stop (SIGTERM, Ctrl-C),
    raised directly or behind a kernel's SystemError, stops it: the run's checkpoint stays for
    the sweep's next start."""
    import studsim.runner as runner
    from studsim.errors import Terminated
    from studsim.studies.sweep import run_one
    run = {"run_id": "x__seed1", "variant": "x", "seed": 1, "base": str(CASE), "sets": list(SMOKE), "params": {}}

    def raising(exc):
        def fake(*a, **k):
            raise exc
        return fake

    def wrapped(*a, **k):
        try:
            raise Terminated(int(signal.SIGTERM))
        except Terminated as t:
            raise SystemError("CPUDispatcher(build_pairs) returned a result with an exception set") from t

    monkeypatch.setattr(runner, "run", raising(ValueError("a blown-up scene")))
    assert run_one(run, str(tmp_path / "a"), 1)["status"] == "failed"
    for fake, stop in ((raising(KeyboardInterrupt()), KeyboardInterrupt), (raising(Terminated(15)), Terminated),
                       (wrapped, Terminated)):
        monkeypatch.setattr(runner, "run", fake)
        with pytest.raises(stop):
            run_one(run, str(tmp_path / "b"), 1)


@pytest.mark.parametrize("command", ["table", "plot"])
def test_a_damaged_summary_is_one_line_naming_the_file(tmp_path, capsys, command):
    out = tmp_path / "r"
    assert run_cli(capsys, out)[0] == 0
    (out / "summary.json").write_text('{"average')
    rc, err = cli(capsys, command, out)
    assert rc == 2 and str(out / "summary.json") in one_line(err) and "does not read" in err


def test_an_empty_case_file_is_said_before_the_run(tmp_path, capsys):
    (tmp_path / "case.toml").write_text("")
    rc = main(["run", str(tmp_path), "--out", str(tmp_path / "o"), "--quiet", "--seeds", "x"])  # refused at once
    err = capsys.readouterr().err
    assert rc == 2 and "sets no key: this runs the package defaults" in err


def test_a_kill_inside_a_checkpoint_write_still_resumes(tmp_path, capsys):
    """A SIGKILL while the checkpoint is being written leaves the atomic writer's temporary copy
    (``checkpoint.npz.tmp.npz``) in the staging folder: still the run's own, so --resume goes on."""
    out = tmp_path / "r"
    from studsim.runner import run as run_case
    from studsim.config import load_case
    cfg, _ = load_case(CASE, SMOKE)
    assert run_case(cfg, out=out, progress=False, stop_after_steps=300) is None
    (staging_of(out) / "checkpoint.npz.tmp.npz").write_bytes(b"half a checkpoint")
    rc, err = run_cli(capsys, out, flags=("--resume",))
    assert rc == 0, err


def test_a_run_killed_while_its_bed_settles_resumes_to_the_same_run(tmp_path, monkeypatch):
    """A SIGKILL right after the settling's checkpoint (the bed half settled), then --resume:
    the settling goes on from there, and the run's time series and figures are the
    uninterrupted run's, to the bit."""
    monkeypatch.setenv("STUDSIM_BED_CACHE", "0")  # the bed must be settled, not taken from the cache
    extra = ["solver.settle_steps_min=1000", "solver.settle_steps_max=1500", "record.checkpoint_interval_s=1e-6",
             "solver.threads=1"]
    ref, out = tmp_path / "ref", tmp_path / "r"
    assert main(["run", str(CASE), "--out", str(ref), "--quiet", *sets(*extra)]) == 0
    cmd = [sys.executable, "-m", "studsim", "run", str(CASE), "--out", str(out), "--quiet", *sets(*extra)]
    p = subprocess.run(cmd, cwd=ROOT, env={**os.environ, "STUDSIM_CRASH_AT": "settle:checkpoint",
                                            "STUDSIM_BED_CACHE": "0"},
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    assert p.returncode == -signal.SIGKILL
    d = np.load(staging_of(out) / "settle_checkpoint.npz")
    assert int(d["settle_done"]) == 500 and not (staging_of(out) / "checkpoint.npz").exists()
    assert main(["run", str(CASE), "--out", str(out), "--quiet", "--resume", *sets(*extra)]) == 0
    assert (out / "timeseries.csv").read_bytes() == (ref / "timeseries.csv").read_bytes()
    a, b = (json.loads((f / "summary.json").read_text()) for f in (ref, out))
    for k in ("average_torque_Nmm", "maximum_torque_Nmm", "start_torque_Nmm", "settle_steps", "spheres",
              "bed_top_m", "bed_packing_fraction", "packing_fraction", "pinch_max_overlap_fraction"):
        assert a[k] == b[k], k
    assert not staging_of(out).exists()


def test_standalone_outputs_never_replace_a_users_file(tmp_path, capsys):
    """``plot``, ``compare``, ``table`` and ``geometry`` write into the folder or file named:
    a file there of the same name that studsim did not write (or that changed since it did), a
    folder where a file goes, or a file where a folder goes, is refused before any work in one
    line and kept; writing the tool's own outputs again replaces them."""
    run = tmp_path / "r"
    assert run_cli(capsys, run)[0] == 0
    figs = tmp_path / "figs"
    figs.mkdir()
    (figs / "timeseries.png").write_text("my figure")
    rc, err = cli(capsys, "plot", run, "--out", figs)
    assert rc == 2 and "timeseries.png" in one_line(err) and (figs / "timeseries.png").read_text() == "my figure"
    (tmp_path / "fig.png").write_text("mine")
    assert cli(capsys, "plot", run, "--out", tmp_path / "fig.png")[0] == 2
    own = tmp_path / "own"
    assert cli(capsys, "plot", run, "--out", own)[0] == 0 and cli(capsys, "plot", run, "--out", own)[0] == 0
    with open(own / "timeseries.png", "ab") as fh:  # the user edits the tool's figure: now the user's
        fh.write(b"\0")
    rc, err = cli(capsys, "plot", run, "--out", own)
    assert rc == 2 and "changed since" in one_line(err)
    (tmp_path / "t.csv").write_text("mine")
    assert cli(capsys, "table", run, "--out", tmp_path / "t.csv")[0] == 2 and (tmp_path / "t.csv").read_text() == "mine"
    assert cli(capsys, "table", run, "--out", figs)[0] == 2
    assert cli(capsys, "compare", run, run, "--out", tmp_path / "t.csv")[0] == 2
    g = tmp_path / "g"
    g.mkdir()
    (g / "box.stl").write_text("my box")
    rc, err = cli(capsys, "geometry", "--shape", "round", "--no-assembly", "--out", g)
    assert rc == 2 and "box" in one_line(err) and sorted(p.name for p in g.iterdir()) == ["box.stl"]
