"""The DEM-FEM coupling: conservation, the rigid limit, explicit divergence detected where
the implicit scheme converges, the convergence-study CLI."""
import json
from pathlib import Path

import numpy as np
import pytest

from studsim.cli import main
from studsim.config import load_case
from studsim.runner import make_driver
from .conftest import series_array, run_summary

from .conftest import needs_gmsh

ROOT = Path(__file__).resolve().parents[1]
CASE = ROOT / "cases" / "coupled-rotation"
SMOKE = ["bed.box_inside_m=0.1", "protocol.start=\"bed-top\"", "bed.packing=\"grow\"", "bed.packing_fraction=0.5", "studs.ring_radius_m=0.015", "bed.fill_height_m=0.02",
         "solver.settle_steps_min=200", "solver.settle_steps_max=300", "protocol.lower_depth_m=0.006",
         "protocol.lower_speed_m_s=0.05", "protocol.rotation_deg=4", "protocol.rotation_rate_deg_s=50",
         "record.plots=false", "fem.mesh_size_m=0.01", "fem.curvature_points=10", "solver.threads=1",
         'coupling.scheme="implicit"']  # the tests were written for the implicit scheme; explicit ones set it
STIFF = ["fem.stud.young_Pa=1e12", "fem.sole.young_Pa=1e12", "fem.foot.young_Pa=1e12", "fem.foot.poisson=0.3"]


def _run(tmp_path, name, sets):
    cfg, path = load_case(CASE, SMOKE + sets)
    d = make_driver(cfg)
    s = run_summary(cfg, tmp_path / name, force=True, progress=False, driver=d)
    return s, d


@needs_gmsh
def test_conservation_every_coupling_step(tmp_path):
    """Every coupling step: the nodal forces handed to the FEM (averaged over the
    sub-steps) sum to the DEM's mean wall force (lowering steps, where the body frame is the
    world frame), and at the step's last DEM step the barycentric vertex forces give the
    DEM's wall force and torque about the pivot, to round-off."""
    s, d = _run(tmp_path, "c", ['coupling.scheme="explicit"'])
    assert len(d.rows) >= 5
    fmax = max(np.abs(r["dem_force_N"]).max() for r in d.rows)
    for r in d.rows:
        if not np.allclose(r["wall_R"], np.eye(3)):
            continue
        assert np.abs(r["dem_force_N"] - r["fem_force_N"]).max() < 1e-12 * fmax
        f, m, f_dem, m_dem = r["step_check"]
        assert np.abs(f - f_dem).max() <= 1e-12 * max(fmax, 1e-30)
        assert np.abs(m - m_dem).max() <= 1e-9 * max(np.abs(m_dem).max(), 1e-12)
    assert (tmp_path / "c" / "coupling.csv").exists() and (tmp_path / "c" / "fem_fields.csv").exists()
    c = s["coupling"]
    assert c["max_tip_deflection_mm"] > 0 and set(c["peak_von_mises_MPa"]) >= {"stud_0", "sole", "foot"}
    # a sweep's row carries the foot's load as coupling.csv has it
    from studsim.studies.sweep import summary_metrics
    row = summary_metrics(s)
    t = np.genfromtxt(tmp_path / "c" / "coupling.csv", delimiter=",", names=True)
    foot = np.column_stack([t[f"foot_force_{a}_N"] for a in "xyz"])
    assert row["max_foot_force_N"] == pytest.approx(np.linalg.norm(foot, axis=1).max(), rel=1e-9)
    assert row["max_foot_moment_z_Nmm"] == pytest.approx(np.abs(t["foot_moment_z_Nmm"]).max(), rel=1e-9)
    assert row["max_foot_force_N"] > 0 and row["coupling_implicit_steps"] == int(t["implicit"].sum())


@needs_gmsh
def test_rigid_limit(tmp_path):
    """E = 1e12 Pa: the coupled torque and force follow the rigid run of the same assembly.
    A DEM run is chaotic (a 1e-20 m change of the wall moves a smoke run's average torque
    by ~2 %), so the comparison is over the lowering's first 400 steps, before round-off
    has grown; over long runs the rigid limit holds in the statistical sense only."""
    _, dr = _run(tmp_path, "rigid", ['coupling.scheme="rigid"'])
    _, ds = _run(tmp_path, "stiff", ['coupling.scheme="explicit"', *STIFF])
    assert ds.rows and max(r["max_u_m"] for r in ds.rows) < 1e-7
    a = series_array(tmp_path / "rigid" / "timeseries.csv")
    b = series_array(tmp_path / "stiff" / "timeseries.csv")
    head = (tmp_path / "rigid" / "timeseries.csv").read_text().splitlines()[0].split(",")
    fz = head.index("force_z_N")
    n = 4  # rows at 200 Hz: 4 x 100 steps
    scale = np.abs(a[:n, fz]).max()
    assert scale > 0
    assert np.abs(a[:n, fz] - b[:n, fz]).max() < 0.01 * scale


@needs_gmsh
def test_explicit_divergence_is_reported_where_implicit_converges(tmp_path, capsys):
    soft = ["fem.foot.young_Pa=1e5", "coupling.n_sub=10"]
    args = ["run", str(CASE), "--out", str(tmp_path / "e"), "--quiet"]
    for s in SMOKE + soft + ['coupling.scheme="explicit"', 'coupling.fallback="none"']:
        args += ["--set", s]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "diverged at coupling step" in err and "implicit" in err
    assert not (tmp_path / "e").exists()  # nothing published
    failed_at = int(err.split("diverged at coupling step ")[1].split()[0])
    s, d = _run(tmp_path, "i", soft + ['coupling.scheme="implicit"'])
    assert np.isfinite(s["average_torque_Nmm"])
    assert s["coupling"]["max_tip_deflection_mm"] < 5.0
    assert s["coupling"]["fallbacks"] == [] and s["coupling"]["implicit_steps"] == s["coupling"]["coupling_steps"]

    # the default fallback: the same explicit run rewinds to where the growth began and goes on
    # implicitly; it ends with the implicit run's number of coupling steps and a bounded answer
    s2, d2 = _run(tmp_path, "f", soft + ['coupling.scheme="explicit"', "coupling.fallback_steps=10"])
    fb = s2["coupling"]["fallbacks"]
    assert fb and fb[0]["diverged_at_step"] == failed_at
    assert failed_at - 5 <= fb[0]["rewound_to_step"] < failed_at
    assert s2["coupling"]["coupling_steps"] == s["coupling"]["coupling_steps"]
    assert s2["coupling"]["max_tip_deflection_mm"] < 5.0 and np.isfinite(s2["average_torque_Nmm"])
    # nothing of the diverging explicit steps is kept.  The two runs are different samples of a
    # chaotic bed (the explicit stretch perturbs the wall), so their torques are compared as
    # magnitudes: a kept divergence grows without bound, a different sample stays within the
    # bed's spread
    peak_i = np.max(np.abs([r["dem_torque_Nm"][2] for r in d.rows]))
    peak_f = np.max(np.abs([r["dem_torque_Nm"][2] for r in d2.rows]))
    assert np.all(np.isfinite([r["wall_R"] for r in d2.rows])) and 0 < peak_f < 3.0 * peak_i
    flag = np.array([r["implicit"] for r in d2.rows])
    # explicit up to the rewind point, then an implicit stretch of fallback_steps (doubling after)
    assert not flag[:fb[0]["rewound_to_step"]].any()
    assert flag[fb[0]["rewound_to_step"]:fb[0]["rewound_to_step"] + 10].all()
    assert s2["coupling"]["implicit_steps"] == flag.sum() >= 10
    t = np.array([r["time_s"] for r in d2.rows])
    assert np.all(np.diff(t) > 0) and np.allclose(t, [r["time_s"] for r in d.rows])  # no step twice, none lost
    head = (tmp_path / "f" / "coupling.csv").read_text().splitlines()[0].split(",")
    assert "implicit" in head
    # the time series has one sample per output interval, none duplicated by the rewind
    a = series_array(tmp_path / "f" / "timeseries.csv")
    b = series_array(tmp_path / "i" / "timeseries.csv")
    assert a.shape == b.shape and np.allclose(a[:, 0], b[:, 0])

    # rewinds reach back into the run loop's earlier chunks (two coupling steps each here):
    # the loop's records and the field frames of the redone steps are replaced, and the run
    # is the same to the bit as with one chunk per phase
    s3, d3 = _run(tmp_path, "c", soft + ['coupling.scheme="explicit"', "coupling.fallback_steps=10",
                                         "solver.chunk_steps=20", "record.field_interval_s=0.01"])
    assert s3["coupling"]["fallbacks"] == fb
    for name in ("timeseries.csv", "coupling.csv"):
        assert (tmp_path / "c" / name).read_text() == (tmp_path / "f" / name).read_text()
    from studsim.io.fields import read_pvd
    frames = read_pvd(tmp_path / "c" / "fields" / "particles.pvd")
    times = [t for t, _ in frames]
    assert len(times) >= 5 and np.all(np.diff(times) > 0)
    assert all(f.exists() for _, f in frames)
    on_disk = sorted(p.name for p in (tmp_path / "c" / "fields").glob("particles_*"))
    assert on_disk == sorted(f.name for _, f in frames)  # no stale frame left behind


@needs_gmsh
def test_implicit_agrees_with_explicit_where_both_converge(tmp_path):
    """Default materials, where the explicit scheme is stable: the implicit answer (each step
    iterated to coupling.tolerance) agrees with the explicit one (lagging one coupling step).

    The DEM is chaotic: over a coupling step (25 ms here) round-off grows to a different
    packing, and whether a sphere jams under the bracket during the fast smoke lowering is a
    coin toss (a jammed run starts the rotation at ~130 N mm, an unjammed one at ~2), so the
    torque and the per-step extremes of two runs agree only in the statistical sense.  What
    the coupling sets is checked where chaos has not grown (the first coupling step, from the
    same packing) and as the run's mean elastic response, which averages over the events."""
    se, de = _run(tmp_path, "e", ['coupling.scheme="explicit"'])
    si, di = _run(tmp_path, "i", ['coupling.scheme="implicit"'])
    assert se["coupling"]["fallbacks"] == [] and si["coupling"]["iterations_mean"] > 1.0
    assert len(de.rows) == len(di.rows) >= 8
    tip_e = np.array([np.linalg.norm(r["tip_m"], axis=1).mean() for r in de.rows])
    tip_i = np.array([np.linalg.norm(r["tip_m"], axis=1).mean() for r in di.rows])
    foot_e = np.array([np.linalg.norm(r["foot_force_N"]) for r in de.rows])
    foot_i = np.array([np.linalg.norm(r["foot_force_N"]) for r in di.rows])
    assert tip_i[0] > 0 and foot_i[0] > 0
    # first coupling step, from the same packing: the explicit lag is the only difference.  The
    # explicit step's stud has not yet yielded to its load, so it carries more force and deflects
    # more, by about the loop gain C dF/du (0.04-0.05 on these beds: 13.7 against 13.2 N over
    # 33 um of tip deflection); how many grains the tips meet in that step sets it, so the bound
    # is the loop gain's order, well below the explicit scheme's stability limit of 1
    assert abs(tip_e[0] - tip_i[0]) < 0.15 * tip_i[0]
    assert abs(foot_e[0] - foot_i[0]) < 0.15 * foot_i[0]
    # the first coupling steps, before round-off has grown into another packing: step by step
    for k in range(1, 5):
        assert abs(tip_e[k] - tip_i[k]) < 0.15 * tip_i[k], k
    # over the run: the mean elastic response, of one sample each (a grain that leaves a tip in
    # one run and not in the other, as at the last two steps of seed 1, moves it by a fifth)
    assert abs(tip_e.mean() - tip_i.mean()) < 0.3 * tip_i.mean()
    assert abs(foot_e.mean() - foot_i.mean()) < 0.3 * foot_i.mean()


@needs_gmsh
def test_convergence_study_writes_table(tmp_path):
    args = ["convergence", str(CASE), "--vary", "coupling.n_sub=25,50", "--out", str(tmp_path), "--quiet"]
    for s in SMOKE + ['coupling.scheme="explicit"', "protocol.rotation_deg=2"]:
        args += ["--set", s]
    assert main(args) == 0
    md = (tmp_path / "convergence.md").read_text()
    assert "coupling.n_sub" in md and "average_torque_Nmm" in md
    assert (tmp_path / "convergence.csv").read_text().count("\n") == 3
    import csv
    rows = list(csv.DictReader((tmp_path / "convergence.csv").open()))
    # the explicit scheme's fallbacks are counted: each row's are its run's (whether a smoke run
    # falls back at all is chaotic: it depends on round-off in the FEM back-substitutions)
    for r in rows:
        run = json.loads((tmp_path / f"coupling.n_sub={r['coupling.n_sub']}" / "summary.json").read_text())
        assert int(r["fallbacks"]) == len(run["coupling"]["fallbacks"])


@needs_gmsh
def test_convergence_study_with_seed_ensembles(tmp_path):
    """--seeds: each value runs once per seed; a row holds the mean and the sample
    standard deviation of the seeds' own summaries, and the change carries its error."""
    import csv
    args = ["convergence", str(CASE), "--vary", "coupling.n_sub=25,50", "--seeds", "1,2", "--out", str(tmp_path),
            "--quiet"]
    for s in SMOKE + ['coupling.scheme="explicit"', "protocol.rotation_deg=2"]:
        args += ["--set", s]
    assert main(args) == 0
    rows = list(csv.DictReader(open(tmp_path / "convergence.csv")))
    assert [r["coupling.n_sub"] for r in rows] == ["25", "50"] and all(r["seeds"] == "2" for r in rows)
    for r in rows:
        got = [json.loads((tmp_path / f"coupling.n_sub={r['coupling.n_sub']}" / f"seed{s}" / "summary.json")
                          .read_text())["average_torque_Nmm"] for s in (1, 2)]
        assert float(r["average_torque_Nmm"]) == pytest.approx(np.mean(got), rel=1e-12)
        assert float(r["average_torque_Nmm_std"]) == pytest.approx(np.std(got, ddof=1), rel=1e-12)
        assert np.isfinite(float(r["average_torque_Nmm_change_se_percent"]))
    assert "±" in (tmp_path / "convergence.md").read_text()
    assert main(["convergence", str(CASE), "--vary", "coupling.n_sub=25,50", "--seeds", "1,x"]) == 2


@needs_gmsh
def test_static_sphere_on_a_stud_tip_matches_the_fem_alone():
    """One sphere, held fixed, pressed 0.1 mm into stud 0's tip: the implicit coupling
    settles where the contact force and the stud's elastic give agree, and the tip
    displacement the DEM wall has then is the FEM's alone under that force (full solve,
    not the condensed compliance), and the force is the contact law's at the remaining
    overlap."""
    from dem.engine import BLOCK_ALL
    from dem.materials import contact_stiffness
    from dem.scene import Scene
    from studsim.specs import material
    cfg, _ = load_case(CASE, SMOKE + ['coupling.scheme="implicit"', "coupling.n_sub=50", "coupling.max_iterations=40",
                                      "coupling.tolerance=1e-4"])
    d = make_driver(cfg)
    sc = Scene(gravity_m_s2=(0.0, 0.0, 0.0), damping=0.2)
    sc.add_material(material(cfg, "infill"))
    sc.add_material(material(cfg, "steel"))
    z0 = 0.01
    w = d.add_walls(sc, 1, z0)
    tip = d.model.tip_nodes(0)
    c = d.vm.points[tip].mean(axis=0) + np.array([0.0, 0.0, z0])
    r, delta = 0.004, 1e-4
    sc.add_spheres([c - np.array([0.0, 0.0, r - delta])], r, 0, blocked=BLOCK_ALL)
    sc.set_time_step(0.2 * sc.rayleigh_time_step())
    for _ in range(30):
        d.run(sc, w, 50)
    F = d.last_F
    Fz = F[:, 2].sum()
    assert Fz > 0  # the sphere below pushes the stud up
    u_full = d.model.solve(F)
    tip_alone = d.model.tip_deflection(u_full)[0]
    local = np.searchsorted(d.nodes, tip)
    tip_dem = sc.u[sc.wall_vertex_slice(w)][local].mean(axis=0)
    assert tip_dem == pytest.approx(tip_alone, rel=1e-3, abs=1e-3 * abs(tip_alone).max())
    assert 0 < tip_alone[2] < delta  # pushed back, not through
    E = cfg["materials"]["infill"]
    kn, _ = contact_stiffness(E["young_Pa"], r, E["poisson"], cfg["materials"]["steel"]["young_Pa"], r,
                              cfg["materials"]["steel"]["poisson"])
    gap = delta - tip_dem[2]  # the remaining overlap (the tip moved up by tip_dem, the sphere is fixed)
    assert Fz == pytest.approx(kn * gap, rel=0.05)


@needs_gmsh
def test_coupled_run_resumes_to_the_same_time_series(tmp_path):
    """A coupled run stopped mid-way (as a kill leaves it: a checkpoint of the DEM and of
    the coupling state) and resumed ends with the same time series and coupling record."""
    sets = SMOKE + ['coupling.scheme="explicit"', "solver.chunk_steps=100", "record.field_interval_s=0"]
    cfg, path = load_case(CASE, sets)
    ref = run_summary(cfg, tmp_path / "ref", force=True, progress=False, driver=make_driver(cfg))
    # a kill leaves the checkpoint of a finished chunk: stop at one of the uninterrupted run's
    # chunk ends (lowering, then one chunk into the rotation)
    cut = ref["phases"][0]["steps"] + 100
    assert run_summary(cfg, tmp_path / "cut", force=True, progress=False, driver=make_driver(cfg),
                    stop_after_steps=cut) is None
    res = run_summary(cfg, tmp_path / "cut", resume=True, progress=False, driver=make_driver(cfg))
    for name in ("timeseries.csv", "coupling.csv"):
        a = series_array(tmp_path / "ref" / name)
        b = series_array(tmp_path / "cut" / name)
        assert a.shape == b.shape and np.array_equal(np.nan_to_num(a[:, 2:]), np.nan_to_num(b[:, 2:])), name
    assert res["coupling"]["coupling_steps"] == ref["coupling"]["coupling_steps"]


QUICK = ["solver.threads=1", "solver.seed=2", "fem.mesh_size_m=0.01", "fem.curvature_points=10",
         "protocol.rotation_deg=2", "record.plots=false"]


def _quick(tmp_path, scheme):
    cfg, _ = load_case(ROOT / "cases" / "quick-rotation", QUICK + [f'coupling.scheme="{scheme}"'])
    d = make_driver(cfg)
    s = run_summary(cfg, tmp_path / scheme, force=True, progress=False, driver=d)
    return s, d


@needs_gmsh
def test_the_two_coupling_schemes_agree_on_the_quick_case(tmp_path):
    """The quick case coupled, seed 2 (a coarse FEM mesh, 2 degrees of rotation): the bed that
    once started with grains inside a stud, where the implicit scheme found the stud bent
    2.1 mm around them (the fixed point of a wall pushed out by a sphere behind its face:
    1029 N mm against 12 for the explicit scheme).  With the clean start both schemes meet
    the same loads: the first loaded coupling step agrees to the explicit scheme's lag (the
    loop gain's order, as in the smoke test above), the run's largest and mean tip
    deflections to 15 %."""
    se, de = _quick(tmp_path, "explicit")
    si, di = _quick(tmp_path, "implicit")
    tip_e = np.array([np.linalg.norm(r["tip_m"], axis=1).max() for r in de.rows])
    tip_i = np.array([np.linalg.norm(r["tip_m"], axis=1).max() for r in di.rows])
    assert se["spheres_removed_at_start"] == si["spheres_removed_at_start"] > 0
    assert len(tip_e) == len(tip_i) >= 10
    k = int(np.argmax(tip_i > 0))
    assert tip_i[k] > 0 and abs(tip_e[k] - tip_i[k]) < 0.15 * tip_i[k]
    assert abs(tip_e.max() - tip_i.max()) < 0.15 * tip_i.max()
    assert abs(tip_e.mean() - tip_i.mean()) < 0.15 * tip_i.mean()
    assert tip_i.max() < 1e-3  # well under a millimetre (the defect gave 2.3 mm)



@needs_gmsh
def test_coupled_outputs_run_on_the_motions_clock(tmp_path):
    """coupling.csv and fem_fields.csv count time from the start of the driven motion, as
    timeseries.csv does (not from the start of settling)."""
    s, d = _run(tmp_path, "clock", ['coupling.scheme="explicit"'])
    out = tmp_path / "clock"
    cp = np.genfromtxt(out / "coupling.csv", delimiter=",", names=True)
    ts = np.genfromtxt(out / "timeseries.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    dt = s["phases"][0]["dt_s"]
    n_sub = s["coupling"]["n_sub"]
    assert 0 < cp["time_s"][0] <= n_sub * dt * (1 + 1e-9)
    assert abs(cp["time_s"][-1] - ts["time_s"][-1]) <= n_sub * dt
    ff = np.genfromtxt(out / "fem_fields.csv", delimiter=",", names=True)
    assert np.all(np.atleast_1d(ff["time_s"]) <= ts["time_s"][-1] + 1e-9) and np.atleast_1d(ff["time_s"])[0] > 0
    assert all(g["time_s"] >= 0 for g in s["coupling"]["loop_gain"])
    # its figure: on that clock, the phases marked, moment and force on axes of their own
    from studsim.io.plots import coupling_figure
    cols = {n: cp[n] for n in cp.dtype.names}
    fc = {n: np.atleast_1d(ff[n]) for n in ff.dtype.names}
    coupling_figure(tmp_path / "c.png", cols, fc, s)
    assert (tmp_path / "c.png").stat().st_size > 10000
