"""The two-step calibration: rolling resistance from the angle of repose, then the thesis's
density calibration (Appendix D) with that rolling resistance.

Step 1 (:func:`calibrate_rolling`): the funnel test (``protocol.kind = "angle-of-repose"``) at
several rolling-friction coefficients, a few seeds each; the coefficient whose mean angle meets
the lab's (Table 3.2: 38.03 deg, the mean of three piles) by linear interpolation between the two
values that bracket it.  Step 2 (:func:`calibrate`): runs at two densities, linear interpolation
to a target average (and maximum) torque, and the density to use.

The thesis ran one simulation per density and took, for the average and for the maximum,
the mean of the two proportional estimates rho_k * target / value_k, then the mean of the
two (App. D, ``Density_to_use``).  We report that figure and the linear interpolation
between the two runs (exact for a torque linear in density), each from the mean over the
seeds given.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .. import postprocess as pp
from ..config import load_case
from ..errors import UserError
from ..io import owned
from ..io.outputs import atomic_savefig, atomic_write_json
from ..runner import run


def calibrate(case, densities, target_avg, target_max=None, seeds=(1,), sets=(), out=None, force=False,
              progress=True, rolling=None) -> dict:
    """Step 2: the density calibration of the rotation case ``case`` at two ``densities`` [kg/m3]
    (``seeds`` each; ``sets`` applied to every run, the rolling resistance of step 1 among them
    when it ran: ``rolling`` is its result, kept in ``calibration.json``)."""
    if len(densities) != 2 or densities[0] == densities[1]:
        raise UserError(f"--densities: need two different densities, got {densities}")
    base_cfg, path = load_case(case, sets)
    if base_cfg["protocol"]["kind"] != "rotation":
        raise UserError(f"{path}: calibration uses the rotation protocol (protocol.kind = \"rotation\")")
    out = Path(out) if out else path.parent / "calibration"
    owned.claim([out / "calibration.json", out / "calibration.png"])
    runs = []
    for rho in densities:
        for seed in seeds:
            sets_run = [*sets, f"materials.infill.density_kg_m3={rho}", f"solver.seed={seed}"]
            run_out = out / f"rho{rho:g}_seed{seed}"
            if (run_out / "summary.json").exists() and not force:
                s = json.loads((run_out / "summary.json").read_text())
            else:  # the case's own kind of run (a coupled case calibrates coupled)
                s = run(case, sets_run, run_out, force=True, progress=progress).summary
            runs.append({"density_kg_m3": rho, "seed": seed, "average_torque_Nmm": s["average_torque_Nmm"],
                         "maximum_torque_Nmm": s["maximum_torque_Nmm"]})
    res, mean = calibration_from_runs(runs, densities, target_avg, target_max)
    res = {"case": str(path), **res}
    if rolling is not None:
        res["rolling"] = {k: rolling[k] for k in ("case", "metric", "target_angle_deg", "rolling_friction",
                                                  "rolling_friction_se", "bracket", "table")}
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "calibration.json", res)
    _plot(out, res, mean, densities)
    owned.record([out / "calibration.json", out / "calibration.png"])
    return res


#: Table 3.2: the mean of the three piles' angles (38.8, 38.1, 37.2 deg)
LAB_ANGLE_DEG = (38.8 + 38.1 + 37.2) / 3.0

#: the funnel test's angle a rolling calibration may meet: the flank's fitted slope (the
#: material's angle, whatever the funnel's outlet), or the lab's tangent-line angle atan(2H/D)
ANGLE_METRICS = {"flank": "flank_angle_deg", "lab": "angle_of_repose_deg"}


def calibrate_rolling(repose_case, rolling, target_deg=None, seeds=(1,), sets=(), out=None,
                      metric="flank", force=False, progress=True) -> dict:
    """Step 1: run the funnel case ``repose_case`` at each rolling-friction coefficient of
    ``rolling`` (dimensionless, ``materials.infill.rolling_friction``) for each seed, into
    ``out/rolling<mu>_seed<s>`` (a run with a summary is reused unless ``force``), and
    interpolate the coefficient at which the mean angle (``metric``: a key of
    :data:`ANGLE_METRICS`) is ``target_deg``.  Writes ``out/rolling.json`` and
    ``out/rolling.png``; returns the result of :func:`rolling_from_runs`."""
    target_deg = LAB_ANGLE_DEG if target_deg is None else target_deg
    if metric not in ANGLE_METRICS:
        raise UserError(f"--angle-metric: {metric!r} is not one of {', '.join(ANGLE_METRICS)}")
    if len(set(rolling)) < 2:
        raise UserError(f"--rolling: need at least two different rolling-friction values, got {list(rolling)}")
    cfg, path = load_case(repose_case, sets)
    for mu in rolling:  # every value checked before any run
        load_case(repose_case, [*sets, f"materials.infill.rolling_friction={mu}"])
    if cfg["protocol"]["kind"] != "angle-of-repose":
        raise UserError(f"{path}: key 'protocol.kind' = {cfg['protocol']['kind']!r}: the rolling calibration runs "
                        "the funnel test (\"angle-of-repose\")")
    out = Path(out) if out else path.parent / "calibration"
    owned.claim([out / "rolling.json", out / "rolling.png"])
    runs = []
    for mu in rolling:
        for seed in seeds:
            run_out = out / f"rolling{mu:g}_seed{seed}"
            if (run_out / "summary.json").exists() and not force:
                s = json.loads((run_out / "summary.json").read_text())
            else:
                s = run(repose_case, [*sets, f"materials.infill.rolling_friction={mu}", f"solver.seed={seed}"],
                        run_out, force=True, progress=progress).summary
            runs.append({"rolling_friction": float(mu), "seed": int(seed),
                         **{k: s.get(k) for k in ("angle_of_repose_deg", "flank_angle_deg",
                                                  "angle_outlet_corrected_deg", "pile_reached_outlet",
                                                  "pile_spheres", "steps", "wall_time_s")}})
    res = {"case": str(path), **rolling_from_runs(runs, target_deg, metric)}
    # the other measure beside it, to read how far the lab's tangent lines sit from the flank
    res["by_metric"] = {m: {k: v for k, v in rolling_from_runs(runs, target_deg, m).items() if k != "runs"}
                        for m in ANGLE_METRICS}
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "rolling.json", res)
    _plot_rolling(out, res)
    owned.record([out / "rolling.json", out / "rolling.png"])
    return res


def rolling_from_runs(runs, target_deg=LAB_ANGLE_DEG, metric="flank") -> dict:
    """The rolling calibration from funnel runs ``[{rolling_friction, seed, <angle keys>}]``:
    per coefficient the mean angle, its standard error over the seeds and the seeds; the
    coefficient at ``target_deg`` by linear interpolation between the two neighbouring
    coefficients whose means bracket it (None where none do: the range must be widened), with
    its standard error from the two means' (first-order propagation through the line)."""
    key = ANGLE_METRICS[metric]
    table = []
    for mu in sorted({r["rolling_friction"] for r in runs}):
        a = np.array([r[key] for r in runs if r["rolling_friction"] == mu and r[key] is not None], float)
        a = a[np.isfinite(a)]
        se = float(a.std(ddof=1) / np.sqrt(len(a))) if len(a) > 1 else None
        table.append({"rolling_friction": mu, "mean_deg": float(a.mean()) if len(a) else None, "se_deg": se,
                      "n": int(len(a)), "seeds": sorted(r["seed"] for r in runs if r["rolling_friction"] == mu),
                      "reached_outlet": all(bool(r.get("pile_reached_outlet", True)) for r in runs
                                            if r["rolling_friction"] == mu)})
    res = {"metric": metric, "angle_key": key, "target_angle_deg": float(target_deg), "runs": runs, "table": table,
           "rolling_friction": None, "rolling_friction_se": None, "bracket": None}
    rows = [t for t in table if t["mean_deg"] is not None]
    for lo, hi in zip(rows, rows[1:]):
        a0, a1 = lo["mean_deg"], hi["mean_deg"]
        if a0 == a1 or not min(a0, a1) <= target_deg <= max(a0, a1):
            continue
        m0, m1 = lo["rolling_friction"], hi["rolling_friction"]
        f = (target_deg - a0) / (a1 - a0)
        mu = m0 + f * (m1 - m0)
        slope = (a1 - a0) / (m1 - m0)
        se = None
        if lo["se_deg"] is not None and hi["se_deg"] is not None:
            se = float(np.hypot((1 - f) * lo["se_deg"], f * hi["se_deg"]) / abs(slope))
        res.update(rolling_friction=float(mu), rolling_friction_se=se, bracket=[m0, m1],
                   slope_deg_per_unit=float(slope))
        break
    return res


def _plot_rolling(out, res):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 4))
    shown = res.get("by_metric") or {res["metric"]: res}
    for c, (metric, r_m) in enumerate(shown.items()):
        t = [r for r in r_m["table"] if r["mean_deg"] is not None]
        ax.errorbar([r["rolling_friction"] for r in t], [r["mean_deg"] for r in t],
                    yerr=[r["se_deg"] or 0.0 for r in t], fmt="o-" if metric == res["metric"] else "s--",
                    color=f"C{c}", capsize=3, label=f"{metric} angle, mean ± SE" +
                    (" (calibrated on)" if metric == res["metric"] else ""))
        for r in res["runs"]:
            if r[r_m["angle_key"]] is not None:
                ax.plot(r["rolling_friction"], r[r_m["angle_key"]], ".", color=f"C{c}", alpha=0.5)
    ax.axhspan(37.2, 38.8, color="0.85", label="lab, Table 3.2")
    ax.axhline(res["target_angle_deg"], color="k", ls=":")
    if res["rolling_friction"] is not None:
        ax.axvline(res["rolling_friction"], color="k", ls="--", label=f"use {res['rolling_friction']:.3f}")
    ax.set_xlabel("rolling friction mu_r [-]")
    ax.set_ylabel("angle of repose [deg]")
    ax.legend(fontsize=7)
    fig.tight_layout()
    atomic_savefig(fig, out / "rolling.png", dpi=120)


def calibration_from_runs(runs, densities, target_avg, target_max=None):
    """The calibration from run results ``[{density_kg_m3, seed, average_torque_Nmm,
    maximum_torque_Nmm}]`` at two densities: (result dict, seed means per density)."""
    mean = {}
    for rho in densities:
        r = [x for x in runs if x["density_kg_m3"] == rho]
        mean[rho] = {k: float(np.mean([x[k] for x in r])) for k in ("average_torque_Nmm", "maximum_torque_Nmm")}
    (r1, r2) = densities
    res = {"densities_kg_m3": list(densities), "seeds": sorted({x["seed"] for x in runs}), "runs": runs,
           "means": {str(k): v for k, v in mean.items()}, "target_average_torque_Nmm": target_avg}
    a1, a2 = mean[r1]["average_torque_Nmm"], mean[r2]["average_torque_Nmm"]
    res["density_for_average_kg_m3"] = pp.calibrate_density(r1, a1, r2, a2, target_avg)
    res["thesis_estimate_average_kg_m3"] = pp.thesis_density_estimate(r1, a1, r2, a2, target_avg)
    use = [res["density_for_average_kg_m3"]]
    thesis = [res["thesis_estimate_average_kg_m3"]]
    if target_max is not None:
        m1, m2 = mean[r1]["maximum_torque_Nmm"], mean[r2]["maximum_torque_Nmm"]
        res["target_maximum_torque_Nmm"] = target_max
        res["density_for_maximum_kg_m3"] = pp.calibrate_density(r1, m1, r2, m2, target_max)
        res["thesis_estimate_maximum_kg_m3"] = pp.thesis_density_estimate(r1, m1, r2, m2, target_max)
        use.append(res["density_for_maximum_kg_m3"])
        thesis.append(res["thesis_estimate_maximum_kg_m3"])
    res["density_to_use_kg_m3"] = float(np.mean(use))
    res["thesis_density_to_use_kg_m3"] = float(np.mean(thesis))
    res["bootstrap"] = bootstrap(runs, densities, target_avg, target_max)
    return res, mean


def bootstrap(runs, densities, target_avg, target_max=None, n_resamples: int = 2000, seed: int = 0) -> dict:
    """Confidence intervals of the calibrated densities by a bootstrap over the seeds: each
    density's runs are drawn with replacement (as many as it has), the seed means and the
    calibration recomputed, n_resamples times; the 2.5 and 97.5 percentiles (a 95 % interval)
    and the standard deviation of each density, and how many resamples gave no density (the two
    means equal) or a negative one (a target beyond what the line reaches above zero).  A density
    with a single run has nothing to resample: that run is held fixed (``fixed_densities_kg_m3``),
    so the interval carries only the other density's seed spread and is a lower bound on the
    uncertainty.  With no density of two or more runs: None."""
    rng = np.random.default_rng(seed)
    by = [[x for x in runs if x["density_kg_m3"] == rho] for rho in densities]
    if min(len(b) for b in by) < 1 or max(len(b) for b in by) < 2:
        return None
    fixed = [float(rho) for rho, b in zip(densities, by) if len(b) == 1]
    keys = [("density_for_average_kg_m3", "average_torque_Nmm", target_avg)]
    if target_max is not None:
        keys.append(("density_for_maximum_kg_m3", "maximum_torque_Nmm", target_max))
    draws = {k: [] for k, _, _ in keys}
    draws["density_to_use_kg_m3"] = []
    undefined = 0
    (r1, r2) = densities
    for _ in range(n_resamples):
        means = [{m: float(np.mean([b[i][m] for i in rng.integers(0, len(b), len(b))]))
                  for m in ("average_torque_Nmm", "maximum_torque_Nmm")} for b in by]
        got = []
        for k, m, target in keys:
            if means[1][m] == means[0][m]:
                break
            got.append(pp.calibrate_density(r1, means[0][m], r2, means[1][m], target))
        if len(got) < len(keys):
            undefined += 1
            continue
        for (k, _, _), v in zip(keys, got):
            draws[k].append(v)
        draws["density_to_use_kg_m3"].append(float(np.mean(got)))
    out = {"resamples": n_resamples, "undefined": undefined, "method": "percentile bootstrap over the seeds"
           + (f"; the single run at {', '.join(f'{r:g}' for r in fixed)} kg/m3 held fixed (a lower bound)"
              if fixed else ""), "fixed_densities_kg_m3": fixed}
    for k, v in draws.items():
        a = np.array(v)
        out[k] = {"ci95": [float(np.percentile(a, 2.5)), float(np.percentile(a, 97.5))], "sd": float(a.std(ddof=1)),
                  "negative_fraction": float(np.mean(a < 0))} if len(a) > 1 else None
    return out


def _plot(out, res, mean, densities):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 4))
    for key, c in (("average_torque_Nmm", "C0"), ("maximum_torque_Nmm", "C1")):
        x = np.array(densities, float)
        y = np.array([mean[d][key] for d in densities])
        ax.plot(x, y, "o-", color=c, label=key.replace("_", " "))
        for r in res["runs"]:
            ax.plot(r["density_kg_m3"], r[key], ".", color=c, alpha=0.5)
    ax.axhline(res["target_average_torque_Nmm"], color="C0", ls=":", label="target average")
    if "target_maximum_torque_Nmm" in res:
        ax.axhline(res["target_maximum_torque_Nmm"], color="C1", ls=":", label="target maximum")
    ax.axvline(res["density_to_use_kg_m3"], color="k", ls="--", label=f"use {res['density_to_use_kg_m3']:.0f} kg/m3")
    ax.set_xlabel("Infill density [kg/m3]")
    ax.set_ylabel("Torque [N.mm]")
    ax.legend(fontsize=7)
    fig.tight_layout()
    atomic_savefig(fig, out / "calibration.png", dpi=120)


# ------------------------------------------------------------------ as a sweep's analysis
RESULT_KEY = "calibration"
SWEEP_TABLE = "calibration"  # the sweep file's [calibration] table, checked by check_sweep


def check_sweep(path, data: dict, grid: dict) -> dict:
    """A calibration sweep's requirements: the targets, and a grid over two densities."""
    cal = data.get("calibration", {})
    if "target_average_torque_Nmm" not in cal:
        raise UserError(f"{path}: analysis = \"calibration\" needs calibration.target_average_torque_Nmm")
    dens = grid.get("materials.infill.density_kg_m3")
    if not dens or len(dens) != 2:
        raise UserError(f"{path}: analysis = \"calibration\" needs grid.\"materials.infill.density_kg_m3\" "
                        f"with two densities, got {dens!r}")
    return cal


def analyse_sweep(sw, rows, out: Path) -> dict:
    """A sweep's calibration (``analysis = "calibration"``): the two-density fit of the seed means
    (as :func:`calibrate`, each run a task of the sweep)."""
    key = "materials.infill.density_kg_m3"
    densities = [float(x) for x in dict.fromkeys(r[key] for r in rows)]
    runs = [{"density_kg_m3": float(r[key]), "seed": r["seed"], "average_torque_Nmm": r["average_torque_Nmm"],
             "maximum_torque_Nmm": r["maximum_torque_Nmm"]} for r in rows]
    if len(densities) != 2:
        raise ValueError(f"calibration needs runs at two densities, have {densities}")
    cal = sw["calibration"]
    res, mean = calibration_from_runs(runs, densities, float(cal["target_average_torque_Nmm"]),
                                      cal.get("target_maximum_torque_Nmm"))
    res["case"] = sw["variants"][0]["base"]
    _plot(out, res, mean, densities)
    return res
