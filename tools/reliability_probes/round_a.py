"""Reliability probes, round a: output folders, locks, resume, odd inputs, caches (tools/reliability_probes/README.md)."""
import hashlib, json, os, shutil, signal, subprocess, sys, time
from pathlib import Path

CASE = str(Path(__file__).resolve().parents[2] / "cases" / "quick-rotation")
Q = ["--set", "solver.threads=1", "--quiet"]
ROOT = Path(os.environ.get("PROBE_ROOT", "/tmp/studsim-probes/w"))
results = []


def sh(args, cwd, env=None, timeout=300):
    e = dict(os.environ, **(env or {}))
    p = subprocess.run(["studsim", *args], cwd=cwd, capture_output=True, text=True, env=e, timeout=timeout)
    return p.returncode, p.stdout + p.stderr


def tree(p: Path):
    """digest of everything under p (names, bytes, link targets)."""
    h = hashlib.sha256()
    if os.path.islink(p):
        h.update(b"L" + os.readlink(p).encode()); return h.hexdigest()
    if p.is_file():
        h.update(p.read_bytes()); return h.hexdigest()
    if not p.exists():
        return None
    for f in sorted(p.rglob("*")):
        h.update(str(f.relative_to(p)).encode())
        if f.is_symlink():
            h.update(os.readlink(f).encode())
        elif f.is_file():
            h.update(f.read_bytes())
    return h.hexdigest()


ONLY = os.environ.get("ONLY", "").split(",") if os.environ.get("ONLY") else None


def probe(name):
    def deco(fn):
        if ONLY and name not in ONLY:
            return fn
        d = ROOT / name
        shutil.rmtree(d, ignore_errors=True); d.mkdir(parents=True)
        try:
            ok, why = fn(d)
        except Exception as ex:  # noqa
            ok, why = False, f"probe raised {type(ex).__name__}: {ex}"
        results.append((name, ok, why))
        print(("HELD " if ok else "FAIL ") + name + ": " + why, flush=True)
        return fn
    return deco


def one_line(out):
    lines = [l for l in out.strip().splitlines() if l.strip() and "inertial number" not in l]
    return len(lines) <= 1, lines[-1] if lines else ""


def signal_then_resume(d, sig, wait_s=120.0):
    """A run (120 deg) sent ``sig`` as soon as it has written its first checkpoint (whether the
    kernels compile first or not): (its exit code, one line or not, whether it left a
    checkpoint, the resume's exit code, its output)."""
    ex = ["--set", "record.checkpoint_interval_s=1e-6", "--set", "solver.chunk_steps=300",
          "--set", "protocol.rotation_deg=120"]
    p = subprocess.Popen(["studsim", "run", CASE, *Q, "--out", "r", *ex], cwd=d, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True)
    t0 = time.time()
    while p.poll() is None and not (d / "r.partial" / "checkpoint.npz").is_file() and time.time() - t0 < wait_s:
        time.sleep(0.05)
    p.send_signal(sig); o = p.communicate()[0]
    partial = (d / "r.partial" / "checkpoint.npz").is_file()
    c2, _ = sh(["run", CASE, *Q, "--out", "r", "--resume", *ex], d)
    return p.returncode, one_line(o)[0], partial, c2, o


def make_run(d, name="r", extra=()):
    c, o = sh(["run", CASE, *Q, "--out", name, *extra], d)
    assert c == 0, o
    return d / name


# ---------------------------------------------------------------- A: the output folder
@probe("backup-copy-beside-kept")
def _(d):
    make_run(d)
    shutil.copytree(d / "r", d / "r.old"); (d / "r.old" / "notes.txt").write_text("n")
    shutil.copytree(d / "r", d / "r.bak"); shutil.copytree(d / "r", d / "r~")
    before = {n: tree(d / n) for n in ("r.old", "r.bak", "r~")}
    c1, _ = sh(["run", CASE, *Q, "--out", "r"], d)
    c2, _ = sh(["run", CASE, *Q, "--out", "r", "--force"], d)
    after = {n: tree(d / n) for n in before}
    return before == after and c1 == 2 and c2 == 0, f"exit {c1}/{c2}, backups kept: {before == after}"


@probe("moved-backup-not-moved-back")
def _(d):
    make_run(d); os.rename(d / "r", d / "r.old"); b = tree(d / "r.old")
    c, o = sh(["run", CASE, *Q, "--out", "r"], d)
    c2, o2 = sh(["run", CASE, *Q, "--out", "r", "--force"], d)
    return tree(d / "r.old") == b and c == 0 and c2 == 0, f"exit {c}/{c2}, r.old kept {tree(d / 'r.old') == b}"


@probe("user-partial-folder-kept")
def _(d):
    (d / "r.partial").mkdir(); (d / "r.partial" / "config.resolved.toml").write_text("x=1")
    (d / "r.partial" / "measurements.csv").write_text("a,b")
    b = tree(d / "r.partial")
    c, o = sh(["run", CASE, *Q, "--out", "r"], d)
    c2, o2 = sh(["run", CASE, *Q, "--out", "r", "--force"], d)
    c3, o3 = sh(["run", CASE, *Q, "--out", "r", "--resume"], d)
    return tree(d / "r.partial") == b, f"exit {c}/{c2}/{c3}; kept {tree(d / 'r.partial') == b}; {o.strip()[-120:]}"


@probe("user-folder-named-like-an-aside-kept")
def _(d):
    make_run(d)
    rid = json.loads((d / "r" / ".studsim-run.json").read_text())["run_id"]
    fake = d / f".r.studsim-aside-{rid}"   # a user's copy named (by chance or by hand) like the tool's aside
    shutil.copytree(d / "r", fake)
    (d / "x").mkdir(); fake2 = d / ".r.studsim-aside-deadbeef"; fake2.mkdir(); (fake2 / "thesis.docx").write_text("t")
    b1, b2 = tree(fake), tree(fake2)
    c, o = sh(["run", CASE, *Q, "--out", "r", "--force"], d)
    # fake is a whole copy of a run with that identity: the tool may treat it as its own aside only if
    # the run at r names it in 'replaces'; a plain rerun must not remove it
    return tree(fake2) == b2 and tree(fake) == b1 and c in (0, 2), f"exit {c}; user aside-named folder kept {tree(fake2) == b2}; run-copy kept {tree(fake) == b1}"


@probe("lock-symlink-plain-dir")
def _(d):
    (d / "victim.txt").write_text("v"); os.symlink("victim.txt", d / "r.lock")
    (d / "r2.lock").write_text("my lock notes")
    (d / "r3.lock").mkdir(); (d / "r3.lock" / "f").write_text("f")
    b = [tree(d / "victim.txt"), tree(d / "r2.lock"), tree(d / "r3.lock")]
    cs = [sh(["run", CASE, *Q, "--out", n], d)[0] for n in ("r", "r2", "r3")]
    a = [tree(d / "victim.txt"), tree(d / "r2.lock"), tree(d / "r3.lock")]
    return a == b and os.path.islink(d / "r.lock"), f"exits {cs}, kept {a == b}"


@probe("force-on-lookalike-and-on-run-with-user-files")
def _(d):
    f = d / "r"; f.mkdir(); (f / "summary.json").write_text("{}"); (f / "config.resolved.toml").write_text("")
    (f / "my_analysis.csv").write_text("1"); (f / "fields").mkdir(); (f / "fields" / "chapter3.docx").write_text("c")
    b = tree(f)
    c, o = sh(["run", CASE, *Q, "--out", "r", "--force"], d)
    g = make_run(d, "g"); (g / "notes.txt").write_text("n"); (g / "figs").mkdir(); (g / "figs" / "a.png").write_text("p")
    bg = tree(g)
    c2, o2 = sh(["run", CASE, *Q, "--out", "g", "--force"], d)
    return tree(f) == b and tree(g) == bg and c == 2 and c2 == 2, f"exits {c}/{c2}"


@probe("out-symlink-to-a-run-folder-force")
def _(d):
    make_run(d, "real")
    os.symlink("real", d / "r")
    c, o = sh(["run", CASE, *Q, "--out", "r", "--force"], d)
    ok = os.path.islink(d / "r") or (d / "r").is_dir()
    return (d / "real").is_dir() and c in (0, 2), f"exit {c}; real kept {(d / 'real').is_dir()}; link {os.path.islink(d / 'r')}; {o.strip()[-150:]}"


@probe("out-symlink-to-user-folder")
def _(d):
    u = d / "mine"; u.mkdir(); (u / "a.txt").write_text("a"); b = tree(u)
    os.symlink("mine", d / "r")
    c, o = sh(["run", CASE, *Q, "--out", "r"], d)
    c2, o2 = sh(["run", CASE, *Q, "--out", "r", "--force"], d)
    return tree(u) == b and c == 2 and c2 == 2, f"exits {c}/{c2}; {one_line(o)[1][:150]}"


@probe("out-odd-values")
def _(d):
    (d / "afile").write_text("x")
    outs = {}
    for v in ("", "afile", "afile/sub", "/", ".", "..", "~", "r/", "./r2/", "nonexist/deeper/r"):
        c, o = sh(["run", CASE, *Q, "--out", v], d)
        outs[v] = (c, one_line(o)[0])
    bad = {k: v for k, v in outs.items() if not (v[0] in (0, 2) and v[1])}
    return (d / "afile").read_text() == "x" and not bad, f"{outs}"


@probe("resume-into-user-folder-and-finished-run")
def _(d):
    u = d / "u"; u.mkdir(); (u / "a.txt").write_text("a"); b = tree(u)
    c, o = sh(["run", CASE, *Q, "--out", "u", "--resume"], d)
    make_run(d); br = tree(d / "r")
    c2, o2 = sh(["run", CASE, *Q, "--out", "r", "--resume"], d)
    return tree(u) == b and c == 2 and tree(d / "r") == br, f"exits {c}/{c2}; {one_line(o2)[1][:150]}"


@probe("render-and-plot-into-a-user-folder")
def _(d):
    u = d / "u"; u.mkdir(); (u / "a.txt").write_text("a"); b = tree(u)
    c, o = sh(["render", "u"], d)
    c2, o2 = sh(["plot", "u"], d)
    c3, o3 = sh(["table", "u"], d)
    return tree(u) == b and c != 0 and c2 != 0, f"exits {c}/{c2}/{c3}; {one_line(o)[1][:100]} | {one_line(o2)[1][:100]}"


@probe("plot-out-over-a-user-file")
def _(d):
    make_run(d); (d / "fig.png").write_text("my figure")
    c, o = sh(["plot", "r", "--out", "fig.png"], d)
    return True, f"exit {c}; user file {'overwritten' if (d / 'fig.png').read_text() != 'my figure' else 'kept'}; {one_line(o)[1][:100]}"


# ---------------------------------------------------------------- B: sweeps
def sweep_file(d, seeds="[1, 2]"):
    (d / "sw").mkdir(exist_ok=True)
    (d / "sw" / "sweep.toml").write_text(f'seeds = {seeds}\nset = ["solver.threads=1"]\n\n[[variant]]\nname = "a"\nbase = "{CASE}"\n')
    return d / "sw"


@probe("sweep-out-user-folder-and-run-folder")
def _(d):
    sw = sweep_file(d)
    u = d / "u"; u.mkdir(); (u / "sweep.csv").write_text("mine"); b = tree(u)
    c, o = sh(["sweep", str(sw), "--out", "u", "--workers", "1"], d)
    make_run(d); br = tree(d / "r")
    c2, o2 = sh(["sweep", str(sw), "--out", "r", "--workers", "1"], d)
    return tree(u) == b and tree(d / "r") == br and c == 2 and c2 == 2, f"exits {c}/{c2}"


@probe("run-out-a-sweep-folder")
def _(d):
    sw = sweep_file(d, "[1]")
    c, o = sh(["sweep", str(sw), "--out", "s", "--workers", "1"], d)
    b = tree(d / "s")
    c2, o2 = sh(["run", CASE, *Q, "--out", "s", "--force"], d)
    return c == 0 and c2 == 2 and tree(d / "s") == b, f"exits {c}/{c2}; {one_line(o2)[1][:120]}"


@probe("two-sweeps-one-folder")
def _(d):
    sw = sweep_file(d, "[1, 2, 3]")
    p1 = subprocess.Popen(["studsim", "sweep", str(sw), "--out", "s", "--workers", "1"], cwd=d, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    time.sleep(3)
    c2, o2 = sh(["sweep", str(sw), "--out", "s", "--workers", "1"], d)
    o1 = p1.communicate()[0]
    rows = (d / "s" / "sweep.csv").read_text().splitlines()
    ok = p1.returncode == 0 and c2 == 2 and all("failed" not in r for r in rows[1:])
    return ok, f"exits {p1.returncode}/{c2}; rows {len(rows) - 1}"


@probe("sweep-seeds-runaway")
def _(d):
    sw = sweep_file(d, "[1]")
    outs = {}
    for s in ("1-100000000", "", "1,4294967297", "5-1", "1-", "a", "1,1,2", "-3"):
        t = time.time()
        c, o = sh(["sweep", str(sw), "--out", "s", "--seeds", s, "--workers", "1", "--dry-run"] if False else
                  ["sweep", str(sw), "--out", f"s{len(outs)}", "--seeds", s, "--workers", "1"], d, timeout=120)
        outs[s] = (c, round(time.time() - t, 1), one_line(o)[1][:70])
    bad = {k: v for k, v in outs.items() if k not in ("1,1,2",) and v[0] != 2}
    return not bad, json.dumps(outs)


# ---------------------------------------------------------------- C: resume, every output
def strip(s):
    d = json.loads(s)
    # the processes' own counters and clocks (docs/reliability.md: what a resume keeps to the bit)
    for k in ("wall_time_s", "threads", "host", "cost", "resumed", "run_id", "started", "finished", "timing", "engine"):
        d.pop(k, None)
    return d


@probe("resume-exact-every-output-with-fields")
def _(d):
    ex = ["--set", "record.field_interval_s=0.02", "--set", "record.checkpoint_interval_s=1e-6",
          "--set", "solver.chunk_steps=700"]
    make_run(d, "ref", ex)
    ref = {p.relative_to(d / "ref"): p.read_bytes() for p in (d / "ref").rglob("*") if p.is_file()}
    bad = []
    for k in (1, 3, 5, 8):
        n = f"k{k}"
        c, o = sh(["run", CASE, *Q, "--out", n, *ex], d, env={"STUDSIM_CRASH_AT": f"checkpoint:written:{k}"})
        c2, o2 = sh(["run", CASE, *Q, "--out", n, "--resume", *ex], d)
        if c2 != 0:
            bad.append((k, c, c2, one_line(o2)[1][:100])); continue
        for rel, data in ref.items():
            p = d / n / rel
            if not p.exists():
                bad.append((k, str(rel), "missing")); continue
            if rel.suffix == ".png" or rel.name in ("run.log", ".studsim-run.json"):
                continue
            got = p.read_bytes()
            if rel.name == "summary.json":
                a, b = strip(data), strip(got)
                diff = [x for x in a if a.get(x) != b.get(x)]
                if diff:
                    bad.append((k, "summary", diff[:5]))
            elif got != data:
                bad.append((k, str(rel)))
        extra = [p for p in (d / n).rglob("*") if p.is_file() and p.relative_to(d / n) not in ref]
        if extra:
            bad.append((k, "extra", [str(p.name) for p in extra][:4]))
    return not bad, f"{bad[:6]}"


@probe("resume-with-another-runs-checkpoint")
def _(d):
    ex = ["--set", "record.checkpoint_interval_s=1e-6", "--set", "solver.chunk_steps=700"]
    c, o = sh(["run", CASE, *Q, "--out", "a", *ex], d, env={"STUDSIM_CRASH_AT": "checkpoint:written:2"})
    c, o = sh(["run", CASE, *Q, "--out", "b", "--set", "solver.seed=2", *ex], d, env={"STUDSIM_CRASH_AT": "checkpoint:written:2"})
    shutil.copy(d / "b.partial" / "checkpoint.npz", d / "a.partial" / "checkpoint.npz")
    c2, o2 = sh(["run", CASE, *Q, "--out", "a", "--resume", *ex], d)
    return c2 == 2, f"exit {c2}; {one_line(o2)[1][:160]}"


@probe("resume-with-changed-config")
def _(d):
    ex = ["--set", "record.checkpoint_interval_s=1e-6", "--set", "solver.chunk_steps=700"]
    sh(["run", CASE, *Q, "--out", "a", *ex], d, env={"STUDSIM_CRASH_AT": "checkpoint:written:2"})
    c2, o2 = sh(["run", CASE, *Q, "--out", "a", "--resume", *ex, "--set", "protocol.rotation_deg=3"], d)
    return c2 == 2, f"exit {c2}; {one_line(o2)[1][:160]}"


@probe("sigint-is-one-line-and-resumes")
def _(d):
    rc, one, partial, c2, o = signal_then_resume(d, signal.SIGINT)
    return rc == 130 and one and partial and c2 == 0, f"exit {rc}, ckpt {partial}, then {c2}; {o.strip()[-160:]!r}"


@probe("sighup-kill-resumes")
def _(d):
    rc, one, partial, c2, o = signal_then_resume(d, signal.SIGHUP)
    return partial and c2 == 0, f"exit {rc}, ckpt {partial}, then {c2}; {o.strip()[-160:]!r}"


# ---------------------------------------------------------------- D: runaway and odd inputs
@probe("odd-set-values")
def _(d):
    outs = {}
    for s in ("record.sample_rate_hz=1e9", "solver.chunk_steps=1000000000000", "studs.facets=100000",
              "solver.threads=1000", "protocol.rotation_deg=1e9", "bed.box_inside_m=1e-6", "bed.radius_m=nan",
              "bed.radius_m=inf", "protocol.rotation_deg=-0.0", "bed.radius_m=1e-9",
              "record.filter_cutoff_hz=1e9", "bed.level_top_m=1", "bed.level_top_m=-1", "solver.seed=-1",
              "studs.ring_radius_m=1e-9", "protocol.lower_speed_m_s=1e-12", "bed.fill_height_m=10",
              "solver.settle_steps_max=1000000000000", "record.checkpoint_interval_s=1e-12"):
        t = time.time()
        c, o = sh(["run", CASE, *Q, "--out", f"o{len(outs)}", "--set", s], d, timeout=120)
        outs[s] = (c, round(time.time() - t, 1), one_line(o)[1][:90])
    bad = {k: v for k, v in outs.items() if v[0] not in (0, 2) or v[1] > 60}
    return not bad, json.dumps(bad if bad else {k: v[:2] for k, v in outs.items()})


@probe("odd-case-files")
def _(d):
    outs = {}
    cases = {"bom": "\ufeff[studs]\nshape = \"round\"\n", "dir": None, "dup": "[studs]\nshape='round'\nshape='hex'\n",
             "bin": b"\x00\x01\x02", "huge-int": "[solver]\nseed = 99999999999999999999999\n",
             "nested": "[studs.extra]\na = 1\n", "list-for-num": "[bed]\nradius_m = [0.001]\n",
             "date": "[solver]\nseed = 1979-05-27\n"}
    for k, text in cases.items():
        c = d / k; c.mkdir()
        if text is None:
            (c / "case.toml").mkdir()
        elif isinstance(text, bytes):
            (c / "case.toml").write_bytes(text)
        else:
            (c / "case.toml").write_text(text)
        code, o = sh(["run", str(c), *Q, "--out", f"o-{k}"], d, timeout=120)
        outs[k] = (code, one_line(o)[0], one_line(o)[1][:90])
    bad = {k: v for k, v in outs.items() if k != "bom" and (v[0] != 2 or not v[1])}
    return not bad, json.dumps(outs)


# ---------------------------------------------------------------- E: tampering
@probe("bed-cache-file-swapped-under-another-key")
def _(d):
    cache = d / "cache"
    env = {"STUDSIM_CACHE": str(cache)}
    c, o = sh(["run", CASE, *Q, "--out", "a"], d, env=env)
    c, o = sh(["run", CASE, *Q, "--out", "b", "--set", "solver.seed=2"], d, env=env)
    beds = sorted((cache / "beds").glob("bed-*.npz"))
    if len(beds) != 2:
        return False, f"{len(beds)} beds in the cache"
    a_sum = json.loads((d / "a" / "summary.json").read_text())
    # the cache file of seed 2's bed copied over seed 1's (a valid file, the wrong bed)
    src = [p for p in beds if p.stat().st_mtime == max(q.stat().st_mtime for q in beds)][0]
    dst = [p for p in beds if p != src][0]
    shutil.copy(src, dst)
    c, o = sh(["run", CASE, *Q, "--out", "a2"], d, env=env)
    a2 = json.loads((d / "a2" / "summary.json").read_text())
    same = a2["average_torque_Nmm"] == a_sum["average_torque_Nmm"]
    return same, f"exit {c}; seed 1's run with seed 2's bed in its cache slot: same answer {same} ({a_sum['average_torque_Nmm']} vs {a2['average_torque_Nmm']})"


@probe("edited-run-summary-then-compare-table")
def _(d):
    make_run(d)
    s = json.loads((d / "r" / "summary.json").read_text()); s["average_torque_Nmm"] = 999.0
    (d / "r" / "summary.json").write_text(json.dumps(s))
    c, o = sh(["table", "r"], d)
    return True, f"exit {c} (informational: a user's edit of their own run is theirs): {'999' in o}"


for name, ok, why in results:
    pass
print(f"\n{sum(ok for _, ok, _ in results)} of {len(results)} held")
