"""The LAMMPS input of the side-by-side benchmark says what studsim's scene says: the same
spheres, and Yade's stiffnesses and friction as the scene's own material table gives them
(runs LAMMPS itself only where it is installed)."""
import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("lammps_peer", ROOT / "benchmarks" / "lammps_peer.py")
lp = importlib.util.module_from_spec(spec)
spec.loader.exec_module(lp)


def _bed(n=40, r=1e-3):
    from dem.materials import RUBBER, STEEL
    from dem.scene import Scene
    from geometry.builders import box_surface
    rng = np.random.default_rng(3)
    pts = np.column_stack([rng.uniform(-0.02, 0.02, n), rng.uniform(-0.02, 0.02, n), r + 2.5 * r * np.arange(n)])
    s = Scene(damping=0.2, skin_fraction=0.3)
    mr, ms = s.add_material(RUBBER), s.add_material(STEEL)
    s.add_wall(box_surface(), ms, name="box")
    s.add_spheres(pts, r, mr)
    s.set_time_step(0.2 * s.rayleigh_time_step())
    return s


def test_the_input_carries_the_scene_and_yade_stiffnesses(tmp_path):
    s = _bed()
    inp = lp.write_inputs(s, tmp_path, steps=50)
    text = inp.read_text()
    c = lp.scene_constants(s)
    # one material, one radius: kn = E r, ks = (ks/kn) kn; a facet counts as radius 2 r, so
    # on 200 GPa steel kn -> 2 E r (Yade 2023.02a measured 23999.82 N/m for 4 mm spheres)
    assert c["kn_N_m"] == pytest.approx(3e6 * 1e-3)
    assert c["ks_N_m"] == pytest.approx(0.48 * 3e6 * 1e-3)
    assert c["kn_wall_N_m"] == pytest.approx(2 * 3e6 * 1e-3, rel=1e-4)
    assert c["mu"] == pytest.approx(math.tan(math.radians(38.0)))
    assert c["mu_wall"] == pytest.approx(math.tan(0.5))
    assert c["density_kg_m3"] == pytest.approx(9615.2)
    assert f"pair_style gran/hooke/history {c['kn_N_m']:.17g} {c['ks_N_m']:.17g}" in text
    assert f"timestep {s.dt:.17g}" in text and f"neighbor {s.skin:.17g} bin" in text
    assert "fix damp all damping/cundall 0.2" in text
    data = (tmp_path / "bed.data").read_text().split("\n")
    assert f"{s.n_spheres} atoms" in data
    first = data.index("Atoms # sphere") + 2
    row = np.array(data[first].split(), dtype=float)
    assert row[2] == pytest.approx(2 * s.radius[0]) and np.allclose(row[4:7], s.pos[0], rtol=0, atol=1e-15)


def test_the_input_is_lammps_at_its_best(tmp_path):
    """The atoms keep the data file's (studsim's spatial) order: no sort; the box is one region
    wall open at the top, not a plane fix per pair of sides (one pass over the atoms, not three)."""
    text = lp.write_inputs(_bed(), tmp_path, steps=10).read_text()
    lines = [ln.strip() for ln in text.splitlines()]
    assert "atom_modify map array sort 0 0.0" in lines
    walls = [ln for ln in lines if "wall/gran" in ln]
    assert len(walls) == 1 and walls[0].startswith("fix walls all wall/gran/region granular hooke")
    assert walls[0].endswith("region box") and "tangential linear_history" in walls[0]
    (region,) = [ln for ln in lines if ln.startswith("region box block")]
    assert region.endswith("side in open 6")
    assert not any(p in text for p in ("xplane", "yplane", "zplane"))


def test_the_library_path_in_a_virtual_environment(tmp_path, monkeypatch):
    """In a venv the mpich wheel's libmpi.so.12 is in the environment's lib/, not the base
    interpreter's: that folder goes first on LD_LIBRARY_PATH."""
    import sys
    venv = tmp_path / "venv"
    (venv / "lib").mkdir(parents=True)
    (venv / "lib" / "libmpi.so.12").write_bytes(b"")
    monkeypatch.setattr(sys, "prefix", str(venv))
    path = lp.lmp_library_path()
    assert path[0] == str(venv / "lib") and len(path) == len(set(path))
    assert all(Path(p).is_dir() for p in path)


def test_a_polydisperse_bed_is_refused():
    s = _bed()
    s.radius[0] *= 1.5
    with pytest.raises(ValueError, match="monodisperse"):
        lp.scene_constants(s)


@pytest.mark.skipif(lp.find_lmp() is None, reason="LAMMPS not installed (pip install lammps mpich)")
def test_lammps_runs_the_input_and_reports_its_timing(tmp_path):
    s = _bed()
    inp = lp.write_inputs(s, tmp_path, steps=30, warm_steps=10)
    r = lp.run(inp, "serial", 1, timeout_s=120)
    assert r["atoms"] == s.n_spheres and r["steps"] == 30 and r["particle_steps_per_s"] > 0
    assert r["section_ms_per_step"]["Pair"] >= 0
