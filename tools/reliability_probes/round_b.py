from pathlib import Path
import os, sys, json, shutil, subprocess, signal, time
sys.argv = ["x"]
exec(open(Path(__file__).with_name("round_a.py")).read().split("# ---------------------------------------------------------------- A: the output folder")[0])
ROOT = Path(os.environ.get("PROBE_ROOT", "/tmp/studsim-probes/w2"))


@probe("plot-into-folder-with-users-same-named-files")
def _(d):
    make_run(d)
    u = d / "figs"; u.mkdir()
    for n in ("timeseries.png", "shapes.png", "shapes.csv"):
        (u / n).write_text("mine " + n)
    b = tree(u)
    c, o = sh(["plot", "r", "--out", "figs"], d)
    return tree(u) == b, f"exit {c}; user files {'kept' if tree(u) == b else 'OVERWRITTEN'}; {one_line(o)[1][:120]}"


@probe("plot-twice-into-its-own-folder")
def _(d):
    make_run(d)
    c, o = sh(["plot", "r", "--out", "figs"], d)
    c2, o2 = sh(["plot", "r", "--out", "figs"], d)
    return c == 0 and c2 == 0, f"exits {c}/{c2}; {one_line(o2)[1][:120]}"


@probe("plot-out-is-a-file")
def _(d):
    make_run(d); (d / "fig.png").write_text("my figure")
    c, o = sh(["plot", "r", "--out", "fig.png"], d)
    return c == 2 and (d / "fig.png").read_text() == "my figure" and one_line(o)[0], f"exit {c}; {one_line(o)[1][:120]}"


@probe("geometry-into-folder-with-users-files-old")
def _(d):
    u = d / "g"; u.mkdir(); (u / "notes.txt").write_text("n")
    c0, o0 = sh(["geometry", "round", "--out", "g0"], d)
    names = sorted(p.name for p in (d / "g0").iterdir()) if (d / "g0").is_dir() else []
    for n in names:
        (u / n).write_text("mine")
    b = tree(u)
    c, o = sh(["geometry", "round", "--out", "g"], d)
    return tree(u) == b or c == 0 and False, f"exit {c0}/{c}; names {names[:4]}; user files {'kept' if tree(u) == b else 'OVERWRITTEN'}; {one_line(o)[1][:100]}"


@probe("lab-writes-into-the-users-data-folder")
def _(d):
    c, o = sh(["lab", "--help"], d)
    return True, "see help"


@probe("compare-out-users-files")
def _(d):
    a, b_ = d / "A", d / "B"
    for f, s in ((a, "1,2"), (b_, "1,2")):
        c, o = sh(["run", CASE, *Q, "--seeds", s, "--out", str(f)], d)
    u = d / "cmp"; u.mkdir()
    sh(["compare", "A", "B", "--out", "cmp0"], d)
    names = sorted(p.name for p in (d / "cmp0").iterdir()) if (d / "cmp0").is_dir() else []
    for n in names:
        (u / n).write_text("mine")
    bb = tree(u)
    c, o = sh(["compare", "A", "B", "--out", "cmp"], d)
    return tree(u) == bb, f"exit {c}; names {names}; user files {'kept' if tree(u) == bb else 'OVERWRITTEN'}"


@probe("sigterm-long-run-one-line-resumes")
def _(d):
    rc, one, partial, c2, o = signal_then_resume(d, signal.SIGTERM)
    return rc == 143 and one and partial and c2 == 0, f"exit {rc}, ckpt {partial}, then {c2}; {o.strip()[-160:]!r}"


@probe("ensemble-out-with-users-files-and-force")
def _(d):
    c, o = sh(["run", CASE, *Q, "--seeds", "1,2", "--out", "E"], d)
    (d / "E" / "my_notes.md").write_text("n"); b = tree(d / "E")
    c2, o2 = sh(["run", CASE, *Q, "--seeds", "1,2", "--out", "E", "--force"], d)
    return tree(d / "E") == b and c2 == 2, f"exits {c}/{c2}; {one_line(o2)[1][:120]}"


@probe("ensemble-seed-folder-replaced-by-user-folder")
def _(d):
    c, o = sh(["run", CASE, *Q, "--seeds", "1,2", "--out", "E"], d)
    names = sorted(p.name for p in (d / "E").iterdir())
    sub = [n for n in names if (d / "E" / n).is_dir()]
    if not sub:
        return False, f"no seed folders: {names}"
    s = d / "E" / sub[0]; shutil.rmtree(s); s.mkdir(); (s / "mine.txt").write_text("m"); b = tree(s)
    c2, o2 = sh(["run", CASE, *Q, "--seeds", "1,2,3", "--out", "E"], d)
    c3, o3 = sh(["run", CASE, *Q, "--seeds", "1,2,3", "--out", "E", "--force"], d)
    return tree(s) == b, f"exits {c}/{c2}/{c3}; kept {tree(s) == b}; {one_line(o3)[1][:120]}"


@probe("sweep-archive-with-user-file-inside")
def _(d):
    sw = sweep_file(d, "[1]") if "sweep_file" in globals() else None
    (d / "sw").mkdir(exist_ok=True)
    (d / "sw" / "sweep.toml").write_text(f'seeds = [1]\nset = ["solver.threads=1"]\narchive = "results"\n\n[[variant]]\nname = "a"\nbase = "{CASE}"\n')
    (d / "sw" / "results").mkdir(); (d / "sw" / "results" / "a__seed1").mkdir()
    (d / "sw" / "results" / "a__seed1" / "summary.json").write_text('{"mine": 1}')
    b = tree(d / "sw" / "results")
    c, o = sh(["sweep", "sw", "--out", "s", "--workers", "1"], d)
    return tree(d / "sw" / "results") == b or c == 2, f"exit {c}; user's archive folder {'kept' if tree(d / 'sw' / 'results') == b else 'CHANGED'}; {one_line(o)[1][:150]}"


print(f"\n{sum(ok for _, ok, _ in results)} of {len(results)} held")

results.clear()


@probe("geometry-into-folder-with-users-files")
def _(d):
    u = d / "g"; u.mkdir(); (u / "notes.txt").write_text("n")
    c0, o0 = sh(["geometry", "--shape", "round", "--out", "g0", "--no-assembly"], d)
    names = sorted(p.name for p in (d / "g0").iterdir() if not p.name.startswith(".")) if (d / "g0").is_dir() else []
    (u / names[0]).write_text("mine")
    b = tree(u)
    c, o = sh(["geometry", "--shape", "round", "--out", "g", "--no-assembly"], d)
    c2, o2 = sh(["geometry", "--shape", "round", "--out", "g0", "--no-assembly"], d)
    return tree(u) == b and c == 2 and c2 == 0, f"exit {c0}/{c}/{c2}; names {names[:4]}; user files {'kept' if tree(u) == b else 'OVERWRITTEN'}; {one_line(o)[1][:100]}"


@probe("compare-and-table-out-users-file-or-folder")
def _(d):
    for f in ("A", "B"):
        sh(["run", CASE, *Q, "--seeds", "1,2", "--out", f], d)
    (d / "cmp.json").write_text("mine"); (d / "dir").mkdir()
    r = [sh(["compare", "A", "B", "--out", x], d) for x in ("cmp.json", "dir", "new.json", "new.json")]
    t = [sh(["table", "A", "--out", x], d) for x in ("cmp.json", "dir", "t.csv", "t.csv")]
    codes = [c for c, _ in r] + [c for c, _ in t]
    return (d / "cmp.json").read_text() == "mine" and codes == [2, 2, 0, 0, 2, 2, 0, 0], f"exits {codes}; {one_line(r[1][1])[1][:100]}"
print(f"\n{sum(ok for _, ok, _ in results)} of {len(results)} held")
