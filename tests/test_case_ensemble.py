"""A case's ensemble record: built from a sweep's archive, printed beside a run of the case,
refused for another configuration."""
import json
import shutil
from pathlib import Path

import pytest

from studsim.config import load_case, to_toml
from studsim.errors import UserError
from studsim.studies import case_ensemble as ce

ROOT = Path(__file__).resolve().parents[1]


def _study(tmp_path, sets_by_seed, values):
    case = tmp_path / "case"
    shutil.copytree(ROOT / "cases" / "quick-rotation", case, ignore=shutil.ignore_patterns("output*"))
    study = tmp_path / "study"
    for seed, avg in values.items():
        d = study / "results" / f"v__seed{seed}"
        d.mkdir(parents=True)
        (d / "sweep_run.json").write_text(json.dumps({"run_id": d.name, "variant": "v", "base": str(case),
                                                       "base_rel": "../case", "seed": seed,
                                                       "sets": [*sets_by_seed.get(seed, []), f"solver.seed={seed}"]}))
        (d / "summary.json").write_text(json.dumps({"seed": seed, "average_torque_Nmm": avg,
                                                    "maximum_torque_Nmm": avg + 5.0, "spheres": 100,
                                                    "cost": {"particle_steps": 1e6}, "version": "x"}))
    return case, study


def test_the_record_holds_the_archive_s_ensemble_and_a_run_of_the_case_prints_it(tmp_path):
    case, study = _study(tmp_path, {2: ["record.field_interval_s=0"]}, {1: 10.0, 2: 12.0, 3: 14.0})
    rec = ce.build(case, study, "v")
    m = rec["metrics"]["average_torque_Nmm"]
    assert rec["seeds"] == [1, 2, 3] and m["mean"] == pytest.approx(12.0) and m["sd"] == pytest.approx(2.0)
    assert m["se"] == pytest.approx(2.0 / 3 ** 0.5)
    (case / ce.FILE).write_text(json.dumps(rec))
    # any seed of the case is the case; the figures are the ensemble's
    said = ce.remark(case, load_case(case, ["solver.seed=7"])[0])
    assert said.startswith("the case's ensemble over seeds 1-3: average 12 +- 1.2 (sd 2)")
    # other physics, or a case file changed since: not this run's ensemble
    assert ce.remark(case, load_case(case, ["bed.radius_m=0.005"])[0]).startswith("not comparable")
    (case / "case.toml").write_text((case / "case.toml").read_text() + "\n[materials.infill]\ndensity_kg_m3 = 900.0\n")
    assert ce.remark(case, load_case(case)[0]).startswith("not comparable")
    assert ce.remark(tmp_path / "elsewhere", load_case(case)[0]) is None


def test_a_run_of_other_physics_in_the_archive_is_refused(tmp_path):
    case, study = _study(tmp_path, {2: ["bed.radius_m=0.005"]}, {1: 10.0, 2: 12.0})
    with pytest.raises(UserError, match="not the configuration of"):
        ce.build(case, study, "v")


def test_the_shipped_records_are_their_studies_ensembles():
    # a case's ensemble.json must be what its study's archive gives today: the case, its study's
    # runs and the record agree (a case or default changed since, or new seeds, make this fail)
    for f in sorted((ROOT / "cases").glob(f"*/{ce.FILE}")):
        rec = json.loads(f.read_text())
        again = ce.build(f.parent, ROOT / rec["study"], rec["variant"])
        assert again["case_physics_sha256"] == rec["case_physics_sha256"], f
        assert again["seeds"] == rec["seeds"], f
        for k, m in rec["metrics"].items():
            assert again["metrics"][k]["mean"] == pytest.approx(m["mean"], rel=1e-12), (f, k)


def test_studsim_run_prints_the_case_s_ensemble_beside_its_own_figures(tmp_path, capsys):
    from studsim.cli import main
    case, _ = _study(tmp_path, {}, {})
    rec = {"case_physics_sha256": ce.physics_digest(load_case(case)[0]), "seeds": [1, 2, 3],
           "metrics": {"average_torque_Nmm": {"mean": 20.0, "se": 1.0, "sd": 1.7, "n": 3},
                       "maximum_torque_Nmm": {"mean": 30.0, "se": 2.0, "sd": 3.4, "n": 3}}}
    (case / ce.FILE).write_text(json.dumps(rec))
    assert main(["run", str(case), "--out", str(tmp_path / "r"), "--quiet", "--set", "solver.threads=1"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert out[-1].endswith("one seed of a chaotic run; the case's ensemble over seeds 1-3: average 20 +- 1 (sd 1.7), "
                            "maximum 30 +- 2 (sd 3.4)")


def test_a_seed_ensemble_folder_makes_the_record_from_its_runs_own_configurations(tmp_path):
    # `studsim run CASE --seeds ... --out E`: E/seedN/ hold each run's resolved configuration
    case, _ = _study(tmp_path, {}, {})
    ens = tmp_path / "ens"
    for seed, avg, sets in ((1, 10.0, []), (2, 14.0, ["record.field_interval_s=0"])):
        d = ens / f"seed{seed}"
        d.mkdir(parents=True)
        cfg = load_case(case, [*sets, f"solver.seed={seed}"])[0]
        (d / "config.resolved.toml").write_text(to_toml(cfg))
        (d / "summary.json").write_text(json.dumps({"seed": seed, "average_torque_Nmm": avg, "spheres": 100,
                                                    "cost": {"particle_steps": 1e6}, "version": "x"}))
    rec = ce.build(case, ens, "")
    assert rec["seeds"] == [1, 2] and rec["metrics"]["average_torque_Nmm"]["mean"] == pytest.approx(12.0)
    # a run of other physics in the folder is refused, as in a sweep's archive
    cfg = load_case(case, ["bed.radius_m=0.005", "solver.seed=3"])[0]
    (ens / "seed3").mkdir()
    (ens / "seed3" / "config.resolved.toml").write_text(to_toml(cfg))
    (ens / "seed3" / "summary.json").write_text((ens / "seed1" / "summary.json").read_text())
    with pytest.raises(UserError, match="not the configuration of"):
        ce.build(case, ens, "")
