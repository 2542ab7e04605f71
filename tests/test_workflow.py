"""The researcher's workflow: the README's Python example as written, the ensemble example
script, run tables, plots that refuse to pool protocols, the CLI's help, version and key
listing, and the messages a run leaves in run.log."""
import json
import re
from pathlib import Path

import pytest

import studsim
from studsim.cli import main

ROOT = Path(__file__).resolve().parents[1]


def _cases_here(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "cases").symlink_to(ROOT / "cases")


def test_the_readme_python_example_runs_as_written(tmp_path, monkeypatch, capsys):
    block = re.search(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S).group(1)
    _cases_here(tmp_path, monkeypatch)
    exec(compile(block, "README.md", "exec"), {})
    out = capsys.readouterr().out.splitlines()
    assert out[-1].startswith("[1, 2] [")
    assert (tmp_path / "runs" / "quick2" / "summary.json").is_file()


def test_compare_studs_example_quick(tmp_path, monkeypatch, capsys):
    import runpy
    _cases_here(tmp_path, monkeypatch)
    mod = runpy.run_path(str(ROOT / "examples" / "compare_studs.py"))
    res = mod["main"](["--quick", "--seeds", "3", "--set", "protocol.rotation_deg=4", "--out", str(tmp_path / "cmp")])
    assert res["average_torque_Nmm"]["difference_se"] > 0
    text = capsys.readouterr().out
    assert "Welch p" in text and (tmp_path / "cmp" / "compare_studs.png").is_file()
    assert sorted(p.name for p in (tmp_path / "cmp" / "wedge").glob("seed*")) == ["seed1", "seed2", "seed3"]
    csv_text = (tmp_path / "cmp" / "compare_studs.csv").read_text()
    assert "np.float64" not in csv_text and csv_text.splitlines()[1].endswith(",3")
    assert "rotation_deg = 4" in (tmp_path / "cmp" / "round" / "seed1" / "config.resolved.toml").read_text()


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("runs")
    for shape in ("round", "hex"):
        studsim.run(ROOT / "cases" / "quick-rotation", {"studs.shape": shape, "protocol.rotation_deg": 4.0},
                    out=d / shape, progress=False)
    return d


def test_table_names_what_differs(two_runs, capsys):
    t = studsim.table([two_runs / "round", two_runs / "hex"])
    assert t["studs.shape"] == ["round", "hex"] and "solver.seed" not in t
    assert t["seed"] == [1, 1] and len(t["average_torque_Nmm"]) == 2
    assert t["studs.volume_mm3"][0] != t["studs.volume_mm3"][1]
    assert main(["table", str(two_runs / "round"), str(two_runs / "hex"), "--out", str(two_runs / "t.csv")]) == 0
    printed = capsys.readouterr().out
    assert "studs.shape" in printed and "average_torque_Nmm" in printed
    head = (two_runs / "t.csv").read_text().splitlines()[0].split(",")
    assert head[:2] == ["run", "studs.shape"]


def test_plot_labels_by_difference_and_refuses_mixed_protocols(two_runs, tmp_path, capsys):
    from studsim.tables import labels, read_run
    folders = [two_runs / "round", two_runs / "hex"]
    assert labels(folders, [read_run(f)[1] for f in folders]) == ["shape=round", "shape=hex"]
    other = tmp_path / "other"
    studsim.run(ROOT / "cases" / "quick-rotation", {"protocol.rotation_deg": 6.0}, out=other, progress=False)
    rc = main(["plot", str(two_runs / "round"), str(other), "--out", str(tmp_path / "fig")])
    err = capsys.readouterr().err
    assert rc == 2 and "differ in 'protocol.rotation_deg'" in err


def test_a_run_leaves_its_messages_in_run_log(two_runs):
    log = (two_runs / "round" / "run.log").read_text()
    # the bed is built and settles, or comes from the bed cache an earlier test filled: the log says which
    assert ("building the bed" in log and "bed settled" in log or "bed from the cache" in log) and "rotate:" in log


def test_cli_version_help_and_keys(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.strip() == f"studsim {studsim.__version__}"
    with pytest.raises(SystemExit):
        main(["calibrate", "-h"])
    h = capsys.readouterr().out
    assert "(default: [1522.0, 15220.0])" in h and "example: studsim calibrate" in h
    assert main(["config", "show", "bed.radius_m"]) == 0
    assert capsys.readouterr().out.startswith("bed.radius_m = 0.004")
    assert main(["config", "show", "bed.radius"]) == 2


def test_the_synthetic_lab_samples_run_as_the_docs_say(tmp_path, capsys):
    lab = ROOT / "examples" / "lab"
    assert "SYNTHETIC" in (lab / "round" / "repeat1" / "specimen.dat").read_text().splitlines()[0]
    assert main(["lab", str(lab / "round"), "--compare", str(lab / "wedge"), "--out", str(tmp_path)]) == 0
    s = json.loads((tmp_path / "lab_summary.json").read_text())
    assert s["repeats"] == 3 and 0 < s["average_torque_Nmm"] < s["maximum_torque_Nmm"]
    assert s["synthetic"] is True  # said in the summary, and written across lab_torque.png
    assert "Welch" in capsys.readouterr().out


def test_an_ensemble_of_seeds_and_a_comparison(tmp_path, capsys):
    """``studsim run CASE --seeds``: one run per seed, the mean, sd and standard error of every
    metric from the per-seed values; a finished seed is read, not rerun; two ensembles compare."""
    import math
    case = ROOT / "cases" / "quick-rotation"
    common = ["--quiet", "--set", "protocol.rotation_deg=4"]
    assert main(["run", str(case), "--seeds", "1-2", "--out", str(tmp_path / "a"), *common]) == 0
    assert "(mean +- SE of 2 seeds)" in capsys.readouterr().out
    e = json.loads((tmp_path / "a" / "ensemble.json").read_text())
    vals = [json.loads((tmp_path / "a" / f"seed{s}" / "summary.json").read_text())["average_torque_Nmm"]
            for s in (1, 2)]
    st = e["metrics"]["average_torque_Nmm"]
    assert st["values"] == vals and st["mean"] == pytest.approx(sum(vals) / 2)
    assert st["se"] == pytest.approx(abs(vals[0] - vals[1]) / 2)  # sd / sqrt(2) with n - 1 = 1
    assert "bed_packing_fraction" in e["metrics"] and 0.3 < e["metrics"]["bed_packing_fraction"]["mean"] < 0.7
    stamp = (tmp_path / "a" / "seed1" / "summary.json").stat().st_mtime_ns
    r = studsim.ensemble(case, {"protocol.rotation_deg": 4.0}, [1, 2], tmp_path / "a", progress=False)
    assert (tmp_path / "a" / "seed1" / "summary.json").stat().st_mtime_ns == stamp  # read, not rerun
    assert r.stats["average_torque_Nmm"]["mean"] == pytest.approx(st["mean"])
    assert main(["run", str(case), "--seeds", "1-2", "--out", str(tmp_path / "b"), *common,
                 "--set", 'studs.shape="hex"']) == 0
    c = studsim.compare(tmp_path / "a", tmp_path / "b")["average_torque_Nmm"]
    b = json.loads((tmp_path / "b" / "ensemble.json").read_text())["metrics"]["average_torque_Nmm"]
    assert c["difference"] == pytest.approx(b["mean"] - st["mean"])
    assert c["difference_se"] == pytest.approx(math.hypot(b["se"], st["se"]))
    # the objects studsim.ensemble returns compare as their folders do
    rb = studsim.ensemble(case, {"protocol.rotation_deg": 4.0, "studs.shape": "hex"}, [1, 2], tmp_path / "b",
                          progress=False)
    assert studsim.compare(r, rb)["average_torque_Nmm"]["difference"] == pytest.approx(c["difference"])
    capsys.readouterr()
    assert main(["compare", str(tmp_path / "a"), str(tmp_path / "b")]) == 0
    assert "2 SE" in capsys.readouterr().out
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "notes.txt").write_text("x")
    assert main(["run", str(case), "--seeds", "1-2", "--out", str(tmp_path / "c"), *common]) == 2
    assert main(["run", str(case), "--seeds", "3", "--out", str(tmp_path / "d"), *common]) == 2


def test_table_and_plot_take_an_ensemble_folder(tmp_path, capsys):
    """An ensemble folder stands for its seeds' runs in studsim table and studsim plot."""
    case = ROOT / "cases" / "quick-rotation"
    e = tmp_path / "e"
    assert main(["run", str(case), "--seeds", "1-2", "--out", str(e), "--quiet", "--set", "protocol.rotation_deg=4"]) == 0
    capsys.readouterr()
    assert main(["table", str(e), "--out", str(tmp_path / "t.csv")]) == 0
    rows = (tmp_path / "t.csv").read_text().splitlines()
    assert len(rows) == 3 and rows[0].startswith("run,solver.seed")
    assert main(["plot", str(e), "--out", str(tmp_path / "p")]) == 0
    assert (tmp_path / "p" / "timeseries.png").stat().st_size > 1000


def test_plot_groups_seeds_by_design_and_keeps_a_reference_on_its_own_time(tmp_path, capsys):
    """Two designs of two seeds each: two labels naming the design (never the seed), each
    drawn as the seeds' mean with its SE band; a 60 s lab reference beside 0.2 s runs goes on
    a time axis of its own, and the legend stays inside the axes."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from studsim.io.plots import timeseries_figure
    from studsim.tables import design_labels, expand_ensembles, read_run
    case = ROOT / "cases" / "quick-rotation"
    for name, shape in (("a", "round"), ("b", "hex")):
        assert main(["run", str(case), "--seeds", "1-2", "--out", str(tmp_path / name), "--quiet",
                     "--set", "protocol.rotation_deg=4", "--set", f"studs.shape={shape}"]) == 0
    runs = expand_ensembles([tmp_path / "a", tmp_path / "b"])
    got = design_labels([read_run(r)[0] for r in runs], [read_run(r)[1] for r in runs])
    assert got == ["3 round studs on the 20 mm ring"] * 2 + ["3 hex studs on the 20 mm ring"] * 2
    figs = []
    real = plt.Figure.savefig
    plt.Figure.savefig = lambda self, *a, **k: (figs.append(self), real(self, *a, **k))[1]
    try:
        timeseries_figure([tmp_path / "a", tmp_path / "b"], [ROOT / "examples" / "lab" / "round_mean_synthetic.csv"],
                          tmp_path / "ts.png")
    finally:
        plt.Figure.savefig = real
    ax = figs[0].axes[0]
    texts = [t.get_text() for t in ax.get_legend().get_texts()]
    assert any(t.startswith("3 round studs on the 20 mm ring: mean of 2 seeds (1,2) ± SE") for t in texts)
    assert any("hex" in t for t in texts) and any("on the top axis" in t for t in texts)
    assert len(ax.collections) >= 2  # the two SE bands
    assert any("its own time base" in a.get_xlabel() for a in figs[0].axes)


def test_compare_draws_the_two_designs(tmp_path, capsys, monkeypatch):
    """``studsim compare A B --plot``: the figure is written (and a user's file of that name is
    refused); the volumes line notes a design comparison that is not like for like."""
    import matplotlib
    matplotlib.use("Agg")
    from studsim.io.plots import compare_figure
    from studsim.studies.ensemble import compare
    case = ROOT / "cases" / "quick-rotation"
    for name, shape in (("round", "round"), ("cross", "cross")):
        assert main(["run", str(case), "--seeds", "1-2", "--out", str(tmp_path / name), "--quiet",
                     "--set", "protocol.rotation_deg=3", "--set", f"studs.shape={shape}"]) == 0
    assert main(["compare", str(tmp_path / "round"), str(tmp_path / "cross"), "--plot", str(tmp_path / "c.png")]) == 0
    assert (tmp_path / "c.png").stat().st_size > 10000
    (tmp_path / "mine.png").write_text("mine")
    assert main(["compare", str(tmp_path / "round"), str(tmp_path / "cross"), "--plot", str(tmp_path / "mine.png")]) == 2
    import matplotlib.pyplot as plt

    import studsim.tables as tables
    real_read = tables.read_run

    def smaller_cross(folder):  # a user's cross of a quarter of the volume (as a CAD stud would be)
        s, c = real_read(folder)
        if s.get("shape") == "cross":
            s = {**s, "studs": {**s["studs"], "volume_mm3": s["studs"]["volume_mm3"] / 4}}
        return s, c
    monkeypatch.setattr(tables, "read_run", smaller_cross)
    seen = []
    real = plt.Figure.savefig
    plt.Figure.savefig = lambda self, *a, **k: (seen.append(self), real(self, *a, **k))[1]
    try:
        compare_figure(tmp_path / "round", tmp_path / "cross", compare(tmp_path / "round", tmp_path / "cross"),
                       tmp_path / "d.png")
    finally:
        plt.Figure.savefig = real
    words = " ".join(t.get_text() for t in seen[0].texts)
    assert "3 cross studs" in words and "not like for like" in words


def test_a_run_names_the_commit_its_process_loaded(tmp_path):
    """A sweep's worker runs the code it imported: the commit it records is read then, not
    when a summary is written (a checkout committed to in between would be named otherwise),
    and a checkout with changed tracked files is marked dirty."""
    import subprocess

    from studsim.io import outputs
    assert outputs.git_commit() is outputs.git_commit()  # read once
    repo = tmp_path / "repo"
    repo.mkdir()
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t", "-C", str(repo)]
    subprocess.run([*git, "init", "-q"], check=True)
    (repo / "a.py").write_text("x = 1\n")
    subprocess.run([*git, "add", "a.py"], check=True)
    subprocess.run([*git, "commit", "-qm", "a"], check=True)
    head = subprocess.run([*git, "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
    assert outputs.head_commit(repo) == head
    (repo / "a.py").write_text("x = 2\n")
    assert outputs.head_commit(repo) == head + "-dirty"
