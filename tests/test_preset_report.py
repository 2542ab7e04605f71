"""validation/preset_report.py: each variant against the reference in its own grid cell, and a
push study judged on its push forces."""
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _archive(study, variant, direction, seed, force_N):
    d = study / "results" / f"{variant}__push_direction={direction}__seed{seed}"
    d.mkdir(parents=True)
    (d / "sweep_run.json").write_text(json.dumps({"run_id": d.name, "variant": variant, "seed": seed,
                                                  "params": {"protocol.push_direction": f'"{direction}"'}}))
    (d / "summary.json").write_text(json.dumps({
        "kind": "push", "average_force_N": force_N, "maximum_force_N": 2 * force_N, "lowering_end_force_up_N": 6.0 + seed * 0.1,
        "lowering_final_force_up_N": 6.0, "cost": {"particle_steps": 4e9 if variant == "zone36" else 4.8e9},
        "wall_time_s": 600.0}))


def test_a_grid_study_compares_each_cell_with_its_own_reference_on_push_forces(tmp_path):
    sys.path.insert(0, str(ROOT / "validation"))
    import preset_report
    study = tmp_path / "push-zone"
    for seed in range(1, 6):
        noise = 0.1 * (seed - 3)
        _archive(study, "zone36", "two-stud", seed, 10.0 + noise)
        _archive(study, "zone46", "two-stud", seed, 10.0 - noise)  # the same forces: within 2 SE
        _archive(study, "zone36", "three-stud", seed, 20.0 + noise)
        _archive(study, "zone46", "three-stud", seed, 25.0 + noise)  # 5 N more: outside
    preset_report.main([str(study), "--reference", "zone36", "--out", str(tmp_path / "rep")])
    md = (tmp_path / "rep.md").read_text()
    assert "average push force [N]" in md and "average torque" not in md
    lines = md.splitlines()
    assert any(line.startswith("- **zone46 [two-stud]**: every deciding metric within 2 SE") for line in lines)
    three = next(line for line in lines if line.startswith("- **zone46 [three-stud]**"))
    assert "outside 2 SE on average_force_N, maximum_force_N" in three and "lowering_end_force_up_N" not in three
    assert "0.83x fewer particle-steps" in three  # against zone36 [three-stud], its own cell's reference


def test_a_run_reused_twice_finds_the_end_force_its_first_study_derived(tmp_path):
    # study C derived a run's end force from its timeseries; B reused the run from C, A from B: A's
    # report finds the value by following the archives' archived_from back to C
    sys.path.insert(0, str(ROOT / "validation"))
    import preset_report
    from studsim.studies.case_ensemble import DERIVED
    run = "reference__seed1"
    for name, src in (("C", None), ("B", "C"), ("A", "B")):
        d = tmp_path / name / "results" / run
        d.mkdir(parents=True)
        marker = {"run_id": run, "variant": "reference", "seed": 1, "params": {}}
        if src:
            marker["archived_from"] = f"../{src}/results/{run} (the same resolved configuration)"
        (d / "sweep_run.json").write_text(json.dumps(marker))
        (d / "summary.json").write_text(json.dumps({"kind": "rotation", "average_torque_Nmm": 39.0}))
    (tmp_path / "C" / DERIVED).write_text(json.dumps({run: {"lowering_end_force_up_N": 6.76}}))
    got = preset_report.load(tmp_path / "A")
    assert got["reference"][1]["lowering_end_force_up_N"] == 6.76
    (tmp_path / "C" / DERIVED).unlink()
    assert preset_report.load(tmp_path / "A")["reference"][1].get("lowering_end_force_up_N") is None
