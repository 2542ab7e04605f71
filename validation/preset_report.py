"""A cheaper setting against the reference it stands for, per deciding metric, from a sweep's
archive (docs/validation/graded-bed.md, "The fine preset"): each variant's ensemble (mean, SE,
seeds), its difference to the ``reference`` variant (Welch: difference +- SE, p; paired over
the seeds both have, whose beds differ only in the setting when the bed is the same), within
2 SE or not, and the cost (particle-steps and wall time a run, their ratio to the reference's).

    python validation/preset_report.py studies/fine-preset-1mm

writes ``validation/results/<study name with _>.{md,csv,png}`` (``--out`` for another stem).

Runs whose summary predates ``lowering_end_force_up_N`` get it from their own
``timeseries.csv`` (the study's ``output/runs/<run>``, or the output of the study an archived
copy came from) by the function the runs use (:func:`studsim.postprocess.end_value` over
:func:`studsim.specs.lowering_force_window_m`); what is derived so is kept in
``studies/<name>/derived_lowering_end_force.json`` (run, value, the timeseries' SHA-256), which
stands in when the timeseries is gone (a fresh clone); a run reused from another study takes that
study's derived value.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

METRICS = [("average_torque_Nmm", "average torque [N·mm]"), ("maximum_torque_Nmm", "maximum torque [N·mm]"),
           ("start_torque_Nmm", "start torque [N·mm]"), ("initial_slope_Nmm_per_deg", "initial slope [N·mm/deg]"),
           ("lowering_end_force_up_N", "lowering end force [N]"),
           ("lowering_final_force_up_N", "lowering force, last sample [N]")]
#: a push study's metrics (the summary's push force over the travel, then the lowering's)
PUSH_METRICS = [("average_force_N", "average push force [N]"), ("maximum_force_N", "maximum push force [N]"),
                ("lowering_end_force_up_N", "lowering end force [N]"),
                ("lowering_final_force_up_N", "lowering force, last sample [N]")]
#: the metrics that decide (the others are reported beside them): the lowering's last filtered
#: sample is reported, not decided on; it samples the grain layers' oscillation
#: (studsim.postprocess.end_value)
NOT_DECIDING = ("lowering_final_force_up_N",)
DECIDING = [m for m, _ in METRICS if m not in NOT_DECIDING]


def group_name(marker: dict) -> str:
    """A run's group: its variant, and its grid values where the sweep has a grid (each
    (variant, grid cell) is one ensemble over the seeds)."""
    params = marker.get("params") or {}
    if not params:
        return marker["variant"]
    return marker["variant"] + " [" + ", ".join(f"{str(v).strip(chr(34))}" for v in params.values()) + "]"


def reference_of(group: str, variant: str, reference: str) -> str:
    """The reference group of ``group`` (of ``variant``): the reference variant's run in the same
    grid cell."""
    return reference + group[len(variant):]


def _timeseries_of(study: Path, d: Path, marker: dict) -> Path | None:
    """The timeseries.csv of the archived run ``d``: in this study's output, or in the output of
    the study its copy was archived from."""
    cands = [study / "output" / "runs" / d.name / "timeseries.csv"]
    src = marker.get("archived_from")
    if src:
        rel = Path(src.split(" (")[0])  # "../<study>/results/<run> (the same resolved configuration)"
        src_dir = (study / rel).resolve()
        cands.append(src_dir.parent.parent / "output" / "runs" / src_dir.name / "timeseries.csv")
    return next((c for c in cands if c.is_file()), None)


def lowering_end_force(ts: Path, cfg_file: Path) -> float:
    """``lowering_end_force_up_N`` of a run from its timeseries.csv and resolved configuration."""
    import tomllib
    from studsim import postprocess as pp
    from studsim.specs import lowering_force_window_m
    data = np.genfromtxt(ts, delimiter=",", names=True, dtype=None, encoding="utf-8")
    lo = data[data["phase_name"] == "lower"]
    cfg = tomllib.loads(cfg_file.read_text())
    return pp.end_value(lo["depth_mm"] * 1e-3, lo["resisting_force_N"], lowering_force_window_m(cfg))


def _derived_upstream(study: Path, marker: dict, derived_name: str, hops: int = 8):
    """The derived end force of a reused run from the studies it was archived from, following
    each archive's ``archived_from`` (a study may reuse runs another study reused); None."""
    here = study
    for _ in range(hops):
        src = marker.get("archived_from")
        if not src:
            return None
        src_dir = (here / Path(src.split(" (")[0])).resolve()
        f = src_dir.parent.parent / derived_name
        if f.is_file():
            rec = json.loads(f.read_text()).get(src_dir.name)
            if rec is not None:
                return rec["lowering_end_force_up_N"]
        m = src_dir / "sweep_run.json"
        if not m.is_file():
            return None
        marker, here = json.loads(m.read_text()), src_dir.parent.parent
    return None


def load(study: Path) -> dict:
    """{group (:func:`group_name`): {seed: summary}} from the study's archive, each summary with
    ``lowering_end_force_up_N`` (derived from the run's timeseries when it lacks it)."""
    import hashlib
    from studsim.studies.case_ensemble import DERIVED
    out: dict = {}
    derived_path = study / DERIVED
    derived = json.loads(derived_path.read_text()) if derived_path.is_file() else {}
    changed = False
    for d in sorted((study / "results").iterdir()):
        if not (d / "summary.json").is_file() or not (d / "sweep_run.json").is_file():
            continue
        m = json.loads((d / "sweep_run.json").read_text())
        s = json.loads((d / "summary.json").read_text())
        if s.get("lowering_end_force_up_N") is None:
            ts = _timeseries_of(study, d, m)
            if ts is not None and (ts.parent / "config.resolved.toml").is_file():
                v = lowering_end_force(ts, ts.parent / "config.resolved.toml")
                rec = {"lowering_end_force_up_N": v, "timeseries": str(ts.relative_to(study.resolve().parent.parent)
                                                                       if ts.is_absolute() else ts),
                       "timeseries_sha256": hashlib.sha256(ts.read_bytes()).hexdigest()}
                changed |= derived.get(d.name) != rec
                derived[d.name] = rec
            if d.name in derived:
                s["lowering_end_force_up_N"] = derived[d.name]["lowering_end_force_up_N"]
            else:  # a reused run: a study it came from (reused in turn, maybe) may have derived it
                v = _derived_upstream(study, m, DERIVED)
                if v is not None:
                    s["lowering_end_force_up_N"] = v
        out.setdefault(group_name(m), {})[int(m["seed"])] = s
    if changed:
        derived_path.write_text(json.dumps(derived, indent=2, sort_keys=True) + "\n")
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("study", help="a study folder with results/ (studies/<name>)")
    ap.add_argument("--reference", default="reference")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    from studsim.studies.independence import compare
    study = Path(a.study)
    runs = load(study)
    variants = {g: g.split(" [")[0] for g in runs}
    refs = {g: reference_of(g, variants[g], a.reference) for g in runs}
    if not any(variants[g] == a.reference for g in runs) or any(r not in runs for r in refs.values()):
        sys.exit(f"preset_report: {study}: no '{a.reference}' variant in results/ for "
                 + ", ".join(sorted(g for g, r in refs.items() if r not in runs) or ["any run"]))
    stem = Path(a.out) if a.out else ROOT / "validation" / "results" / study.name.replace("-", "_")
    stem.parent.mkdir(parents=True, exist_ok=True)
    push = any(x.get("kind") == "push" for by_seed in runs.values() for x in by_seed.values())
    metrics = PUSH_METRICS if push else METRICS
    deciding = [m for m, _ in metrics if m not in NOT_DECIDING]
    rows, table = [], {}
    lines = [f"# {study.name}: each variant against `{a.reference}`", "",
             f"Command: `python validation/preset_report.py {a.study}"
             + (f" --reference {a.reference}" if a.reference != "reference" else "") + "`; mean ± SE over the seeds "
             "named; difference to the reference (in the same grid cell) ± its SE (Welch's p), and paired over the "
             "same seeds.", "",
             "| variant | seeds | " + " | ".join(lab for _, lab in metrics) + " | particle-steps a run | wall time a run [s] |",
             "|---|---|" + "---|" * (len(metrics) + 2)]
    for v, by_seed in runs.items():
        ref = runs[refs[v]]
        ref_cost = np.mean([s["cost"]["particle_steps"] for s in ref.values()])
        ref_wall = np.mean([s["wall_time_s"] for s in ref.values()])
        is_ref = variants[v] == a.reference
        cells, res = [], {}
        for key, lab in metrics:
            vals = {s: float(x[key]) for s, x in by_seed.items() if x.get(key) is not None}
            rv = {s: float(x[key]) for s, x in ref.items() if x.get(key) is not None}
            if not vals or not rv:  # a summary from before the key, its timeseries gone
                cells.append("n/a (summaries without it, no timeseries)")
                continue
            if not is_ref and len(vals) < 2:  # one seed has no SE: shown, not judged
                (s1, x1), = vals.items()
                paired = f"; paired {x1 - rv[s1]:+.3g}" if s1 in rv else ""
                cells.append(f"{x1:.3g} (seed {s1}{paired}; one seed: not judged)")
                continue
            c = compare(vals, rv, 5.0)
            res[key] = c
            if is_ref:
                cells.append(f"{c['mean']:.3g} ± {c['se']:.2g}")
            else:
                flag = "" if c["within_2se"] else " **(> 2 SE)**"
                cells.append(f"{c['mean']:.3g} ± {c['se']:.2g} ({c['difference']:+.3g} ± {c['difference_se']:.2g}, "
                             f"p = {c['welch_p']:.2g}; paired {c['paired_difference']:+.3g} ± "
                             f"{c['paired_difference_se']:.2g}){flag}")
            rows.append({"variant": v, "metric": key, **{k: c[k] for k in ("mean", "se", "n", "difference",
                                                                                "difference_se", "welch_p",
                                                                                "paired_difference",
                                                                                "paired_difference_se",
                                                                                "within_2se")}})
        cost = np.mean([s["cost"]["particle_steps"] for s in by_seed.values()])
        wall = np.mean([s["wall_time_s"] for s in by_seed.values()])
        table[v] = {"metrics": res, "particle_steps": cost, "wall_s": wall, "ref_cost": ref_cost, "is_ref": is_ref,
                    "passes": (all(res[k]["within_2se"] for k in deciding if k in res)
                               if not is_ref and res else None)}
        lines.append(f"| {v} | {','.join(str(s) for s in sorted(by_seed))} | " + " | ".join(cells)
                     + f" | {cost:.3g} ({ref_cost / cost:.2f}x fewer) | {wall:.0f} ({ref_wall / wall:.2f}x) |")
    lines += [""]
    for v, t in table.items():
        if t["passes"] is not None:
            lines.append(f"- **{v}**: {'every deciding metric within 2 SE of the reference' if t['passes'] else 'outside 2 SE on ' + ', '.join(k for k in deciding if k in t['metrics'] and not t['metrics'][k]['within_2se'])}"
                         f"; {t['ref_cost'] / t['particle_steps']:.2f}x fewer particle-steps a run "
                         f"({t['particle_steps'] / t['ref_cost']:.3f} of the reference's)")
        elif not t["is_ref"]:
            lines.append(f"- **{v}**: one seed, not judged")
    stem.with_suffix(".md").write_text("\n".join(lines) + "\n")
    with open(stem.with_suffix(".csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, len(metrics), figsize=(3.0 * len(metrics), 3.6), constrained_layout=True)
    names = list(runs)
    for k, (key, lab) in enumerate(metrics):
        for i, v in enumerate(names):
            vals = [float(x[key]) for x in runs[v].values() if x.get(key) is not None]
            ax[k].plot(np.full(len(vals), i) + np.linspace(-0.12, 0.12, len(vals)), vals, "o", ms=4, alpha=0.6)
            c = table[v]["metrics"].get(key)
            if c is None:
                continue
            ax[k].errorbar(i + 0.25, c["mean"], yerr=c["se"], fmt="s", color="k", capsize=4, ms=5)
        ax[k].set_xticks(range(len(names)), names, rotation=20)
        ax[k].set_title(lab, fontsize=9)
    fig.suptitle(f"{study.name}: seeds (dots), mean ± SE (squares)", fontsize=10)
    fig.savefig(stem.with_suffix(".png"), dpi=120)
    print(f"wrote {stem}.md, .csv, .png")


if __name__ == "__main__":
    main()
