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
    f = write_tapered_stud(tmp_path / "stud.stl")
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
