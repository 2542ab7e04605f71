"""A seed ensemble of the rotation set beside the thesis's lab figures, as the thesis
compares them (section 4.1, 5.1): the maximum and average torque against the lab targets its
App. D formula implies, the initial ascending slope (0-2 s) and the descending slope (2-60 s)
against the ten lab repeats of Table 4.1, and the ensemble's spread (standard deviation over
the seeds) against the lab's repeat scatter of Table 5.1.  ``turf`` picks the lab column:
``"infill"`` (infill alone; Table 4.1 has no descending slope for it, so the model's is shown
without a lab figure) or ``"grass+infill"``.

The lab's own repeats are what a model ensemble is compared with: a figure of the model is
"within the lab" when its ensemble mean lies within the lab repeats' range (Table 4.1) and
the mean's 95 % interval (mean +- 2 SE) overlaps the lab mean's (for the slope; the lab's
ten repeats give a mean and an SE).  The targets (113.6 / 391.7 N·mm) are not measurements
printed in the thesis: they are what its App. D formula needs to return its 9615.2 kg/m3 from
its own two runs (``studies/calibrate-density``); a user's load frame gives the real ones.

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

#: the lab figures by turf: Table 4.1's slopes of the ten repeats [N·mm/s] (no descending slope
#: for infill alone), its DEM run's initial slope, Table 5.1's standard deviations [N·mm] by
#: stud depth [mm], and the targets that return the thesis's calibrated density from its own two
#: runs (infill: 9615.2 kg/m3, studies/calibrate-density; grass+infill: 65226 kg/m3,
#: studies/calibrate-grass-density)
LAB = {
    "infill": {"initial_slope": LAB_INITIAL_SLOPE_NMM_S, "descending_slope": None,
               "thesis_dem_initial_slope": THESIS_DEM_INITIAL_SLOPE_NMM_S, "sd": LAB_SD_NMM, "target": LAB_TARGET_NMM},
    "grass+infill": {
        "initial_slope": (211.1, 255.01, 204.9, 146.1, 311.4, 171.7, 153.2, 275.5, 195.9, 288.9),
        "descending_slope": (23.1, 27.1, 23.6, 14.6, 33.5, 19.4, 14.6, 24.5, 22.1, 32.8),
        "thesis_dem_initial_slope": 239.0,
        "sd": {17.0: {"average": 276.0, "maximum": 475.0}, 19.05: {"average": 687.0, "maximum": 1068.0}},
        "target": {"average": 967.2, "maximum": 1932.6}},
}


def _stats(v) -> dict:
    a = np.asarray([x for x in v if x is not None and np.isfinite(x)], float)
    n = len(a)
    sd = float(a.std(ddof=1)) if n > 1 else float("nan")
    return {"n": n, "mean": float(a.mean()) if n else float("nan"), "sd": sd,
            "se": sd / math.sqrt(n) if n > 1 else float("nan"), "values": a.tolist()}


def _slope(per_seed: dict, which: str, rate_deg_s: float):
    """A slope per seed in N·mm/s at 1 deg/s: per degree as it is, or per second over the rate."""
    if f"{which}_slope_Nmm_per_deg" in per_seed:  # per degree = per second at 1 deg/s
        return list(per_seed[f"{which}_slope_Nmm_per_deg"])
    if f"{which}_slope_Nmm_per_s" in per_seed:
        return [x / rate_deg_s if x is not None else None for x in per_seed[f"{which}_slope_Nmm_per_s"]]
    return None


def _slope_row(figure: str, s: dict, repeats, thesis_dem=None) -> dict:
    """A model slope (ensemble stats) against the lab's repeats (or none)."""
    row = {"figure": figure, "model_mean": s["mean"], "model_se": s["se"], "model_sd": s["sd"]}
    if repeats is None:
        return {**row, "lab": None, "lab_kind": "not in Table 4.1 for this turf", "difference": None,
                "difference_se": None, "within_2se": None}
    lab = _stats(repeats)
    d_se = math.hypot(s["se"], lab["se"])
    row.update({"lab": lab["mean"], "lab_se": lab["se"], "lab_range": [min(repeats), max(repeats)],
                "lab_kind": "Table 4.1, 10 repeats", "difference": s["mean"] - lab["mean"], "difference_se": d_se,
                "within_2se": bool(abs(s["mean"] - lab["mean"]) <= 2 * d_se),
                "within_lab_range": bool(min(repeats) <= s["mean"] <= max(repeats))})
    if thesis_dem is not None:
        row["thesis_dem"] = thesis_dem
    return row


def compare(per_seed: dict, seeds, rate_deg_s: float = 1.0, turf: str = "infill") -> dict:
    """``per_seed``: {metric: [value per seed]} with ``average_torque_Nmm``,
    ``maximum_torque_Nmm``, ``initial_slope_Nmm_per_deg`` (or ``initial_slope_Nmm_per_s`` at
    ``rate_deg_s``) and, where present, ``descending_slope_Nmm_per_deg`` (or ``_per_s``);
    ``turf``: ``"infill"`` or ``"grass+infill"``, the lab column.  Returns the comparison
    table (see the module docstring)."""
    if turf not in LAB:
        raise ValueError(f"turf {turf!r}: expected one of {', '.join(LAB)}")
    lab_fig = LAB[turf]
    model = {"average": _stats(per_seed["average_torque_Nmm"]), "maximum": _stats(per_seed["maximum_torque_Nmm"]),
             "initial_slope": _stats(_slope(per_seed, "initial", rate_deg_s))}
    desc = _slope(per_seed, "descending", rate_deg_s)
    if desc is not None:
        model["descending_slope"] = _stats(desc)
    lab_slope = _stats(lab_fig["initial_slope"])
    rows = []
    for key in ("average", "maximum"):
        m, target = model[key], lab_fig["target"][key]
        rows.append({"figure": f"{key} torque [N·mm]", "model_mean": m["mean"], "model_se": m["se"],
                     "model_sd": m["sd"], "lab": target, "lab_kind": "target (App. D formula)",
                     "difference": m["mean"] - target, "difference_se": m["se"],
                     "within_2se": bool(abs(m["mean"] - target) <= 2 * m["se"])})
    rows.append(_slope_row("initial slope 0-2 deg [N·mm/s at 1 deg/s]", model["initial_slope"],
                           lab_fig["initial_slope"], lab_fig["thesis_dem_initial_slope"]))
    if "descending_slope" in model:
        rows.append(_slope_row("descending slope 2-60 deg [N·mm/s at 1 deg/s]", model["descending_slope"],
                               lab_fig["descending_slope"]))
    from scipy.stats import chi2
    spread = []
    for key in ("average", "maximum"):
        sd = model[key]["sd"]
        n = model[key]["n"]
        # the sd's 95 % interval from the chi-square distribution of (n - 1) s^2 / sigma^2
        lo = sd * math.sqrt((n - 1) / chi2.ppf(0.975, n - 1)) if n > 1 else float("nan")
        hi = sd * math.sqrt((n - 1) / chi2.ppf(0.025, n - 1)) if n > 1 else float("nan")
        spread.append({"figure": f"{key} torque sd [N·mm]", "model_sd": sd, "model_sd_ci95": [lo, hi],
                       "lab_sd_17mm": lab_fig["sd"][17.0][key], "lab_sd_19mm": lab_fig["sd"][19.05][key]})
    return {"seeds": list(seeds), "turf": turf, "model": model, "lab_initial_slope": lab_slope, "rows": rows,
            "spread": spread}


def markdown(res: dict) -> str:
    L = [f"Seeds {', '.join(str(s) for s in res['seeds'])} (mean ± SE over the seeds); lab: "
         f"{res.get('turf', 'infill')}.", "",
         "| figure | model | lab | difference | within 2 SE |", "|---|---|---|---|---|"]
    for r in res["rows"]:
        if r["lab"] is None:
            L.append(f"| {r['figure']} | {r['model_mean']:.1f} ± {r['model_se']:.1f} | ({r['lab_kind']}) | | |")
            continue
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
    lab_fig = LAB[res.get("turf", "infill")]
    slopes = [("initial_slope", "initial slope, 0-2 deg [N·mm/s]", lab_fig["initial_slope"])]
    if "descending_slope" in res["model"]:
        slopes.append(("descending_slope", "descending slope, 2-60 deg [N·mm/s]", lab_fig["descending_slope"]))
    fig, ax = plt.subplots(1, 2 + len(slopes), figsize=(4 * (2 + len(slopes)), 3.8))
    for k, key in enumerate(("average", "maximum")):
        m, target, sd = res["model"][key], lab_fig["target"][key], lab_fig["sd"][17.0][key]
        ax[k].errorbar([0], [m["mean"]], yerr=[2 * m["se"]], fmt="o", capsize=4, label="model, mean ± 2 SE")
        ax[k].plot(np.zeros(len(m["values"])) + 0.08, m["values"], ".", color="C0", alpha=0.6, label="seeds")
        ax[k].axhline(target, color="k", ls=":", label="lab target (App. D)")
        ax[k].axhspan(target - sd, target + sd, color="k", alpha=0.1, label="± lab sd (Table 5.1, 17 mm)")
        ax[k].set_xticks([])
        ax[k].set_ylabel(f"{key} torque [N·mm]")
        ax[k].legend(fontsize=7)
    for j, (key, label, repeats) in enumerate(slopes):
        a = ax[2 + j]
        s = res["model"][key]
        a.errorbar([0], [s["mean"]], yerr=[2 * s["se"]], fmt="o", capsize=4, label="model, mean ± 2 SE")
        a.plot(np.zeros(len(s["values"])) + 0.08, s["values"], ".", color="C0", alpha=0.6)
        if repeats is not None:
            lab = _stats(repeats)
            a.errorbar([1], [lab["mean"]], yerr=[2 * lab["se"]], fmt="s", color="k", capsize=4, label="lab, mean ± 2 SE")
            a.plot(np.ones(len(lab["values"])) + 0.08, lab["values"], ".", color="k", alpha=0.6, label="lab repeats")
            a.set_xticks([0, 1], ["model", "lab (Table 4.1)"])
        else:
            a.set_xticks([0], ["model (no lab figure)"])
        if key == "initial_slope":
            a.plot([0.5], [lab_fig["thesis_dem_initial_slope"]], "x", color="C3", label="thesis DEM")
        a.set_ylabel(label)
        a.legend(fontsize=7)
    fig.suptitle(f"{res.get('turf', 'infill')}: seeds {', '.join(str(x) for x in res['seeds'])}", fontsize=9)
    fig.tight_layout()
    atomic_savefig(fig, path, dpi=120)


def from_ensemble(ensemble_json: Path, out: Path, turf: str = "infill") -> dict:
    """The comparison of an ensemble written by ``studsim run CASE --seeds ...``
    (``ensemble.json``) with the lab's ``turf`` column: ``lab_comparison.{md,json,png}`` under ``out``."""
    import json
    d = json.loads(Path(ensemble_json).read_text())
    per = {k: v["values"] for k, v in d["metrics"].items() if isinstance(v, dict) and "values" in v}
    res = compare(per, d["seeds"], turf=turf)
    res["ensemble"] = str(ensemble_json)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "lab_comparison.md", markdown(res))
    atomic_write_json(out / "lab_comparison.json", res)
    plot(res, out / "lab_comparison.png")
    return res
