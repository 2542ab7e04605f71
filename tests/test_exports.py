"""Field exports read back with what was written; off-screen renders are not blank and
show the studs; thesis-style plots from run folders."""
import json
from pathlib import Path

import numpy as np
import pytest

from studsim.cli import main
from studsim.io.fields import read_pvd

from .conftest import needs_gmsh
from .test_coupling import CASE, SMOKE

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def coupled_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("fields") / "run"
    args = ["run", str(CASE), "--out", str(out), "--quiet"]
    for s in SMOKE + ['coupling.scheme="explicit"', "record.field_interval_s=0.02", "record.contact_network=true"]:
        args += ["--set", s]
    assert main(args) == 0
    return out


@needs_gmsh
def test_exports_read_back(coupled_run):
    import pyvista as pv
    s = json.loads((coupled_run / "summary.json").read_text())
    f = coupled_run / "fields"
    parts = read_pvd(f / "particles.pvd")
    assert len(parts) >= 3
    times = [t for t, _ in parts]
    assert times[0] == 0.0 and np.all(np.diff(times) > 0)
    assert times[-1] == pytest.approx(s["simulated_s"], rel=1e-6)  # the final state is a frame
    first = pv.read(parts[0][1])
    last = pv.read(parts[-1][1])
    assert first.n_points == last.n_points == s["spheres"]
    for name in ("radius_m", "velocity_m_s", "angular_velocity_rad_s", "force_N", "contacts", "displacement_m"):
        assert name in last.point_data
    assert np.abs(first["displacement_m"]).max() == 0.0 and np.abs(last["displacement_m"]).max() > 0
    assert last["contacts"].max() > 0
    walls = read_pvd(f / "walls.pvd")
    assert [t for t, _ in walls] == times
    w = pv.read(walls[-1][1])
    assert w.n_cells > 0 and {"pressure_Pa", "shear_traction_Pa", "wall_id"} <= set(w.cell_data)
    assert w["pressure_Pa"].max() > 0  # infill pushes on the studs
    from geometry.builders import box_surface
    box = pv.read(f / "walls_static.vtu")  # the box, written once
    assert box.n_cells == len(box_surface(0.1, 0.05).triangles)
    net = pv.read(read_pvd(f / "contacts.pvd")[-1][1])
    assert net.n_cells > 0 and net["normal_force_N"].max() > 0
    fem = read_pvd(f / "fem.pvd")
    g = pv.read(fem[-1][1])
    assert {"strain", "stress_Pa", "von_mises_Pa", "region"} <= set(g.cell_data)
    assert g["stress_Pa"].shape[1] == 9 and g["displacement_m"].shape == (g.n_points, 3)
    assert set(np.unique(g["region"])) == {0, 1, 2, 3, 4}


@needs_gmsh
def test_offscreen_render_is_not_blank_and_shows_studs(coupled_run):
    from PIL import Image

    from studsim.io.render import STUD_RGB
    assert main(["render", str(coupled_run), "--frames", "2", "--size", "320,240"]) == 0
    r = coupled_run / "render"
    for preset in ("studs-below", "section", "fem-stress"):
        img = np.asarray(Image.open(r / f"{preset}_00001.png").convert("RGB")).astype(float)
        assert img.shape == (240, 320, 3)
        assert img.std() > 10.0, preset
    assert (r / "studs-below.gif").exists()
    img = np.asarray(Image.open(r / "studs-below_00001.png").convert("RGB")).astype(int)
    red = (img[..., 0] > 120) & (img[..., 1] < 80) & (img[..., 2] < 80)
    assert red.mean() > 0.01  # the studs, drawn in STUD_RGB, cover part of the image
    assert STUD_RGB[0] > STUD_RGB[1]


def test_render_refuses_a_run_without_fields(tmp_path, capsys):
    assert main(["render", str(tmp_path)]) == 2
    assert "no fields/walls.pvd" in capsys.readouterr().err


@needs_gmsh
def test_thesis_plots_from_runs(coupled_run, tmp_path):
    ref = tmp_path / "lab.csv"
    t = np.linspace(0, 0.1, 20)
    np.savetxt(ref, np.column_stack([t, 100 * t]), delimiter=",", header="time_s,torque_Nmm", comments="")
    # a second "shape": the same run relabelled, to exercise the bar chart
    other = tmp_path / "square"
    other.mkdir()
    s = json.loads((coupled_run / "summary.json").read_text())
    s["shape"] = "square"
    s["average_torque_Nmm"] *= 1.5
    (other / "summary.json").write_text(json.dumps(s))
    (other / "timeseries.csv").write_text((coupled_run / "timeseries.csv").read_text())
    assert main(["plot", str(coupled_run), str(other), "--reference", str(ref), "--out", str(tmp_path / "p")]) == 0
    assert (tmp_path / "p" / "timeseries.png").exists() and (tmp_path / "p" / "shapes.png").exists()
    rows = (tmp_path / "p" / "shapes.csv").read_text().splitlines()
    assert rows[2].startswith("square") and "50.0" in rows[2]
