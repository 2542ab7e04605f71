"""The seed ensemble a case's figures were measured on: ``<case>/ensemble.json``.

A single run of a chaotic case is one sample; what a researcher quotes is the ensemble.  A
case folder may carry the ensemble its study measured (mean, standard error, sd, the seeds, the
study it came from and the command that made it), and ``studsim run`` prints it beside the
run's own figures when the run is that case: the same physics (:func:`physics_digest`: the
resolved configuration but for the seed and the output-only record keys).  A run with other
physics (a ``--set`` of a physical key, or a case file changed since the ensemble) is told that
the ensemble is not its own.

``python -m studsim.studies.case_ensemble CASE STUDY [VARIANT]`` writes the file from a sweep's
archive (every run of the variant, or of a sweep without variants, must be the case's
configuration but for its seed), or from a seed ensemble's folder (``studsim run CASE --seeds
... --out STUDY``, or its runs' ``seed*/summary.json`` and ``config.resolved.toml`` kept in the
repository): each run's resolved configuration must then be the case's but for its seed.
"""
from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

from ..config import load_case
from ..errors import UserError
from ..io.outputs import atomic_write_text
from .ensemble import stats

FILE = "ensemble.json"
#: beside a sweep file: the end forces derived from the timeseries of runs from before the key
DERIVED = "derived_lowering_end_force.json"
#: the figures the file keeps (those a run has)
METRICS = ("average_torque_Nmm", "maximum_torque_Nmm", "start_torque_Nmm", "average_force_N", "maximum_force_N",
           "lowering_end_force_up_N")


def physics_digest(cfg: dict) -> str:
    """SHA-256 of the configuration's physics: ``cfg`` without ``solver.seed``, ``solver.threads``
    (a run is the same to the bit on any thread count) and the record keys that only choose extra
    output files (:func:`studsim.studies.sweep.physics_of`)."""
    from .sweep import physics_of
    p = physics_of(cfg)
    p = {**p, "solver": {k: v for k, v in p["solver"].items() if k not in ("seed", "threads")}}
    return hashlib.sha256(json.dumps(p, sort_keys=True, default=str).encode()).hexdigest()


def _stats(vals: list[float]) -> dict:
    s = stats(vals)
    return {k: s[k] for k in ("mean", "se", "sd", "n")}


def derived_end_forces(study) -> dict:
    """{run id: lowering_end_force_up_N} of the study's runs whose summaries predate the key,
    derived from their timeseries (validation/preset_report.py writes :data:`DERIVED`)."""
    f = Path(study) / DERIVED
    return {k: v["lowering_end_force_up_N"] for k, v in json.loads(f.read_text()).items()} if f.is_file() else {}


def build(case, study, variant: str) -> dict:
    """The ensemble record of ``case`` from the archive of the sweep ``study`` (its ``results/``),
    the runs of ``variant``; refused when a run's configuration is not the case's."""
    case, study = Path(case), Path(study)
    want = physics_digest(load_case(case)[0])
    runs = []
    derived = derived_end_forces(study)
    seed_runs = not (study / "results").is_dir() and not variant
    found = sorted(study.glob("seed*")) if seed_runs else \
        sorted((study / "results").glob(f"{variant}__seed*" if variant else "seed*"))  # a sweep of no variants
    for d in found:
        if seed_runs:  # a seed ensemble's run: its own resolved configuration says what it ran
            if not (d / "config.resolved.toml").is_file():
                raise UserError(f"{d}: no config.resolved.toml: not a run of a seed ensemble")
            cfg = load_case(d / "config.resolved.toml")[0]
        else:
            marker = json.loads((d / "sweep_run.json").read_text())
            base = (study / marker["base_rel"]).resolve() if marker.get("base_rel") else Path(marker["base"])
            cfg = load_case(base, marker["sets"])[0]
        if physics_digest(cfg) != want:
            raise UserError(f"{d}: not the configuration of {case} (but for its seed): not this case's ensemble")
        s = json.loads((d / "summary.json").read_text())
        if s.get("lowering_end_force_up_N") is None and d.name in derived:
            s["lowering_end_force_up_N"] = derived[d.name]
        runs.append(s)
    if len(runs) < 2:
        where = study if seed_runs else f"{study}/results"
        raise UserError(f"{where}: {len(runs)} run(s) of variant '{variant}'; an ensemble takes two at least")
    metrics = {}
    for k in METRICS:
        vals = [float(s[k]) for s in runs if s.get(k) is not None]
        if len(vals) == len(runs):
            metrics[k] = _stats(vals)
    return {"case_physics_sha256": want, "seeds": sorted(int(s["seed"]) for s in runs), "metrics": metrics,
            "spheres": _stats([float(s["spheres"]) for s in runs])["mean"],
            "particle_steps": _stats([float(s["cost"]["particle_steps"]) for s in runs])["mean"],
            "study": str(study.as_posix()), "variant": variant,
            "versions": sorted({s.get("version", "?") for s in runs}),
            "command": f"python -m studsim.studies.case_ensemble {case.as_posix()} {study.as_posix()} {variant}".rstrip()}


def read(case) -> dict | None:
    """The case folder's ensemble record, or None (no file, or a case file given as a file)."""
    p = Path(case)
    p = p if p.is_dir() else p.parent
    f = p / FILE
    if not f.is_file():
        return None
    try:
        return json.loads(f.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise UserError(f"{f}: not a readable ensemble record ({e})") from None


def remark(case, cfg: dict) -> str | None:
    """What ``studsim run`` says of the case's ensemble for a run of configuration ``cfg``: its
    figures when the run is the case (any seed), that it is not this run's otherwise; None
    without an ensemble record."""
    e = read(case)
    if e is None:
        return None
    if physics_digest(cfg) != e["case_physics_sha256"]:
        return (f"not comparable with the case's {len(e['seeds'])}-seed ensemble ({FILE}): this run's physics "
                "differ from the configuration it was measured on")
    seeds = e["seeds"]
    span = f"{seeds[0]}-{seeds[-1]}" if seeds == list(range(seeds[0], seeds[-1] + 1)) else ",".join(map(str, seeds))
    parts = []
    for k, lab in (("average_torque_Nmm", "average"), ("maximum_torque_Nmm", "maximum"),
                   ("average_force_N", "average"), ("maximum_force_N", "maximum")):
        m = e["metrics"].get(k)
        if m is not None:
            parts.append(f"{lab} {m['mean']:.4g} +- {m['se']:.2g} (sd {m['sd']:.2g})")
    return f"the case's ensemble over seeds {span}: " + ", ".join(parts)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) not in (2, 3):
        print("usage: python -m studsim.studies.case_ensemble CASE STUDY [VARIANT] (no variant: a sweep of none)",
              file=sys.stderr)
        return 2
    case, study, variant = (*argv, "")[:3]
    try:
        rec = build(case, study, variant)
    except UserError as e:
        print(f"case_ensemble: {e}", file=sys.stderr)
        return 2
    atomic_write_text(Path(case) / FILE, json.dumps(rec, indent=2, sort_keys=True) + "\n")
    print(remark(case, load_case(case)[0]), f"-> {Path(case) / FILE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
