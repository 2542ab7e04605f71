from pathlib import Path
import os, sys
from pathlib import Path
exec(open(Path(__file__).with_name("round_a.py")).read().split("# ---------------------------------------------------------------- A: the output folder")[0])
ROOT = Path(os.environ.get("PROBE_ROOT", "/tmp/studsim-probes/w3"))


def sweep_text(d, body):
    (d / "sw").mkdir(exist_ok=True)
    (d / "sw" / "sweep.toml").write_text(body)
    return d / "sw"


@probe("sweep-file-odd-contents")
def _(d):
    outs = {}
    bodies = {
        "many-seeds": f'seeds = {list(range(1, 200001))}\n[[variant]]\nname = "a"\nbase = "{CASE}"\n',
        "bad-key": f'seeds = [1]\nset = ["solver.threadz=1"]\n[[variant]]\nname = "a"\nbase = "{CASE}"\n',
        "bad-value-in-variant": f'seeds = [1]\n[[variant]]\nname = "a"\nbase = "{CASE}"\nset = ["bed.radius_m=-1"]\n',
        "no-base": 'seeds = [1]\n[[variant]]\nname = "a"\nbase = "/nonexistent/case"\n',
        "dup-names": f'seeds = [1]\n[[variant]]\nname = "a"\nbase = "{CASE}"\n[[variant]]\nname = "a"\nbase = "{CASE}"\n',
        "name-with-slash": f'seeds = [1]\n[[variant]]\nname = "../../evil"\nbase = "{CASE}"\n',
        "archive-outside": f'seeds = [1]\narchive = "/tmp"\n[[variant]]\nname = "a"\nbase = "{CASE}"\n',
        "archive-dotdot": f'seeds = [1]\narchive = "../../.."\n[[variant]]\nname = "a"\nbase = "{CASE}"\n',
        "empty": "",
        "grid-huge": f'base = "{CASE}"\nseeds = [1]\n[grid]\n"solver.seed" = {list(range(100000))}\n',
    }
    for k, body in bodies.items():
        dd = d / k; dd.mkdir()
        sw = sweep_text(dd, body)
        t = time.time()
        c, o = sh(["sweep", str(sw), "--out", str(dd / "out"), "--workers", "1"], dd, timeout=120)
        outs[k] = (c, round(time.time() - t, 1), one_line(o)[1][:110])
    # an archive outside the sweep's folder is the sweep file's own choice (its copies are checked as any)
    bad = {k: v for k, v in outs.items() if (v[0] != 2 and not k.startswith("archive-")) or v[1] > 30}
    return not bad, json.dumps(bad if bad else outs)[:1500]


@probe("convergence-and-calibrate-out-user-folder")
def _(d):
    u = d / "u"; u.mkdir(); (u / "mine.txt").write_text("m"); (u / "convergence.csv").write_text("my table")
    (u / "calibration.json").write_text("{}"); b = tree(u)
    c, o = sh(["convergence", CASE, "--vary", "solver.time_step_factor=0.1,0.2", "--out", "u", "--quiet", "--set", "solver.threads=1"], d, timeout=200)
    c2, o2 = sh(["calibrate", CASE, "--out", "u", "--quiet", "--set", "solver.threads=1", "--target", "50"], d, timeout=200)
    return tree(u) == b and c == 2 and c2 == 2, f"exits {c}/{c2}; {one_line(o)[1][:100]} | {one_line(o2)[1][:100]}"


@probe("render-user-files-in-render-folder")
def _(d):
    make_run(d, "r", ["--set", "record.field_interval_s=0.02"])
    (d / "r" / "render").mkdir(exist_ok=True); (d / "r" / "render" / "mine.png").write_text("m")
    b = tree(d / "r" / "render")
    c, o = sh(["render", "r", "--frames", "2"], d, timeout=200)
    kept = (d / "r" / "render" / "mine.png").read_text() == "m"
    return kept, f"exit {c}; user's render/mine.png kept {kept}; {one_line(o)[1][:120]}"


print(f"\n{sum(ok for _, ok, _ in results)} of {len(results)} held")
