"""A seed ensemble of the infill rotation set beside the thesis's lab figures, as the thesis
compares them (section 4.1, 5.1): the maximum and average torque against the lab targets its
App. D formula implies, the initial ascending slope (0-2 s) against the ten lab repeats of
Table 4.1, and the ensemble's spread (standard deviation over the seeds) against the lab's
repeat scatter of Table 5.1.

The lab's own repeats are what a model ensemble is compared with: a figure of the model is
"within the lab" when its ensemble mean lies within the lab repeats' range (Table 4.1) and
the mean's 95 % interval (mean +- 2 SE) overlaps the lab mean's (for the slope; the lab's
ten repeats give a mean and an SE).  The targets (113.6 / 391.7 N·mm) are not measurements
printed in the thesis: they are what its App. D formula needs to return its 9615.2 kg/m3 from
its own two runs (``cases/calibrate-density``); a user's load frame gives the real ones.

Units: N·mm, N·mm/s at the thesis's 1 deg/s (the ensemble's slope per degree times 1 deg/s
when it ran at another rate).
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..io.outputs import atomic_savefig, atomic_write_json, atomic_write_text

#: Table 4.1: the initial ascending slope (0-2 s) of the ten lab repeats, infill alone [N·mm/s]
LAB_INITIAL_SLOPE_NMM_S = (33.1, 66.0, 25.6, 22.7, 41.5, 26.3, 3.2, 107.2, 21.9, 63.8)
#: Table 4.1: the thesis's DEM run's initial slope [N·mm/s]
THESIS_DEM_INITIAL_SLOPE_NMM_S = 30.7
#: Table 5.1: the lab's standard deviations, infill alone [N·mm], by stud depth [mm]
LAB_SD_NMM = {17.0: {"average": 35.0, "maximum": 60.0}, 19.05: {"average": 95.0, "maximum": 259.0}}
#: the lab targets the App. D formula implies (studsim.io.plots.THESIS_LAB_ROTATION_NMM)
LAB_TARGET_NMM = {"average": 113.6, "maximum": 391.7}


def _stats(v) -> dict:
    a = np.asarray([x for x in v if x is not None and np.isfinite(x)], float)
    n = len(a)
    sd = float(a.std(ddof=1)) if n > 1 else float("nan")
    return {"n": n, "mean": float(a.mean()) if n else float("nan"), "sd": sd,
            "se": sd / math.sqrt(n) if n > 1 else float("nan"), "values": a.tolist()}


def compare(per_seed: dict, seeds, rate_deg_s: float = 1.0) -> dict:
    """``per_seed``: {metric: [value per seed]} with ``average_torque_Nmm``,
    ``maximum_torque_Nmm`` and ``initial_slope_Nmm_per_deg`` (or ``initial_slope_Nmm_per_s``
    at ``rate_deg_s``); returns the comparison table (see the module docstring)."""
    if "initial_slope_Nmm_per_deg" in per_seed:  # per degree = per second at 1 deg/s
        slope = list(per_seed["initial_slope_Nmm_per_deg"])
    else:
        slope = [x / rate_deg_s if x is not None else None for x in per_seed["initial_slope_Nmm_per_s"]]
    model = {"average": _stats(per_seed["average_torque_Nmm"]), "maximum": _stats(per_seed["maximum_torque_Nmm"]),
             "initial_slope": _stats(slope)}
    lab_slope = _stats(LAB_INITIAL_SLOPE_NMM_S)
    rows = []
    for key in ("average", "maximum"):
        m, target = model[key], LAB_TARGET_NMM[key]
        rows.append({"figure": f"{key} torque [N·mm]", "model_mean": m["mean"], "model_se": m["se"],
                     "model_sd": m["sd"], "lab": target, "lab_kind": "target (App. D formula)",
                     "difference": m["mean"] - target, "difference_se": m["se"],
                     "within_2se": bool(abs(m["mean"] - target) <= 2 * m["se"])})
    s = model["initial_slope"]
    d_se = math.hypot(s["se"], lab_slope["se"])
    rows.append({"figure": "initial slope 0-2 deg [N·mm/s at 1 deg/s]", "model_mean": s["mean"], "model_se": s["se"],
                 "model_sd": s["sd"], "lab": lab_slope["mean"], "lab_se": lab_slope["se"],
                 "lab_range": [min(LAB_INITIAL_SLOPE_NMM_S), max(LAB_INITIAL_SLOPE_NMM_S)],
                 "lab_kind": "Table 4.1, 10 repeats", "difference": s["mean"] - lab_slope["mean"],
                 "difference_se": d_se, "within_2se": bool(abs(s["mean"] - lab_slope["mean"]) <= 2 * d_se),
                 "within_lab_range": bool(min(LAB_INITIAL_SLOPE_NMM_S) <= s["mean"] <= max(LAB_INITIAL_SLOPE_NMM_S)),
                 "thesis_dem": THESIS_DEM_INITIAL_SLOPE_NMM_S})
    from scipy.stats import chi2
    spread = []
    for key in ("average", "maximum"):
        sd = model[key]["sd"]
        n = model[key]["n"]
        # the sd's 95 % interval from the chi-square distribution of (n - 1) s^2 / sigma^2
        lo = sd * math.sqrt((n - 1) / chi2.ppf(0.975, n - 1)) if n > 1 else float("nan")
        hi = sd * math.sqrt((n - 1) / chi2.ppf(0.025, n - 1)) if n > 1 else float("nan")
        spread.append({"figure": f"{key} torque sd [N·mm]", "model_sd": sd, "model_sd_ci95": [lo, hi],
                       "lab_sd_17mm": LAB_SD_NMM[17.0][key], "lab_sd_19mm": LAB_SD_NMM[19.05][key]})
    return {"seeds": list(seeds), "model": model, "lab_initial_slope": lab_slope, "rows": rows, "spread": spread}


def markdown(res: dict) -> str:
    L = [f"Seeds {', '.join(str(s) for s in res['seeds'])} (mean ± SE over the seeds).", "",
         "| figure | model | lab | difference | within 2 SE |", "|---|---|---|---|---|"]
    for r in res["rows"]:
        lab = f"{r['lab']:.1f}" + (f" ± {r['lab_se']:.1f} (range {r['lab_range'][0]:g}-{r['lab_range'][1]:g})"
                                   if "lab_se" in r else "") + f" ({r['lab_kind']})"
        L.append(f"| {r['figure']} | {r['model_mean']:.1f} ± {r['model_se']:.1f} | {lab} | "
                 f"{r['difference']:+.1f} ± {r['difference_se']:.1f} | {'yes' if r['within_2se'] else 'no'} |")
    L += ["", "| spread | model sd (95 % interval) | lab sd, 17 mm depth | lab sd, 19.05 mm |", "|---|---|---|---|"]
    for r in res["spread"]:
        L.append(f"| {r['figure']} | {r['model_sd']:.1f} ({r['model_sd_ci95'][0]:.1f}-{r['model_sd_ci95'][1]:.1f}) | "
                 f"{r['lab_sd_17mm']:g} | {r['lab_sd_19mm']:g} |")
    return "\n".join(L) + "\n"


def plot(res: dict, path: Path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 3, figsize=(12, 3.8))
    for k, key in enumerate(("average", "maximum")):
        m = res["model"][key]
        ax[k].errorbar([0], [m["mean"]], yerr=[2 * m["se"]], fmt="o", capsize=4, label="model, mean ± 2 SE")
        ax[k].plot(np.zeros(len(m["values"])) + 0.08, m["values"], ".", color="C0", alpha=0.6, label="seeds")
        ax[k].axhline(LAB_TARGET_NMM[key], color="k", ls=":", label="lab target (App. D)")
        ax[k].axhspan(LAB_TARGET_NMM[key] - LAB_SD_NMM[17.0][key], LAB_TARGET_NMM[key] + LAB_SD_NMM[17.0][key],
                      color="k", alpha=0.1, label="± lab sd (Table 5.1, 17 mm)")
        ax[k].set_xticks([])
        ax[k].set_ylabel(f"{key} torque [N·mm]")
        ax[k].legend(fontsize=7)
    s, lab = res["model"]["initial_slope"], res["lab_initial_slope"]
    ax[2].errorbar([0], [s["mean"]], yerr=[2 * s["se"]], fmt="o", capsize=4, label="model, mean ± 2 SE")
    ax[2].plot(np.zeros(len(s["values"])) + 0.08, s["values"], ".", color="C0", alpha=0.6)
    ax[2].errorbar([1], [lab["mean"]], yerr=[2 * lab["se"]], fmt="s", color="k", capsize=4, label="lab, mean ± 2 SE")
    ax[2].plot(np.ones(len(lab["values"])) + 0.08, lab["values"], ".", color="k", alpha=0.6, label="lab repeats")
    ax[2].plot([0.5], [THESIS_DEM_INITIAL_SLOPE_NMM_S], "x", color="C3", label="thesis DEM")
    ax[2].set_xticks([0, 1], ["model", "lab (Table 4.1)"])
    ax[2].set_ylabel("initial slope, 0-2 deg [N·mm/s]")
    ax[2].legend(fontsize=7)
    fig.tight_layout()
    atomic_savefig(fig, path, dpi=120)


def from_ensemble(ensemble_json: Path, out: Path) -> dict:
    """The comparison of an ensemble written by ``studsim run CASE --seeds ...``
    (``ensemble.json``): ``lab_comparison.{md,json,png}`` under ``out``."""
    import json
    d = json.loads(Path(ensemble_json).read_text())
    per = {k: v["values"] for k, v in d["metrics"].items() if isinstance(v, dict) and "values" in v}
    res = compare(per, d["seeds"])
    res["ensemble"] = str(ensemble_json)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "lab_comparison.md", markdown(res))
    atomic_write_json(out / "lab_comparison.json", res)
    plot(res, out / "lab_comparison.png")
    return res
