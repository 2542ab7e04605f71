"""Studs from CAD files and stud layouts: a tapered stud written as STL (and as STEP by
gmsh) is read, checked, placed tip down at every position of a layout, and its volume is
reported exactly."""
import json
import math
from pathlib import Path

import meshio
import numpy as np
import pytest

from geometry.stud_files import StudFileError, load_stud, stud_metrics
from studsim.cli import main

from .conftest import needs_gmsh

ROOT = Path(__file__).resolve().parents[1]
CASE = ROOT / "cases" / "infill-rotation"
N_SIDES, R_BASE_MM, R_TIP_MM, H_MM = 48, 8.0, 4.0, 15.0


def polygon_area(r, n=N_SIDES):
    return 0.5 * n * r * r * math.sin(2 * math.pi / n)


def frustum_volume_mm3():
    """A frustum of similar regular n-gons: h/3 (A1 + A2 + sqrt(A1 A2))."""
    a1, a2 = polygon_area(R_BASE_MM), polygon_area(R_TIP_MM)
    return H_MM / 3 * (a1 + a2 + math.sqrt(a1 * a2))


def write_tapered_stud(path, tip_up=True, open_surface=False, scale=1.0, shift=(3.0, -2.0, 5.0)):
    """A tapered stud as a CAD tool exports it: millimetres, standing on its base (tip up),
    away from the origin, every facet with its own vertices (STL)."""
    a = 2 * np.pi * np.arange(N_SIDES) / N_SIDES
    ring = lambda r, z: np.column_stack([r * np.cos(a), r * np.sin(a), np.full(N_SIDES, z)])  # noqa: E731
    base, tip = (ring(R_BASE_MM, 0.0), ring(R_TIP_MM, H_MM)) if tip_up else (ring(R_BASE_MM, H_MM), ring(R_TIP_MM, 0))
    pts = np.vstack([base, tip, [[0, 0, base[0, 2]], [0, 0, tip[0, 2]]]])
    cb, ct = 2 * N_SIDES, 2 * N_SIDES + 1
    tris = []
    for i in range(N_SIDES):
        j = (i + 1) % N_SIDES
        tris += [[i, j, N_SIDES + j], [i, N_SIDES + j, N_SIDES + i], [cb, j, i]]
        if not open_surface:
            tris.append([ct, N_SIDES + i, N_SIDES + j])
    tris = np.array(tris)
    soup = (pts[tris.ravel()] * scale + np.asarray(shift)).reshape(-1, 3)
    meshio.write(path, meshio.Mesh(soup, [("triangle", np.arange(len(soup)).reshape(-1, 3))]), binary=True)
    return path


def test_a_stl_stud_is_read_placed_and_measured(tmp_path):
    import warnings
    f = write_tapered_stud(tmp_path / "stud.stl")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # meshio's overflow warning on a binary STL is not passed on
        m = load_stud(f, "mm", "auto")
    met = stud_metrics(m)
    assert met["volume_mm3"] == pytest.approx(frustum_volume_mm3(), rel=1e-6)  # binary STL: float32
    assert met["height_mm"] == pytest.approx(H_MM, rel=1e-6)
    assert met["tip_area_mm2"] == pytest.approx(polygon_area(R_TIP_MM), rel=1e-6)  # the tip found at z = 0
    assert m.points[:, 2].min() == pytest.approx(0.0, abs=1e-15)
    assert np.allclose(m.points[:, :2].mean(axis=0), 0.0, atol=1e-9)  # the axis through the centroid
    down = load_stud(write_tapered_stud(tmp_path / "down.stl", tip_up=False), "mm", "auto")
    assert stud_metrics(down)["tip_area_mm2"] == pytest.approx(met["tip_area_mm2"], rel=1e-6)
    # stated the wrong way round, the base is the "tip"
    assert stud_metrics(load_stud(f, "mm", "-z"))["tip_area_mm2"] == pytest.approx(polygon_area(R_BASE_MM), rel=1e-6)


@pytest.mark.parametrize("defect, message", [
    ("open", "not a closed surface (48 open edges"),
    ("unit", "is the unit wrong?"),
    ("flat", "encloses no volume"),
    ("format", "unknown format"),
])
def test_broken_stud_files_are_one_line(tmp_path, defect, message):
    if defect == "open":
        f = write_tapered_stud(tmp_path / "s.stl", open_surface=True)
    elif defect == "unit":  # a file in metres read as millimetres
        f = write_tapered_stud(tmp_path / "s.stl", scale=1e-3)
    elif defect == "flat":
        f = write_tapered_stud(tmp_path / "s.stl", scale=1.0)
        m = meshio.read(f)
        m.points[:, 2] = 0.0
        meshio.write(f, m, binary=True)
    else:
        f = tmp_path / "s.xyz"
        f.write_text("0 0 0\n")
    with pytest.raises(StudFileError) as e:
        load_stud(f, "mm", "auto")
    assert message in str(e.value) and "\n" not in str(e.value)


@needs_gmsh
def test_a_step_stud_from_gmsh(tmp_path):
    import gmsh
    gmsh.initialize()
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.occ.addCone(0, 0, 0, 0, 0, H_MM, R_BASE_MM, R_TIP_MM)
        gmsh.model.occ.synchronize()
        gmsh.write(str(tmp_path / "cone.step"))
    finally:
        gmsh.finalize()
    met = stud_metrics(load_stud(tmp_path / "cone.step", "mm", "auto", mesh_size_m=1e-3))
    exact = math.pi * H_MM / 3 * (R_BASE_MM**2 + R_BASE_MM * R_TIP_MM + R_TIP_MM**2)
    assert met["volume_mm3"] == pytest.approx(exact, rel=0.02)  # a curved surface, meshed
    assert met["tip_area_mm2"] == pytest.approx(math.pi * R_TIP_MM**2, rel=0.02)


SMOKE = ["bed.box_inside_m=0.12", "protocol.start=\"bed-top\"", "bed.fill_height_m=0.02",
         "solver.settle_steps_min=200", "solver.settle_steps_max=300", "protocol.lower_depth_m=0.006",
         "protocol.lower_speed_m_s=0.05", "protocol.rotation_deg=4", "protocol.rotation_rate_deg_s=50",
         "record.plots=false", "record.field_interval_s=0"]


def test_a_four_stud_layout_of_a_stl_stud_runs(tmp_path, capsys):
    """The issue's acceptance run: a case from an STL written here, a four-stud layout, a
    smoke rotation, and the summary's reported volume."""
    write_tapered_stud(tmp_path / "my-stud.stl")
    (tmp_path / "layout.csv").write_text("x_m,y_m,turn_deg\n0.025,0,0\n0,0.025,0\n-0.025,0,45\n0,-0.025,0\n")
    (tmp_path / "case.toml").write_text('[studs]\nmesh_file = "my-stud.stl"\nlayout_file = "layout.csv"\n')
    args = ["run", str(tmp_path), "--out", str(tmp_path / "out"), "--quiet"]
    for s in SMOKE:
        args += ["--set", s]
    assert main(args) == 0, capsys.readouterr().err
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    st = s["studs"]
    assert st["count"] == 4 and st["mesh_file"].endswith("my-stud.stl") and s["shape"] == "file:my-stud"
    assert st["volume_mm3"] == pytest.approx(frustum_volume_mm3(), rel=1e-6)
    assert st["layout"][2] == [-0.025, 0.0, 45.0]
    assert np.isfinite(s["average_torque_Nmm"]) and s["seed"] == 1
    # the built-in shapes report the same block
    from studsim.config import load_case
    from studsim.stud_run import studs_summary
    cfg, _ = load_case(CASE)
    ref = studs_summary(cfg)
    assert ref["count"] == 3 and ref["ring_radius_m"] == 0.02
    assert ref["volume_mm3"] == pytest.approx(math.pi * 19.05 / 3 * (9.525**2 + 9.525 * 4.76 + 4.76**2), rel=1e-3)


def test_layout_errors_are_one_line(tmp_path, capsys):
    def run(*sets):
        args = ["run", str(CASE), "--out", str(tmp_path / "o"), "--quiet"]
        for s in sets:
            args += ["--set", s]
        rc = main(args)
        return rc, capsys.readouterr().err.strip()
    rc, err = run("studs.layout=[[0.02, 0], [0.021, 0]]")
    assert rc == 2 and "overlap" in err and "studs.layout" in err and len(err.splitlines()) == 1
    rc, err = run("studs.layout=[[0.2, 0]]")
    assert rc == 2 and "row 1" in err and "does not fit in the box" in err
    rc, err = run("studs.layout=[[0.02]]")
    assert rc == 2 and "expected [x_m, y_m]" in err
    rc, err = run('studs.layout=[[0.02, 0]]', 'coupling.scheme="explicit"')
    assert rc == 2 and "reference bracket" in err


def _rewrite(src, dst, flip=False, shuffle=False, extra_shift=None):
    """The STL ``src`` written again: facets with reversed windings (inward normals),
    in another order, or with a second copy of the body beside the first."""
    m = meshio.read(src)
    cells = m.cells_dict["triangle"].copy()
    pts = m.points.copy()
    if flip:
        cells = cells[:, ::-1]
    if shuffle:
        cells = cells[np.random.default_rng(0).permutation(len(cells))]
    if extra_shift is not None:
        pts = np.vstack([pts, pts + np.asarray(extra_shift)])
        cells = np.vstack([cells, cells + len(m.points)])
    meshio.write(dst, meshio.Mesh(pts, [("triangle", cells)]), binary=True)
    return dst


def test_a_stud_file_gives_the_same_mesh_whatever_its_normals_or_facet_order(tmp_path):
    """Inward normals are reoriented and the facets put in one canonical order: the wall the
    DEM gets, and so a run's every bit, cannot depend on how the file was exported."""
    f = write_tapered_stud(tmp_path / "stud.stl")
    ref = load_stud(f, "mm", "auto")
    for kw in ({"flip": True}, {"shuffle": True}, {"flip": True, "shuffle": True}):
        m = load_stud(_rewrite(f, tmp_path / f"v{len(kw)}{'f' if kw.get('flip') else ''}.stl", **kw), "mm", "auto")
        assert np.array_equal(m.points, ref.points) and np.array_equal(m.triangles, ref.triangles), kw
    from geometry.mesh import enclosed_volume
    assert enclosed_volume(ref.points, ref.triangles) > 0  # outward


def test_a_stud_file_with_two_bodies_is_refused(tmp_path):
    f = write_tapered_stud(tmp_path / "stud.stl")
    two = _rewrite(f, tmp_path / "two.stl", extra_shift=(30.0, 0.0, 0.0))  # a second stud 30 mm beside it
    with pytest.raises(StudFileError) as e:
        load_stud(two, "mm", "auto")
    assert "holds 2 separate bodies" in str(e.value) and "\n" not in str(e.value)


def _inside_frustum_polygon(p_mm, axis_xy_mm, tip_z_mm):
    """Centres certainly inside the tapered 48-gon stud (its inscribed cone), by geometry alone."""
    z = p_mm[:, 2] - tip_z_mm
    r_out = R_TIP_MM + (R_BASE_MM - R_TIP_MM) * z / H_MM
    r_in = r_out * math.cos(math.pi / N_SIDES)
    rho = np.hypot(p_mm[:, 0] - axis_xy_mm[0], p_mm[:, 1] - axis_xy_mm[1])
    return (z > 0) & (z < H_MM) & (rho < r_in)


@pytest.mark.parametrize("stud", ["stl", "cross"])
def test_no_run_starts_with_a_sphere_inside_a_stud(tmp_path, stud):
    """A four-stud layout over a bed of 4 mm grains, tips started at the levelled top: the
    grains that stand above it where the studs come down are removed before the first step
    and counted; afterwards no centre lies inside a stud (checked against the stud's geometry
    for the STL frustum) and no sphere overlaps one (the first step's contacts)."""
    from coupling.driver import KinematicDriver
    from geometry.builders import bracket_surface
    from studsim.config import load_case
    from studsim.scene_build import build_bed, pinch, spheres_in_wall
    from studsim.specs import bracket_spec
    from studsim.stud_run import place_studs
    layout = [[0.02, 0.015, 0], [0.02, -0.015, 0], [-0.02, 0.015, 0], [-0.02, -0.015, 0]]
    sets = [f"studs.layout={layout}", "solver.threads=1", "solver.settle_steps_max=1500"]
    if stud == "stl":
        write_tapered_stud(tmp_path / "s.stl")
        sets.append(f'studs.mesh_file="{tmp_path / "s.stl"}"')
    else:
        sets.append('studs.shape="cross"')
    cfg, _ = load_case(ROOT / "cases" / "quick-rotation", sets)
    probe, top, _, _ = build_bed(cfg)
    driver = KinematicDriver(bracket_surface(bracket_spec(cfg)))
    before = spheres_in_wall(probe, driver.add_walls(probe, 1, top))
    assert before.sum() > 0  # the set-up the check is for: grains above the level under the tips
    scene, _, _, _ = build_bed(cfg)  # the same bed again (a bed is its config's, to the bit)
    n0 = scene.n_spheres
    removed = []
    w, tip = place_studs(scene, cfg, driver, top, removed)
    assert tip == pytest.approx(top) and removed == [int(before.sum())] and scene.n_spheres == n0 - removed[0]
    assert not spheres_in_wall(scene, w).any()
    if stud == "stl":
        for x, y, _ in layout:
            assert not _inside_frustum_polygon(scene.pos * 1e3, (x * 1e3, y * 1e3), tip * 1e3).any()
    scene.set_wall_motion(w, (0.0, 0.0, -0.01), (0.0, 0.0, 0.0))
    scene.run(1)
    assert pinch(scene, w)[0] < 1e-3  # at most the overlap of one step's travel


def test_a_start_below_the_bed_top_is_said(tmp_path, caplog):
    """protocol.start = "height" below the levelled bed top: the run says so (and the grains in
    the studs' place are removed, as at any start)."""
    import logging
    from coupling.driver import KinematicDriver
    from geometry.builders import bracket_surface
    from studsim.config import load_case
    from studsim.scene_build import build_bed, spheres_in_wall
    from studsim.specs import bracket_spec
    from studsim.stud_run import place_studs
    cfg, _ = load_case(ROOT / "cases" / "quick-rotation", ["solver.threads=1", "solver.settle_steps_max=1500"])
    scene, top, _, _ = build_bed(cfg)
    cfg["protocol"]["start"], cfg["protocol"]["start_height_m"] = "height", top - 0.002
    removed = []
    with caplog.at_level(logging.INFO, logger="studsim"):
        w, tip = place_studs(scene, cfg, KinematicDriver(bracket_surface(bracket_spec(cfg))), top, removed)
    assert tip == pytest.approx(top - 0.002) and "below the levelled bed top" in caplog.text
    assert removed[0] > 0 and not spheres_in_wall(scene, w).any()


def test_a_stud_file_from_set_is_found_from_the_folder_one_is_in(tmp_path, monkeypatch):
    """``--set studs.mesh_file=...`` relative to the folder the user is in (then the case
    folder, as a case file's path is); a missing one names both places tried and --set."""
    from studsim.config import load_case
    from studsim.errors import UserError
    work = tmp_path / "work"
    write_tapered_stud((work / "mystud").mkdir(parents=True) or work / "mystud" / "cross.stl")
    monkeypatch.chdir(work)
    cfg, _ = load_case(CASE, ['studs.mesh_file="mystud/cross.stl"'])
    assert cfg["studs"]["mesh_file"] == str((work / "mystud" / "cross.stl").resolve())
    with pytest.raises(UserError) as e:
        load_case(CASE, ['studs.mesh_file="nope.stl"'])
    msg = str(e.value)
    assert "from --set" in msg and str(work / "nope.stl") in msg and str(CASE / "nope.stl") in msg
