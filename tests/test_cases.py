"""Case directories: every shipped case in a smoke configuration, config errors, resume, outputs."""
import os
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from studsim.cli import main
from studsim.config import load_case
from studsim.errors import UserError
from .conftest import series_array

ROOT = Path(__file__).resolve().parents[1]
CASES = ROOT / "cases"
STUDIES = ROOT / "studies"  # the sweeps of the studies (each a sweep.toml with its results/)
SMOKE = ["bed.box_inside_m=0.1", "protocol.start=\"bed-top\"", "studs.ring_radius_m=0.015", "bed.fill_height_m=0.02",
         "solver.settle_steps_min=200", "solver.settle_steps_max=300", "protocol.lower_depth_m=0.006",
         "protocol.lower_speed_m_s=0.05", "protocol.rotation_deg=4", "protocol.rotation_rate_deg_s=50",
         "protocol.push_travel_m=0.01", "studs.mesh_size_m=0.004", "record.plots=false",
         "record.sample_rate_hz=2000"]  # the 3.9 ms smoke push needs it for rows in timeseries.csv


def smoke_args(extra=()):
    out = []
    for s in [*SMOKE, *extra]:
        out += ["--set", s]
    return out


@pytest.mark.parametrize("case", ["infill-rotation", "infill-push-two-stud", "infill-push-three-stud"])
def test_shipped_rigid_case_smoke(case, tmp_path):
    out = tmp_path / "out"
    assert main(["run", str(CASES / case), "--out", str(out), "--quiet", *smoke_args()]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["spheres"] > 100 and s["steps"] > 0
    head = (out / "timeseries.csv").read_text().splitlines()[0]
    assert "torque_z_Nmm" in head and "force_x_N" in head
    if s["kind"] == "rotation":
        assert np.isfinite(s["average_torque_Nmm"]) and s["maximum_torque_Nmm"] >= abs(s["average_torque_Nmm"])
        ts = np.genfromtxt(out / "timeseries.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
        rot = ts[ts["phase"] == ts["phase"].max()]
        assert set(rot["phase_name"]) == {"rotate"} and np.all(np.isnan(rot["resisting_force_N"]))
        y = rot["resisting_torque_filtered_Nmm"]  # recorded every record interval: the first row is one interval in at most
        assert abs(s["rotation_first_sample_torque_Nmm"] - y[0]) <= abs(y[1] - y[0]) + 1e-6
        # the start torque is what the lowering left: its filtered z torque at the end, resisting sense
        low = ts[ts["phase"] == 0]
        tz = low["torque_z_filtered_Nmm"]
        assert abs(s["start_torque_Nmm"] + s["lowering_final_torque_z_Nmm"]) < 1e-9
        assert abs(s["lowering_final_torque_z_Nmm"] - tz[-1]) <= abs(tz[-1] - tz[-2]) + 1e-6
        # the end force from the rows of timeseries.csv: the raw force's mean over the last grain
        # diameter of depth, carried to the end along a line through the last three (this smoke
        # lowers 6 mm, less than one 8 mm diameter: the mean of every row on the line through them)
        d_mm, f = low["depth_mm"], low["resisting_force_N"]
        w = s["lowering_end_force_window_mm"]
        assert w == pytest.approx(2e3 * 0.004)  # the thesis's 4 mm grains: one diameter
        m, t = d_mm >= d_mm[-1] - w, d_mm >= d_mm[-1] - 3 * w
        assert m.sum() >= 2
        slope = np.polyfit(d_mm[t], f[t], 1)[0]
        assert s["lowering_end_force_up_N"] == pytest.approx(f[m].mean() + slope * (d_mm[-1] - d_mm[m].mean()), rel=1e-6)
        from studsim.studies.sweep import start_torque_from_timeseries  # for runs from before the key
        assert start_torque_from_timeseries(out) == y[0]
    else:
        assert s["maximum_force_N"] > 0
        assert "wall travel" in s["phases"][-1]["dt_limited_by"]  # 2.58 m/s sets dt
    assert (out / "config.resolved.toml").exists()
    assert not (tmp_path / "out.partial").exists()


def test_shapes_and_turn(tmp_path):
    for shape in ("wedge", "cross"):
        out = tmp_path / shape
        assert main(["run", str(CASES / "infill-rotation"), "--out", str(out), "--quiet",
                     *smoke_args([f"studs.shape=\"{shape}\"", "studs.turn_deg=30",
                                  "studs.ring_radius_m=0.02"])]) == 0  # wedges 26 mm apart would overlap
        assert json.loads((out / "summary.json").read_text())["shape"] == shape


@pytest.mark.parametrize("sets, match", [
    (["bed.radius=0.004"], "unknown key 'bed.radius' (did you mean 'bed.radius_m'?)"),
    (["bed.radius_m=-0.004"], "'bed.radius_m' = -0.004: must be > 0"),
    (["bed.radius_m=\"big\""], "expected a number"),
    (["studs.shape=\"oval\""], "choose one of"),
    (["protocol.lower_depth_m=0.03"], "deeper than the bed"),
    (["solver.damping=1.5"], "must lie in"),
    (["protocol.start_height_m=0.015"], "the tips would end at or below the floor"),
    (["bed.packing=\"dense\""], "choose one of"),
])
def test_bad_config_one_line_exit_2(sets, match, tmp_path, capsys):
    args = ["run", str(CASES / "infill-rotation"), "--out", str(tmp_path / "o")]
    for s in sets:
        args += ["--set", s]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert match in err and len(err.splitlines()) == 1 and "Traceback" not in err


def test_packing_file_errors_name_the_file_and_key(tmp_path, capsys):
    args = ["run", str(CASES / "infill-rotation"), "--out", str(tmp_path / "o"), "--set", "bed.packing=\"file\""]
    assert main(args + ["--set", "bed.packing_file=\"nowhere.csv\""]) == 2
    err = capsys.readouterr().err.strip()
    assert "'bed.packing_file' = 'nowhere.csv' (from --set" in err and len(err.splitlines()) == 1
    (tmp_path / "p.csv").write_text("x_m,y_m,z_m,radius_m\n0.2,0,0.01,0.004\n")
    assert main(args + ["--set", f"bed.packing_file=\"{tmp_path / 'p.csv'}\""]) == 2
    err = capsys.readouterr().err.strip()
    assert "does not lie inside the box" in err and str(tmp_path / "p.csv") in err


def test_run_from_a_packing_file(tmp_path):
    """A packing written by one run's engine is the bed of the next (bed.packing = "file")."""
    from dem.packing import cut_pack, save_packing
    from dem.materials import FrictMat
    p, _ = cut_pack((-0.05, -0.05, 0), (0.05, 0.05, 0.02), 0.004, 0.54, 5, FrictMat(3e6, 0.48, 9615.2, 0.66))
    save_packing(tmp_path / "bed.csv", p, 0.004)
    out = tmp_path / "out"
    assert main(["run", str(CASES / "infill-rotation"), "--out", str(out), "--quiet", *smoke_args(
        ["bed.packing=\"file\"", f"bed.packing_file=\"{tmp_path / 'bed.csv'}\""])]) == 0
    s = json.loads((out / "summary.json").read_text())
    # every sphere of the file, less those the studs overlapped where they started (bed-top start)
    assert s["spheres"] + s["spheres_removed_at_start"] == len(p) and s["spheres_removed_at_start"] < 0.05 * len(p)


def test_bad_case_file(tmp_path, capsys):
    (tmp_path / "case.toml").write_text("[bed]\nradius_mm = 4\n")
    assert main(["run", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert str(tmp_path / "case.toml") in err and "radius_mm" in err
    assert main(["run", str(tmp_path / "missing")]) == 2


def test_resolved_config_merges_sets():
    cfg, _ = load_case(CASES / "infill-push-three-stud", ["studs.shape=\"hex\"", "materials.infill.density_kg_m3=15220"])
    assert cfg["protocol"]["push_direction"] == "three-stud" and cfg["studs"]["shape"] == "hex"
    assert cfg["materials"]["infill"]["density_kg_m3"] == 15220.0
    with pytest.raises(UserError):
        load_case(CASES / "infill-rotation", ["bogus"])


def test_no_overwrite_without_force(tmp_path, capsys):
    out = tmp_path / "o"
    args = ["run", str(CASES / "infill-rotation"), "--out", str(out), "--quiet", *smoke_args()]
    assert main(args) == 0
    first = (out / "summary.json").read_text()
    assert main(args) == 2
    assert "--force" in capsys.readouterr().err
    assert (out / "summary.json").read_text() == first


def test_killed_run_resumes_to_the_same_time_series(tmp_path):
    """A real SIGKILL mid-run leaves the earlier outputs whole; --resume ends where an
    uninterrupted run ends, to the bit."""
    extra = ["solver.chunk_steps=40", "record.checkpoint_interval_s=0.001", "solver.threads=1",
             "protocol.rotation_deg=8"]
    ref = tmp_path / "ref"
    assert main(["run", str(CASES / "infill-rotation"), "--out", str(ref), "--quiet", *smoke_args(extra)]) == 0
    out = tmp_path / "killed"
    # an earlier finished run in the same folder must survive the kill
    assert main(["run", str(CASES / "infill-rotation"), "--out", str(out), "--quiet", *smoke_args()]) == 0
    earlier = (out / "summary.json").read_text()
    cmd = [sys.executable, "-m", "studsim", "run", str(CASES / "infill-rotation"), "--out", str(out),
           "--quiet", "--force", *smoke_args(extra)]
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ckpt = tmp_path / "killed.partial" / "checkpoint.npz"
    t0 = time.time()
    while time.time() - t0 < 120:
        if ckpt.exists() and p.poll() is None:
            d = np.load(ckpt)
            if d["meta"][2] >= 1:  # into the rotation
                break
        if p.poll() is not None:
            break
        time.sleep(0.05)
    assert p.poll() is None, "the run finished before it could be killed"
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert (out / "summary.json").read_text() == earlier  # earlier outputs whole
    wall_before = float(np.load(ckpt)["meta"][6])  # the killed call's wall time so far
    assert wall_before > 0.0
    # the same checkpoint in the oldest layout (format 1: the scene's arrays under the runner's
    # names, before the pair rows: shear force and normal apart)
    import shutil
    legacy = tmp_path / "legacy"
    shutil.copytree(tmp_path / "killed.partial", tmp_path / "legacy.partial")
    d = dict(np.load(tmp_path / "legacy.partial" / "checkpoint.npz"))
    assert int(d.pop("checkpoint_format")) == 3
    d.pop("checksum"), d.pop("driver_state_sha256")
    v1 = {k: v for k, v in d.items() if not k.startswith("scene.")}
    for k, v in d.items():
        if k.startswith("scene."):
            name = k[len("scene."):]
            if name in ("pos", "vel", "angvel", "radius", "mat", "blocked", "lost", "wall_R", "wall_t", "wall_p",
                        "wall_v", "wall_w", "u", "du"):
                v1[f"scene_{name}"] = v
            elif name.startswith(("pairs_", "slots_")):
                v1[name] = v
    c = v1.pop("pairs_c")
    v1["pairs_fs"], v1["pairs_n"] = c[:, 0:3].copy(), c[:, 3:6].copy()
    np.savez(tmp_path / "legacy.partial" / "checkpoint.npz", **v1)
    assert main(["run", str(CASES / "infill-rotation"), "--out", str(out), "--quiet", "--resume",
                 *smoke_args(extra)]) == 0
    a = series_array(ref / "timeseries.csv")
    b = series_array(out / "timeseries.csv")
    assert a.shape == b.shape
    assert np.array_equal(np.nan_to_num(a[:, 2:]), np.nan_to_num(b[:, 2:]))
    assert json.loads((out / "summary.json").read_text())["wall_time_s"] > wall_before  # counts both calls
    assert main(["run", str(CASES / "infill-rotation"), "--out", str(legacy), "--quiet", "--resume",
                 *smoke_args(extra)]) == 0
    b2 = series_array(legacy / "timeseries.csv")
    assert np.array_equal(np.nan_to_num(a[:, 2:]), np.nan_to_num(b2[:, 2:]))
    assert json.loads((legacy / "summary.json").read_text())["wall_time_s"] > wall_before  # it resumed


def test_angle_of_repose_smoke(tmp_path):
    out = tmp_path / "aor"
    assert main(["run", str(CASES / "angle-of-repose"), "--out", str(out), "--quiet", "--set", "repose.spheres=80",
                 "--set", "repose.max_steps=1500", "--set", "record.plots=false"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert 0 < s["angle_of_repose_deg"] < 90 and s["lab_angles_deg"] == [38.8, 38.1, 37.2]


def test_a_funnel_run_says_why_its_pile_stands_below_the_outlet():
    """A pour that never reached the outlet needs more spheres; a pile that reached it and
    slumped once the funnel was emptied does not, and the remark must not ask for them."""
    from studsim.cli import repose_remark
    assert repose_remark({"pile_reached_outlet": True, "touched_outlet_at_s": 7.0}) == ""
    assert "pour more spheres" in repose_remark({"pile_reached_outlet": False, "touched_outlet_at_s": None})
    slumped = repose_remark({"pile_reached_outlet": False, "touched_outlet_at_s": 7.4})
    assert "slumped" in slumped and "pour more" not in slumped


def test_repose_angle_of_a_known_cone():
    from studsim.repose_run import measure_angle, pile_cluster
    # spheres on a cone of 38 mm height and 95 mm base: the tangent-line method gives atan(2H/D)
    r = 2e-3
    pts = []
    for z in np.arange(r, 0.038 - r, 2 * r):
        R = (0.038 - z - r) / 0.038 * 0.0475 - r
        for ang in np.linspace(0, 2 * np.pi, 24, endpoint=False):
            pts.append([max(R, 0) * np.cos(ang), max(R, 0) * np.sin(ang), z])
    pts = np.array(pts)
    rad = np.full(len(pts), r)
    ang, h, d = measure_angle(pts, rad, np.arange(len(pts)))
    widest = np.abs(pts[:, 0]).max() + r
    assert d == pytest.approx(2 * widest, rel=1e-9)
    assert h == pytest.approx(pts[:, 2].max() + r)
    assert ang == pytest.approx(np.degrees(np.arctan2(2 * h, d)))
    # the cluster of a pile with one stray sphere leaves the stray out
    pi, pj = np.array([0, 1]), np.array([1, 2])
    members = pile_cluster(np.array([[0, 0, r], [2 * r, 0, r], [4 * r, 0, r], [0.1, 0, r]]), np.full(4, r),
                           pi, pj, np.array([1, 1], np.uint8))
    assert set(members.tolist()) == {0, 1, 2}


@pytest.mark.parametrize("slope_deg", [30.0, 38.0, 45.0])
def test_flank_angle_of_a_known_cone(slope_deg):
    from studsim.repose_run import flank_angle, measure_angle
    # spheres filling a cone truncated by an 8 mm outlet 38 mm up: the flank fit finds the
    # slope, which the tangent-line method (the lab's) underestimates by the outlet's width
    rng = np.random.default_rng(3)
    r, H, th = 1e-3, 0.038, np.radians(slope_deg)
    R0 = 0.008 + H / np.tan(th)
    p = rng.uniform([-R0, -R0, r], [R0, R0, H], (120000, 3))
    surface = np.minimum(H, (R0 - np.hypot(p[:, 0], p[:, 1])) * np.tan(th))
    p = p[p[:, 2] + r <= surface]
    rad = np.full(len(p), r)
    flank, pts = flank_angle(p, rad, np.arange(len(p)))
    assert flank == pytest.approx(slope_deg, abs=1.0) and len(pts) >= 3
    lab, h, d = measure_angle(p, rad, np.arange(len(p)))
    assert lab < slope_deg - 1.0
    assert np.degrees(np.arctan2(h, d / 2 - 0.008)) == pytest.approx(slope_deg, abs=2.5)


def test_funnel_pour_starts_inside_the_funnel(tmp_path):
    # every sphere starts above the funnel and inside its top circle; a sieve-curve bed pours
    out = tmp_path / "aor"
    assert main(["run", str(CASES / "angle-of-repose"), "--out", str(out), "--quiet", "--set", "repose.spheres=60",
                 "--set", "repose.max_steps=20", "--set", "record.plots=false",
                 "--set", 'bed.size_distribution="table-3.1"', "--set", "bed.coarse_graining=4"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["grains"]["distribution"] == "table-3.1" and s["spheres_lost"] == 0
    sp = np.genfromtxt(out / "spheres.csv", delimiter=",", names=True)
    cfg = load_case(CASES / "angle-of-repose")[0]["repose"]
    top_z = cfg["pile_height_m"] + cfg["funnel_height_m"]
    assert np.all(sp["z_m"] - sp["radius_m"] > top_z - 0.002)  # 20 steps: a fall of under 1 mm
    assert np.all(np.hypot(sp["x_m"], sp["y_m"]) + sp["radius_m"] < cfg["funnel_top_radius_m"])
    assert len(np.unique(sp["radius_m"])) > 10


def test_rolling_calibration_interpolates_between_the_bracketing_values():
    from studsim.studies.calibrate import LAB_ANGLE_DEG, rolling_from_runs
    angles = {0.1: [30.0, 31.0], 0.2: [36.0, 38.0], 0.3: [40.0, 41.0]}
    runs = [{"rolling_friction": mu, "seed": k + 1, "flank_angle_deg": a, "angle_of_repose_deg": a - 3.0}
            for mu, v in angles.items() for k, a in enumerate(v)]
    r = rolling_from_runs(runs)
    assert LAB_ANGLE_DEG == pytest.approx(38.0333, abs=1e-3)
    f = (LAB_ANGLE_DEG - 37.0) / (40.5 - 37.0)
    assert r["bracket"] == [0.2, 0.3] and r["rolling_friction"] == pytest.approx(0.2 + 0.1 * f)
    se_lo, se_hi = np.std([36, 38], ddof=1) / np.sqrt(2), np.std([40, 41], ddof=1) / np.sqrt(2)
    assert r["rolling_friction_se"] == pytest.approx(np.hypot((1 - f) * se_lo, f * se_hi) / 35.0)
    # the lab's tangent-line angle runs 3 deg lower here: no value reaches the lab's, so none
    assert rolling_from_runs(runs, metric="lab")["rolling_friction"] is None
    assert rolling_from_runs(runs, metric="lab", target_deg=35.0)["bracket"] == [0.2, 0.3]
    assert rolling_from_runs(runs, target_deg=45.0)["rolling_friction"] is None


def test_calibrate_rolling_refuses_a_stud_case(tmp_path, capsys):
    args = ["calibrate", str(CASES / "infill-rotation"), "--repose", str(CASES / "infill-rotation"),
            "--rolling", "0.1,0.2", "--out", str(tmp_path), "--quiet"]
    assert main(args) == 2
    assert "protocol.kind" in capsys.readouterr().err
    # a coefficient out of range is named before any run
    bad = ["calibrate", str(CASES / "infill-rotation"), "--repose", str(CASES / "angle-of-repose"),
           "--rolling", "0.1,1.5", "--out", str(tmp_path), "--quiet"]
    assert main(bad) == 2
    assert "rolling_friction" in capsys.readouterr().err and not any(tmp_path.iterdir())


def test_calibrate_smoke(tmp_path):
    args = ["calibrate", str(CASES / "infill-rotation"), "--densities", "1522,15220", "--target", "5",
            "--target-max", "20", "--out", str(tmp_path / "cal"), "--quiet"]
    for s in SMOKE:
        args += ["--set", s]
    assert main(args) == 0
    r = json.loads((tmp_path / "cal" / "calibration.json").read_text())
    m = r["means"]
    a1, a2 = m["1522.0"]["average_torque_Nmm"], m["15220.0"]["average_torque_Nmm"]
    # the density found reproduces the target on the line through the two runs
    rho = r["density_for_average_kg_m3"]
    assert a1 + (rho - 1522) * (a2 - a1) / (15220 - 1522) == pytest.approx(5.0)
    assert (tmp_path / "cal" / "calibration.png").exists()


def test_lab_command(tmp_path, capsys):
    from tests.test_postprocess import _write_specimen
    rng = np.random.default_rng(2)
    for k in range(3):
        _write_specimen(tmp_path / "d17" / f"r{k}" / "specimen.dat", 0.1 * k, 40.0, 150.0 + 3 * k, rng)
        _write_specimen(tmp_path / "d19" / f"r{k}" / "specimen.dat", 0.1 * k, 40.0, 250.0 + 3 * k, rng)
    assert main(["lab", str(tmp_path / "d17"), "--compare", str(tmp_path / "d19"), "--out", str(tmp_path / "o")]) == 0
    s = json.loads((tmp_path / "o" / "lab_summary.json").read_text())
    assert s["repeats"] == 3 and s["compare"]["t_test"]["maximum"]["p"] < 0.01
    assert main(["lab", str(tmp_path / "nothing")]) == 2


def test_light_contact_start_touches_without_overlap(tmp_path):
    from studsim.config import load_case
    from studsim.runner import make_driver
    from studsim.scene_build import STEEL, build_bed, light_contact
    cfg, _ = load_case(CASES / "infill-rotation", SMOKE)
    scene, top, _, _ = build_bed(cfg)
    w = make_driver(cfg).add_walls(scene, STEEL, top)
    shift = light_contact(scene, w, top, tol_m=1e-7)
    assert shift >= 0 and not scene.wall_touches_spheres(w)
    scene.move_wall(w, (0, 0, -2e-7))
    assert scene.wall_touches_spheres(w)
    out = tmp_path / "lc"
    assert main(["run", str(CASES / "infill-rotation"), "--out", str(out), "--quiet",
                 *smoke_args(['protocol.start="light-contact"'])]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["start"] == "light-contact" and s["tip_start_m"] >= s["bed_top_m"]


@pytest.mark.parametrize("case", sorted(p.parent.name for p in CASES.glob("*/case.toml")))
def test_every_shipped_case_passes_its_checks(case):
    from studsim.preflight import check
    cfg, path = load_case(CASES / case)
    check(cfg, str(path))


#: what a resumed run reports differently by nature: the wall time, threads, the machine, the bed cache
_RUN_ENVIRONMENT = ("wall_time_s", "wall_s", "engine.", "threads", "host", "version", "git_commit", "started", "case",
                    "bed_from_cache")


@pytest.mark.parametrize("where", ["end-of-lowering", "rotation"])
def test_a_resumed_run_reports_the_same_summary(tmp_path, where):
    """Killed right after the checkpoint that closes the lowering (the pinch measure is taken
    there: a SIGKILL at the checkpoint), or stopped at a checkpoint inside the rotation (the
    wall has turned: its reach is taken from its own frame), then resumed: every figure of
    summary.json as the uninterrupted run's, to the bit."""
    from studsim.runner import run as run_case
    extra = ["solver.chunk_steps=468", "record.checkpoint_interval_s=1e-6", "solver.threads=1",
             "protocol.rotation_deg=8"]  # the smoke lowering is 468 steps: its first checkpoint closes it
    if where == "rotation":  # and the field exports (their displacements from the motion's start positions)
        extra.append("record.field_interval_s=0.03")
    ref, out = tmp_path / "ref", tmp_path / "r"
    assert main(["run", str(CASES / "infill-rotation"), "--out", str(ref), "--quiet", *smoke_args(extra)]) == 0
    if where == "end-of-lowering":
        cmd = [sys.executable, "-m", "studsim", "run", str(CASES / "infill-rotation"), "--out", str(out), "--quiet",
               *smoke_args(extra)]
        p = subprocess.run(cmd, cwd=ROOT, env={**os.environ, "STUDSIM_CRASH_AT": "checkpoint:written"},
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        assert p.returncode == -signal.SIGKILL
    else:
        cfg, _ = load_case(CASES / "infill-rotation", smoke_args(extra)[1::2])
        assert run_case(cfg, out=out, progress=False, stop_after_steps=600) is None
    meta = np.load(tmp_path / "r.partial" / "checkpoint.npz")["meta"]
    assert (int(meta[2]), int(meta[3])) == ((0, 468) if where == "end-of-lowering" else (1, 132))
    assert main(["run", str(CASES / "infill-rotation"), "--out", str(out), "--quiet", "--resume",
                 *smoke_args(extra)]) == 0
    from studsim.tables import flatten
    a = flatten(json.loads((ref / "summary.json").read_text()))
    b = flatten(json.loads((out / "summary.json").read_text()))
    keep = [k for k in a if not any(k.startswith(e) or k.endswith(e) for e in _RUN_ENVIRONMENT)]
    assert a["pinch_max_overlap_fraction"] is not None and a["pinch_max_overlap_fraction"] > 0
    assert {k: b.get(k) for k in keep} == {k: a[k] for k in keep}
    if where != "rotation":
        return
    frames = sorted(p.relative_to(ref) for p in (ref / "fields").rglob("*") if p.is_file())
    assert len(frames) > 10 and frames == sorted(p.relative_to(out) for p in (out / "fields").rglob("*") if p.is_file())
    assert [f for f in frames if (ref / f).read_bytes() != (out / f).read_bytes()] == []


def test_field_frames_leave_every_figure_as_it_is(tmp_path):
    """The output-only keys (``studsim.studies.sweep.OUTPUT_ONLY_KEYS``) do not change the
    physics: a run writing field frames (each frame ends a chunk) and a contact network reports
    every figure of summary.json as the same run without them, to the bit (what lets a sweep
    reuse a run that differs from its own only there)."""
    from studsim.studies.sweep import OUTPUT_ONLY_KEYS
    from studsim.tables import flatten
    assert "field_interval_s" in OUTPUT_ONLY_KEYS
    base = ["solver.chunk_steps=468", "solver.threads=1", "protocol.rotation_deg=8"]
    sums = []
    for name, extra in (("plain", ["record.field_interval_s=0"]),
                        ("fields", ["record.field_interval_s=0.0107", "record.contact_network=true"])):
        out = tmp_path / name
        assert main(["run", str(CASES / "infill-rotation"), "--out", str(out), "--quiet",
                     *smoke_args(base + extra)]) == 0
        sums.append(flatten(json.loads((out / "summary.json").read_text())))
    assert len(list((tmp_path / "fields" / "fields").glob("particles_*.vtp"))) >= 3
    a, b = sums
    keep = [k for k in a if not any(k.startswith(e) or k.endswith(e) for e in _RUN_ENVIRONMENT)]
    assert {k: b.get(k) for k in keep} == {k: a[k] for k in keep}


def test_a_placed_approach_skips_only_the_travel_through_air(tmp_path):
    """``protocol.approach = "placed"``: the tips start where the lowering from the start height
    would first bring them onto a grain, touching none, and the lowering goes on from there to
    the same end height as the lowered approach, with as many fewer steps as the travel skipped."""
    height = ['protocol.start="height"', "protocol.start_height_m=0.03", "protocol.lower_depth_m=0.019",
              "protocol.kind=\"rotation\"", "protocol.rotation_deg=1"]
    runs = {}
    for approach in ("lowered", "placed"):
        out = tmp_path / approach
        assert main(["run", str(CASES / "infill-rotation"), "--out", str(out), "--quiet",
                     *smoke_args([*height, f'protocol.approach="{approach}"'])]) == 0
        runs[approach] = json.loads((out / "summary.json").read_text())
    low, placed = runs["lowered"], runs["placed"]
    assert low["tip_start_m"] == 0.03 and low["approach_skipped_m"] == 0.0
    skipped = placed["approach_skipped_m"]
    assert skipped > 0.005 and placed["tip_start_m"] == pytest.approx(0.03 - skipped)
    # the placed tips are no lower than the bed's grains let them be: a grain stands at or above the levelled top
    assert placed["tip_start_m"] >= placed["bed_top_m"]
    assert placed["tip_end_m"] == pytest.approx(low["tip_end_m"], abs=1e-12) == pytest.approx(0.03 - 0.019)
    n_low, n_placed = (r["phases"][0]["steps"] for r in (low, placed))
    dt = low["phases"][0]["dt_s"]
    assert n_low - n_placed == pytest.approx(skipped / 0.05 / dt, abs=1)


def test_a_placed_approach_needs_a_start_height(tmp_path, capsys):
    assert main(["run", str(CASES / "infill-rotation"), "--out", str(tmp_path / "o"), "--quiet",
                 *smoke_args(['protocol.approach="placed"'])]) == 2
    err = capsys.readouterr().err
    assert "protocol.approach" in err and "bed-top" in err and not (tmp_path / "o").exists()
