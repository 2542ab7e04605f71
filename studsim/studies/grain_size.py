"""The grain-size study: the same rotation at several grain sets, each an ensemble of seeds.

A sweep with ``analysis = "grain-size"`` has one variant per grain set (``bed.radius_m`` for
monodisperse beds, ``bed.size_distribution`` with ``bed.coarse_graining`` for sieve curves);
each run's row carries its grain set's mass-median diameter ``grain_d50_mm`` (from
``summary.json``'s ``grains``).  Per grain set this module reports, over the seeds:

- the average and maximum torque, the start torque (mean, standard error sd / sqrt n, and
  the root mean square: by the mirror symmetry of the lowering, round studs on a ring in a
  statistically isotropic bed, the start torque's expected value is zero, so its RMS is the
  size of what the lowering leaves on the studs), the lowering's final force;
- the fraction of runs that start jammed (|start torque| above
  :data:`studsim.studies.shapes.JAM_THRESHOLD_NMM`, the stud-shape study's threshold), with
  its binomial standard error;
- the pinch measure: the largest sphere-stud overlap at the end of the lowering as a
  fraction of that sphere's radius (``pinch_max_overlap_fraction``), its mean, and the
  fraction of runs in which it exceeds :data:`PINCH_FRACTION`; the number of spheres
  pinched beyond it (``pinched_spheres``);
- the seed spread: the coefficient of variation of the average torque (sd / mean) with its
  large-sample standard error cv sqrt(1 / (2 (n - 1)) + cv^2 / n);
- the cost: spheres, steps, particle-steps and wall time per run.

Where three or more monodisperse sizes have at least two runs each, each torque and force
metric is fitted as m(d) = m0 + c d (weighted least squares in the diameter d, weights
1 / se^2) and evaluated at the real infill's mass-median diameter (Table 3.1,
:data:`dem.grains.TABLE_3_1`), with the fit's standard error and its chi^2 per degree of
freedom (a value well above 1 says the straight line does not hold and the extrapolation is
not to be used).  The extrapolation is tested where it can be: the line through the coarser
sets predicts the finest one, against what it measured (:func:`finest_left_out`).  Beside it,
the change from each size to the next finer one with its SE (:func:`halvings`) and whether
the two finest sizes agree within 2 SE (a sign of convergence in the grain size, not a proof).

Outputs beside ``sweep.csv``: ``grain_size.md`` (the table), ``grain_size.png`` (each metric
against d50 with error bars) and ``analysis.grain_size`` in ``sweep.json``.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..io.outputs import atomic_savefig, atomic_write_text

from ..scene_build import PINCH_FRACTION  # the threshold of summary.json's pinched_spheres
FITTED = ("average_torque_Nmm", "maximum_torque_Nmm", "lowering_final_force_up_N")
MEASURES = (("average_torque_Nmm", "average torque [N·mm]"), ("maximum_torque_Nmm", "maximum torque [N·mm]"),
            ("start_torque_Nmm", "start torque [N·mm]"), ("initial_slope_Nmm_per_deg", "initial slope [N·mm/deg]"),
            ("lowering_final_force_up_N", "lowering force [N]"),
            ("pinch_max_overlap_fraction", "largest overlap / radius"), ("pinched_spheres", "spheres pinched"),
            ("bed_top_mm", "levelled bed top [mm]"), ("tip_depth_mm", "tips' final depth below it [mm]"),
            ("tip_above_floor_mm", "tips' final height above the floor [mm]"))


def _vals(rows, key):
    return np.array([float(r[key]) for r in rows if r.get(key) is not None and np.isfinite(float(r[key]))])


def _stat(a: np.ndarray) -> dict:
    n = len(a)
    if not n:
        return {"n": 0, "mean": None, "sd": None, "se": None}
    sd = float(a.std(ddof=1)) if n > 1 else float("nan")
    return {"n": n, "mean": float(a.mean()), "sd": sd, "se": sd / math.sqrt(n) if n > 1 else float("nan")}


def _fraction(k: int, n: int) -> dict:
    p = k / n if n else float("nan")
    return {"k": k, "n": n, "p": p, "se": math.sqrt(p * (1 - p) / n) if n else float("nan")}


def group(rows: list[dict], jam_Nmm: float) -> dict:
    """The figures of one grain set's runs (see the module docstring)."""
    g = {"n": len(rows), "seeds": sorted(int(r["seed"]) for r in rows)}
    d50 = _vals(rows, "grain_d50_mm")
    g["d50_mm"] = float(d50.mean()) if len(d50) else None
    rmin = _vals(rows, "grain_r_min_mm")
    g["r_min_mm"] = float(rmin.min()) if len(rmin) else None
    g["distribution"] = rows[0].get("grain_distribution")
    for key, _ in MEASURES:
        g[key] = _stat(_vals(rows, key))
    st = _vals(rows, "start_torque_Nmm")
    g["start_torque_rms_Nmm"] = float(np.sqrt(np.mean(st ** 2))) if len(st) else None
    g["jammed"] = _fraction(int(np.sum(np.abs(st) > jam_Nmm)), len(st))
    pm = _vals(rows, "pinch_max_overlap_fraction")
    g["pinch_exceeded"] = _fraction(int(np.sum(pm > PINCH_FRACTION)), len(pm))
    a = g["average_torque_Nmm"]
    if a["n"] > 1 and a["mean"]:
        cv = a["sd"] / abs(a["mean"])
        g["cv_average"] = {"cv": cv, "se": cv * math.sqrt(1 / (2 * (a["n"] - 1)) + cv ** 2 / a["n"])}
    else:
        g["cv_average"] = {"cv": None, "se": None}
    for key in ("spheres", "steps", "wall_time_s"):
        v = _vals(rows, key)
        g[key] = float(v.mean()) if len(v) else None
    g["particle_steps"] = g["spheres"] * g["steps"] if g["spheres"] and g["steps"] else None
    return g


def _mono_points(groups: dict, key: str) -> list[tuple[float, float, float]]:
    """(d50 [mm], mean, se) of each monodisperse set with two or more runs, coarsest first."""
    pts = [(g["d50_mm"], g[key]["mean"], g[key]["se"]) for g in groups.values()
           if g["distribution"] == "monodisperse" and g[key]["n"] > 1 and g[key]["se"] and g[key]["se"] > 0]
    return sorted(pts, key=lambda t: -t[0])


def _line(pts, d_target_mm: float) -> dict:
    """m(d) = m0 + c d through ``pts`` (weights 1 / se^2) at ``d_target_mm``: value, its SE
    from the fit's covariance, slope, chi^2 per degree of freedom (None for two points)."""
    d, m, se = (np.array(x, float) for x in zip(*pts))
    A = np.column_stack([np.ones_like(d), d]) / se[:, None]
    coef, *_ = np.linalg.lstsq(A, m / se, rcond=None)
    cov = np.linalg.inv(A.T @ A)
    chi2 = float(np.sum(((m - (coef[0] + coef[1] * d)) / se) ** 2))
    x = np.array([1.0, d_target_mm])
    return {"d_mm": d_target_mm, "value": float(x @ coef), "se": float(math.sqrt(x @ cov @ x)),
            "slope_per_mm": float(coef[1]), "chi2_per_dof": chi2 / (len(d) - 2) if len(d) > 2 else None,
            "sizes_mm": d.tolist()}


def extrapolate(groups: dict, key: str, d_target_mm: float):
    """m(d) = m0 + c d fitted over the monodisperse sets (weights 1 / se^2), at d_target_mm;
    None with fewer than three sets of two or more runs."""
    pts = _mono_points(groups, key)
    return _line(pts, d_target_mm) if len(pts) >= 3 else None


def finest_left_out(groups: dict, key: str):
    """The extrapolation's own test: the line through the coarser monodisperse sets (two or
    more; with two it has no chi^2) evaluated at the finest set's d50, against what the finest
    set measured: the difference, its SE (the prediction's and the measurement's in
    quadrature), and whether it lies within 2 SE.  A line that cannot predict the finest set
    from the coarser ones is not to be trusted one halving further.  None with fewer than
    three sets."""
    pts = _mono_points(groups, key)
    if len(pts) < 3:
        return None
    d, m, se = pts[-1]
    pred = _line(pts[:-1], d)
    diff, dse = m - pred["value"], math.hypot(se, pred["se"])
    return {"finest_mm": d, "from_mm": pred["sizes_mm"], "predicted": pred["value"], "predicted_se": pred["se"],
            "measured": m, "measured_se": se, "difference": diff, "se": dse, "within_2se": bool(abs(diff) <= 2 * dse)}


def halvings(groups: dict, key: str) -> list[dict]:
    """The change from each monodisperse set to the next finer one (coarsest first): the
    difference of the means with its SE (independent ensembles), the diameter ratio, and
    whether the change is within 2 SE of none.  Changes that shrink by a steady factor per
    halving are what an extrapolation in d can rest on."""
    pts = _mono_points(groups, key)
    out = []
    for (d0, m0, s0), (d1, m1, s1) in zip(pts, pts[1:]):
        ch, se = m1 - m0, math.hypot(s0, s1)
        out.append({"from_mm": d0, "to_mm": d1, "ratio": d0 / d1, "change": ch, "se": se,
                    "within_2se_of_none": bool(abs(ch) <= 2 * se)})
    return out


def finest_two_agree(groups: dict, key: str):
    mono = sorted((g for g in groups.values() if g["distribution"] == "monodisperse" and g[key]["n"] > 1),
                  key=lambda g: g["d50_mm"])
    if len(mono) < 2:
        return None
    a, b = mono[0][key], mono[1][key]
    diff, se = a["mean"] - b["mean"], math.hypot(a["se"], b["se"])
    return {"d_mm": [mono[0]["d50_mm"], mono[1]["d50_mm"]], "difference": diff, "se": se,
            "within_2se": bool(abs(diff) <= 2 * se)}


def analyse(rows: list[dict], out: Path) -> dict:
    from dem.grains import TABLE_3_1
    from .shapes import JAM_THRESHOLD_NMM
    variants = list(dict.fromkeys(r["variant"] for r in rows))
    groups = {v: group([r for r in rows if r["variant"] == v], JAM_THRESHOLD_NMM) for v in variants}
    d_real = TABLE_3_1.d50_m * 1e3
    res = {"jam_threshold_Nmm": JAM_THRESHOLD_NMM, "pinch_fraction": PINCH_FRACTION, "real_infill_d50_mm": d_real,
           "groups": groups,
           "extrapolated": {k: extrapolate(groups, k, d_real) for k in FITTED},
           "finest_left_out": {k: finest_left_out(groups, k) for k in FITTED},
           "halvings": {k: halvings(groups, k) for k in FITTED},
           "finest_two": {k: finest_two_agree(groups, k) for k in FITTED}}
    atomic_write_text(out / "grain_size.md", markdown(res))
    _plot(out, res)
    return res


def _pm(s: dict, nd: int = 1) -> str:
    if s is None or s.get("mean") is None:
        return "-"
    se = s.get("se")
    return f"{s['mean']:.{nd}f} ± {se:.{nd}f}" if se is not None and np.isfinite(se) else f"{s['mean']:.{nd}f}"


def markdown(res: dict) -> str:
    lines = ["| grain set | d50 [mm] | runs (seeds) | average torque [N·mm] | maximum [N·mm] | start torque (RMS) "
             "[N·mm] | jammed | largest overlap / r | overlap > 0.2 | pinched spheres | CV of average | "
             "lowering force [N] | bed top [mm] | tips' depth [mm] | tips over the floor [mm] | spheres | steps | "
             "wall time [s] |",
             "|---" * 18 + "|"]
    for name, g in res["groups"].items():
        cv = g["cv_average"]
        cvs = f"{cv['cv']:.2f} ± {cv['se']:.2f}" if cv["cv"] is not None else "-"
        seeds = ",".join(str(s) for s in g["seeds"])
        lines.append(
            f"| {name} | {g['d50_mm']:.2f} | {g['n']} ({seeds}) | {_pm(g['average_torque_Nmm'])} | "
            f"{_pm(g['maximum_torque_Nmm'])} | {_pm(g['start_torque_Nmm'])} ({g['start_torque_rms_Nmm']:.0f}) | "
            f"{g['jammed']['k']}/{g['jammed']['n']} | {_pm(g['pinch_max_overlap_fraction'], 2)} | "
            f"{g['pinch_exceeded']['k']}/{g['pinch_exceeded']['n']} | {_pm(g['pinched_spheres'])} | {cvs} | "
            f"{_pm(g['lowering_final_force_up_N'])} | {_pm(g['bed_top_mm'], 2)} | {_pm(g['tip_depth_mm'], 2)} | "
            f"{_pm(g['tip_above_floor_mm'], 2)} | {g['spheres']:.0f} | {g['steps']:.0f} | "
            f"{g['wall_time_s']:.0f} |")
    lines.append("")
    lines.append(f"Mean ± standard error over the seeds; start torque: mean ± SE and (RMS); jammed: |start torque| > "
                 f"{res['jam_threshold_Nmm']:g} N·mm; overlap: the largest sphere-stud overlap at the end of the "
                 f"lowering over that sphere's radius.")
    lines.append("")
    for k, e in res["extrapolated"].items():
        if e is None:
            lines.append(f"- {k}: no extrapolation (fewer than three monodisperse sizes with two or more runs)")
        else:
            lines.append(f"- {k} at d = {e['d_mm']:.2f} mm (straight line in d over {e['sizes_mm']} mm): "
                         f"{e['value']:.1f} ± {e['se']:.1f}, chi^2/dof {e['chi2_per_dof']:.2f}")
    for k, hs in res.get("halvings", {}).items():
        if hs:
            lines.append(f"- {k}, change per step to the next finer set: " + "; ".join(
                f"{h['from_mm']:g} -> {h['to_mm']:g} mm: {h['change']:+.1f} ± {h['se']:.1f}" for h in hs))
    for k, t in res.get("finest_left_out", {}).items():
        if t is not None:
            lines.append(f"- {k}, the extrapolation's test: the line through {t['from_mm']} mm predicts "
                         f"{t['predicted']:.1f} ± {t['predicted_se']:.1f} at {t['finest_mm']:g} mm, measured "
                         f"{t['measured']:.1f} ± {t['measured_se']:.1f}: {t['difference']:+.1f} ± {t['se']:.1f} "
                         f"({'within' if t['within_2se'] else 'beyond'} 2 SE)")
    for k, f in res["finest_two"].items():
        if f is not None:
            lines.append(f"- {k}, the two finest sizes ({f['d_mm'][0]:g} and {f['d_mm'][1]:g} mm): difference "
                         f"{f['difference']:.1f} ± {f['se']:.1f} ({'within' if f['within_2se'] else 'beyond'} 2 SE)")
    return "\n".join(lines) + "\n"


def _plot(out: Path, res: dict):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    groups = res["groups"]
    fig, axes = plt.subplots(2, 3, figsize=(14, 7.5))
    kinds = {"monodisperse": ("o", "-"), None: ("s", "none")}

    def series(ax, key, label, pick=lambda g, k: (g[k]["mean"], g[k]["se"])):
        for mono in (True, False):
            gs = sorted([g for g in groups.values() if (g["distribution"] == "monodisperse") == mono
                         and g["d50_mm"] is not None], key=lambda g: g["d50_mm"])
            pts = [(g["d50_mm"], *pick(g, key)) for g in gs]
            pts = [p for p in pts if p[1] is not None]
            if not pts:
                continue
            x, y, e = zip(*pts)
            mk, ls = kinds["monodisperse" if mono else None]
            ax.errorbar(x, y, yerr=[v if v is not None and np.isfinite(v) else 0 for v in e], marker=mk, ls=ls,
                        capsize=3, label=f"{label} ({'spheres' if mono else 'sieve curve, coarse-grained'})")

    from matplotlib.ticker import FixedLocator, NullLocator, ScalarFormatter

    def finish(ax, ylabel):
        ax.set_xscale("log")
        ax.set_xlim(0.7, 11.0)
        ax.xaxis.set_major_locator(FixedLocator([0.5, 1, 2, 4, 8]))
        ax.xaxis.set_minor_locator(NullLocator())
        ax.xaxis.set_major_formatter(ScalarFormatter())
        ax.axvline(res["real_infill_d50_mm"], color="k", ls=":", lw=1)
        ax.set_xlabel("grain d50 [mm] (dotted: the real infill)")
        ax.set_ylabel(ylabel)
        ax.legend(fontsize=7)

    series(axes[0, 0], "average_torque_Nmm", "average")
    series(axes[0, 0], "maximum_torque_Nmm", "maximum")
    for k, e in res["extrapolated"].items():
        if e is not None and k != "lowering_final_force_up_N" and e["chi2_per_dof"] < 3:
            axes[0, 0].errorbar([e["d_mm"]], [e["value"]], yerr=[e["se"]], marker="*", ms=10, color="k",
                                ls="none", capsize=3)
    finish(axes[0, 0], "torque [N·mm] (star: extrapolated)")
    series(axes[0, 1], "start_torque_Nmm", "start torque, mean")
    series(axes[0, 1], "start_torque_Nmm", "start torque, RMS", lambda g, k: (g["start_torque_rms_Nmm"], None))
    axes[0, 1].axhline(0, color="k", lw=0.5)
    finish(axes[0, 1], "torque at the rotation's start [N·mm]")
    series(axes[0, 2], "cv_average", "CV of the average torque", lambda g, k: (g[k]["cv"], g[k]["se"]))
    finish(axes[0, 2], "sd / mean over the seeds")
    series(axes[1, 0], "jammed", "started jammed", lambda g, k: (g[k]["p"], g[k]["se"]))
    series(axes[1, 0], "pinch_exceeded", f"overlap > {PINCH_FRACTION:g} r", lambda g, k: (g[k]["p"], g[k]["se"]))
    finish(axes[1, 0], "fraction of runs")
    series(axes[1, 1], "lowering_final_force_up_N", "lowering force")
    finish(axes[1, 1], "force at the end of the lowering [N]")
    series(axes[1, 2], "wall_time_s", "wall time a run", lambda g, k: (g[k], None))
    finish(axes[1, 2], "wall time [s]")
    axes[1, 2].set_yscale("log")
    fig.suptitle("Grain-size study: mean ± SE over the seeds of each grain set")
    fig.tight_layout()
    atomic_savefig(fig, out / "grain_size.png", dpi=110)


RESULT_KEY = "grain_size"  # as a sweep's analysis (studsim.studies.sweep.ANALYSES)


def analyse_sweep(sw, rows, out: Path) -> dict:
    return analyse(rows, out)
