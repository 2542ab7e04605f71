"""Grass cases: bare flexible tufts (grass-only), frozen and flexible grass under infill,
resume of a grass run to the bit, and what the summary reports."""
import json

import numpy as np
import pytest

from studsim.cli import main
from studsim.config import load_case
from studsim.errors import UserError
from .conftest import series_array, run_summary

from .test_cases import CASES, SMOKE

GRASS_SMOKE = [*SMOKE, "solver.settle_steps_min=1200", "solver.settle_steps_max=1500", "solver.threads=1",
               "grass.segments=4", "protocol.rotation_deg=6"]


def _run(tmp_path, case, extra=(), name="out"):
    out = tmp_path / name
    args = ["run", str(CASES / case), "--out", str(out), "--quiet"]
    for s in [*GRASS_SMOKE, *extra]:
        args += ["--set", s]
    assert main(args) == 0
    return out, json.loads((out / "summary.json").read_text())


def test_grass_only_studs_bend_the_tufts(tmp_path):
    out, s = _run(tmp_path, "grass-only-rotation", ["record.field_interval_s=0.05"])
    g = s["grass"]
    assert s["spheres"] == 0 and g["mode"] == "flexible" and g["tufts"] > 10
    assert g["substeps_per_step"] > 1 and g["mass_scaling"] == 100.0
    assert g["max_tip_deflection_mm"] > 1.0  # the studs pushed tufts aside
    assert np.isfinite(s["average_torque_Nmm"])
    import pyvista as pv

    from studsim.io.fields import read_pvd
    fr = read_pvd(out / "fields" / "fibres.pvd")
    m = pv.read(fr[-1][1])
    assert m.n_cells == g["tufts"] * 4 and {"bending_moment_Nm", "tuft"} <= set(m.cell_data)
    assert m["bending_moment_Nm"].max() > 0 and "velocity_m_s" in m.point_data


#: flexible tufts that touch one another: rows 6 mm apart (the case's 9 mm) leaning up to 12 degrees
TOUCHING_TUFTS = ["grass.tuft_contact=true", "grass.spacing_x_m=0.006", "grass.lean_deg=12"]


@pytest.mark.parametrize("mode", ["rigid", "flexible"])
def test_grass_infill_smoke(tmp_path, mode):
    extra = TOUCHING_TUFTS if mode == "flexible" else []
    out, s = _run(tmp_path, "grass-infill-rotation", [f'grass.mode="{mode}"', *extra])
    g = s["grass"]
    assert s["spheres"] > 100 and g["mode"] == mode
    assert g["sphere_fibre_contacts"] > 10  # the infill rests on and among the tufts
    esc = g["list_escapes"]
    if mode == "rigid":
        assert g["substeps_per_step"] == 1 and g["max_tip_deflection_mm"] == 0.0
        # tuft-tuft contacts are off in the case, and frozen tufts never move
        assert g["tuft_tuft_candidates"] == 0 and g["tuft_tuft_contacts"] == 0
        assert g["tuft_tuft_contacts_most_at_a_chunk_end"] == 0
        assert esc["node_substeps_beyond_sphere_lists"] == 0
    else:
        assert g["substeps_per_step"] > 1 and g["max_tip_deflection_mm"] > 0.0
        # the tufts press on one another where the studs and the grains push them together
        assert g["tuft_tuft_contacts"] > 0 and g["tuft_tuft_candidates"] >= g["tuft_tuft_contacts"]
        assert g["tuft_tuft_contacts_most_at_a_chunk_end"] >= g["tuft_tuft_contacts"]
        # the smoke's studs move 50-110 times the thesis's rates: nodes outrun their lists within a step
        # (thousands of node sub-steps), and every grain they meet outside them still acts
        assert esc["node_substeps_beyond_sphere_lists"] > 0 and esc["sphere_contacts_left_out"] == 0


def test_grass_run_resumes_to_the_same_time_series(tmp_path):
    sets = [*GRASS_SMOKE, 'grass.mode="flexible"', *TOUCHING_TUFTS, "solver.chunk_steps=40", "record.field_interval_s=0"]
    cfg, path = load_case(CASES / "grass-infill-rotation", sets)
    ref = run_summary(cfg, tmp_path / "ref", force=True, progress=False)
    assert run_summary(cfg, tmp_path / "cut", force=True, progress=False, stop_after_steps=200) is None
    res = run_summary(cfg, tmp_path / "cut", resume=True, progress=False)
    a = series_array(tmp_path / "ref" / "timeseries.csv")
    b = series_array(tmp_path / "cut" / "timeseries.csv")
    assert a.shape == b.shape and np.array_equal(np.nan_to_num(a[:, 2:]), np.nan_to_num(b[:, 2:]))
    assert res["grass"]["max_tip_deflection_mm"] == ref["grass"]["max_tip_deflection_mm"]
    # the most tuft contacts over the chunks survives the checkpoint
    key = "tuft_tuft_contacts_most_at_a_chunk_end"
    assert res["grass"][key] == ref["grass"][key] > 0


@pytest.mark.parametrize("sets, match", [
    (['grass.mode="bendy"'], "choose one of none, rigid, flexible"),
    (['grass.mode="flexible"', "grass.segments=1"], "at least 2 segments"),
    (['grass.mode="flexible"', "grass.max_substeps=3"], "sub-steps per DEM step"),
    (["grass.poisson_continuum=0.5"], "must lie in"),
])
def test_bad_grass_settings_refused(tmp_path, sets, match):
    cfg_sets = [*GRASS_SMOKE, *sets]
    with pytest.raises((UserError, ValueError), match=match):
        cfg, path = load_case(CASES / "grass-infill-rotation", cfg_sets)
        run_summary(cfg, tmp_path / "x", force=True, progress=False)


def test_the_fine_grass_case_is_the_graded_preset_with_grass():
    """cases/grass-infill-rotation-fine: the graded preset's bed and protocol (so that grass + infill
    against infill alone at one density is the grass's share), with the tufts, the fill above them
    and the thesis's grass + infill density."""
    from studsim.studies.sweep import physics_of
    from studsim.tables import flatten
    a = flatten(physics_of(load_case(CASES / "infill-rotation-graded")[0]))
    b = flatten(physics_of(load_case(CASES / "grass-infill-rotation-fine")[0]))
    differ = {k for k in a if a[k] != b[k]}
    assert differ and all(k.startswith("grass.") for k in differ - {"bed.box_wall_height_m",
                                                                      "materials.infill.density_kg_m3"})
    assert b["grass.mode"] == "flexible" and b["grass.tuft_contact"] and b["bed.level_top_m"] < b["grass.height_m"]
