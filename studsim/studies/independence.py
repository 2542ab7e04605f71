"""Independence studies: does a cheaper setting (a faster protocol, a smaller box, a coarser
coupling) give the same answer as the reference one?  A sweep with ``analysis =
"independence"`` varies one key over a grid, each value an ensemble of seeds, and this
module compares every value's ensemble with the reference value's.

Per metric and value: the mean, standard error (sd / sqrt n) and seeds; the difference to
the reference mean with its standard error sqrt(se^2 + se_ref^2) and Welch's t-test; the
paired difference over the seeds both have (the same seed builds the same bed, so the
pairs share the bed and differ only in the setting) with its standard error; whether the
difference is within 2 SE and within ``tolerance_percent`` of the reference mean, and
whether the ensembles could resolve a change of that size at all (2 SE of the difference
below the tolerance).  A value *passes* when every metric is within 2 SE of the reference
(Welch); the accepted value is the last of an unbroken run of passing values going away
from the reference (``accept = "largest"`` or ``"smallest"``), and is stated a second
time for the stricter test (within 2 SE and within the tolerance).  A pass says that no
difference larger than the stated 2 SE was found, not that there is none: the tables give
the size of the difference the ensembles can see.

The sweep file::

    analysis = "independence"
    [grid]
    "protocol.time_scale" = [1.0, 3.0, 10.0, 30.0]
    [independence]
    reference = 1.0                 # the grid value the others are compared with
    accept = "largest"              # largest | smallest: the direction that is cheaper
    tolerance_percent = 5.0
    metrics = ["average_torque_Nmm", "maximum_torque_Nmm", "lowering_final_force_up_N"]
    accept_on = ["average_torque_Nmm", "maximum_torque_Nmm"]   # the metrics that decide (default: all)
    fit_order = false               # true: the observed order of each metric's difference

With ``fit_order = true`` (a convergence study: the reference is the finest setting, e.g.
``coupling.n_sub`` = 25 of 25 ... 400), each metric's observed order is the least-squares
slope of log|difference| against log(value) over the values whose difference exceeds 2 SE
(Welch) and needs two such values: a difference inside the seed noise says nothing about
the order.  The same rule as ``studsim convergence --seeds``.

With ``subset = {metric = "lowering_final_force_up_N", max = 215.0, why = "..."}`` the
same tables are made a second time on the runs whose metric lies within [min, max] (the
runs whose lowering left no grain pinched, say): a condition that splits the ensembles
into populations compares like with like.

Several metrics tested at 2 SE each fail by chance more often than one (about one in five
for four independent metrics with no real difference); ``accept_on`` names the metrics the
study is about, the others are reported beside them.

Outputs beside ``sweep.csv``: ``independence.md`` (the tables and the accepted values),
``independence_<variant>.png`` (each metric against the value, mean +- SE, the reference
band of +- tolerance), and ``analysis.independence`` in ``sweep.json``.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..errors import UserError
from ..io.outputs import atomic_savefig, atomic_write_text

KEYS = {"key", "reference", "accept", "tolerance_percent", "metrics", "accept_on", "subset", "fit_order"}
DEFAULT_METRICS = ("average_torque_Nmm", "maximum_torque_Nmm", "start_torque_Nmm", "initial_slope_Nmm_per_deg")


def settings(path, section: dict, grid: dict) -> dict:
    """The ``[independence]`` section checked against the grid (one line naming the key on error)."""
    for k in section:
        if k not in KEYS:
            raise UserError(f"{path}: unknown key 'independence.{k}' (known: {', '.join(sorted(KEYS))})")
    key = section.get("key", next(iter(grid)) if len(grid) == 1 else None)
    if key not in grid:
        raise UserError(f"{path}: 'independence.key' = {key!r}: must name the grid key that is varied "
                        f"(grid: {', '.join(grid) or 'none'})")
    ref = section.get("reference")
    if ref not in grid[key]:
        raise UserError(f"{path}: 'independence.reference' = {ref!r}: must be one of grid.\"{key}\" = {grid[key]!r}")
    accept = section.get("accept", "largest")
    if accept not in ("largest", "smallest"):
        raise UserError(f"{path}: 'independence.accept' = {accept!r}: expected largest or smallest")
    tol = section.get("tolerance_percent", 5.0)
    if not isinstance(tol, (int, float)) or isinstance(tol, bool) or not tol > 0:
        raise UserError(f"{path}: 'independence.tolerance_percent' = {tol!r}: must be a number > 0")
    metrics = section.get("metrics", list(DEFAULT_METRICS))
    if not isinstance(metrics, list) or not metrics or not all(isinstance(m, str) for m in metrics):
        raise UserError(f"{path}: 'independence.metrics' = {metrics!r}: must be a list of summary keys")
    accept_on = section.get("accept_on", metrics)
    if not isinstance(accept_on, list) or not accept_on or any(m not in metrics for m in accept_on):
        raise UserError(f"{path}: 'independence.accept_on' = {accept_on!r}: must be a list of some of the metrics "
                        f"({', '.join(metrics)})")
    subset = section.get("subset")
    if subset is not None:
        if not (isinstance(subset, dict) and set(subset) <= {"metric", "min", "max", "why"} and "metric" in subset
                and ("min" in subset or "max" in subset)
                and all(isinstance(subset.get(k, 0.0), (int, float)) for k in ("min", "max"))):
            raise UserError(f"{path}: 'independence.subset' = {subset!r}: expected {{metric = \"...\", min = x and/or "
                            "max = y, why = \"...\"}}")
    fit_order = section.get("fit_order", False)
    if not isinstance(fit_order, bool):
        raise UserError(f"{path}: 'independence.fit_order' = {fit_order!r}: expected true or false")
    if fit_order and not all(isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0 for v in grid[key]):
        raise UserError(f"{path}: 'independence.fit_order' = true: grid.\"{key}\" = {grid[key]!r} must be numbers > 0")
    return {"key": key, "reference": ref, "accept": accept, "tolerance_percent": float(tol), "metrics": metrics,
            "accept_on": accept_on, "subset": subset, "fit_order": fit_order}


def order_fit(triples) -> tuple[float, list]:
    """The observed order of convergence: the slope of log|difference| against log(value)
    over ``triples`` of (value, difference, its standard error or None), fitted only to
    differences above two standard errors (a difference within the seed noise says nothing
    about the order; None: a deterministic difference, kept when non-zero) at positive
    values.  Returns (order, the (value, |difference|) points used); the order is NaN with
    fewer than two distinct values."""
    pts = []
    for x, d, se in triples:
        d = abs(float(d))
        if not (np.isfinite(d) and d > 0 and float(x) > 0):
            continue
        if se is not None and not (np.isfinite(se) and d > 2.0 * se):
            continue
        pts.append((float(x), d))
    order = (float(np.polyfit(np.log([x for x, _ in pts]), np.log([d for _, d in pts]), 1)[0])
             if len({x for x, _ in pts}) >= 2 else float("nan"))
    return order, pts


def observed_orders(table: list, ref, metrics) -> dict:
    """Per metric, ``order_fit`` over the values' Welch differences to the reference:
    ``order`` (NaN with fewer than two values beyond 2 SE), ``points`` the (value,
    |difference|) pairs used, ``values`` how many could have been."""
    out = {}
    for m in metrics:
        order, pts = order_fit((t["value"], t["metrics"][m]["difference"], t["metrics"][m]["difference_se"])
                               for t in table if t["value"] != ref)
        out[m] = {"order": order, "points": pts, "values": sum(1 for t in table if t["value"] != ref)}
    return out


def _stats(values: dict) -> dict:
    """{seed: value} -> mean, sd, se, n, seeds (finite values only)."""
    seeds = [s for s, v in values.items() if v is not None and np.isfinite(v)]
    v = np.array([values[s] for s in seeds], float)
    n = len(v)
    sd = float(v.std(ddof=1)) if n > 1 else float("nan")
    return {"mean": float(v.mean()) if n else float("nan"), "sd": sd, "se": sd / math.sqrt(n) if n > 1 else float("nan"),
            "n": n, "seeds": seeds, "values": [float(x) for x in v]}


def compare(a: dict, ref: dict, tol_percent: float) -> dict:
    """The difference of ensemble ``a`` ({seed: value}) to ``ref``: Welch and paired."""
    from scipy import stats as st
    sa, sr = _stats(a), _stats(ref)
    d = sa["mean"] - sr["mean"]
    se = math.sqrt(sa["se"] ** 2 + sr["se"] ** 2)
    p = float("nan")
    if sa["n"] > 1 and sr["n"] > 1 and (sa["sd"] > 0 or sr["sd"] > 0):
        p = float(st.ttest_ind(sa["values"], sr["values"], equal_var=False).pvalue)
    common = [s for s in sa["seeds"] if s in sr["seeds"]]
    pd = np.array([a[s] - ref[s] for s in common], float)
    paired_se = float(pd.std(ddof=1) / math.sqrt(len(pd))) if len(pd) > 1 else float("nan")
    scale = abs(sr["mean"])
    tol = tol_percent / 100.0 * scale
    return {**{k: sa[k] for k in ("mean", "se", "n", "seeds", "values")},
            "difference": d, "difference_se": se, "difference_percent": 100.0 * d / scale if scale else float("nan"),
            "welch_p": p, "paired_n": len(pd), "paired_difference": float(pd.mean()) if len(pd) else float("nan"),
            "paired_difference_se": paired_se,
            "within_2se": bool(abs(d) <= 2.0 * se) if np.isfinite(se) else False,
            "within_tolerance": bool(abs(d) <= tol),
            "resolves_tolerance": bool(2.0 * se <= tol) if np.isfinite(se) else False}


def in_subset(row: dict, subset: dict) -> bool:
    """Whether a run's ``subset["metric"]`` lies within the subset's min and max."""
    v = row.get(subset["metric"])
    if not isinstance(v, (int, float)) or not np.isfinite(v):
        return False
    return subset.get("min", -math.inf) <= v <= subset.get("max", math.inf)


def analyse(rows: list[dict], cfg: dict, out: Path) -> dict:
    """The independence analysis of a sweep's finished rows (module docstring); with a
    ``subset``, the same again on the runs inside it (``res["subset"]``)."""
    res = _analyse(rows, cfg, out, "")
    sub = cfg.get("subset")
    if sub:
        res["subset"] = {**sub, **_analyse([r for r in rows if in_subset(r, sub)], cfg, out, "_subset")}
    atomic_write_text(out / "independence.md", markdown(res, cfg["metrics"]) + (
        f"\n# The subset: {sub['metric']} in [{sub.get('min', '-inf')}, {sub.get('max', 'inf')}]"
        f"{' (' + sub['why'] + ')' if sub.get('why') else ''}\n\n" + markdown(res["subset"], cfg["metrics"])
        if sub else ""))
    return res


def _analyse(rows: list[dict], cfg: dict, out: Path, tag: str) -> dict:
    key, ref, tol = cfg["key"], cfg["reference"], cfg["tolerance_percent"]
    res = {"key": key, "reference": ref, "accept": cfg["accept"], "tolerance_percent": tol,
           "accept_on": cfg.get("accept_on", cfg["metrics"]), "variants": {}}
    for variant in dict.fromkeys(r["variant"] for r in rows):
        vr = [r for r in rows if r["variant"] == variant]
        values = sorted({r[key] for r in vr if r.get(key) is not None})
        if ref not in values:
            continue
        groups = {v: [r for r in vr if r[key] == v] for v in values}

        def col(rs, m):
            return {r["seed"]: (float(r[m]) if isinstance(r.get(m), (int, float)) else float("nan")) for r in rs}
        table = []
        for v in values:
            rs = groups[v]
            ps = [float(r.get("spheres") or 0) * float(r.get("steps") or 0) for r in rs]
            row = {"value": v, "n": len(rs), "seeds": [r["seed"] for r in rs],
                   "spheres_mean": float(np.mean([r.get("spheres") or 0 for r in rs])),
                   "steps_mean": float(np.mean([r.get("steps") or 0 for r in rs])),
                   "particle_steps_per_ensemble": float(np.sum(ps)),
                   "fibre_node_substeps_per_ensemble": float(np.sum([r.get("fibre_node_substeps") or 0 for r in rs])),
                   "wall_time_per_ensemble_s": float(np.sum([r.get("wall_time_s") or 0 for r in rs])),
                   "metrics": {m: compare(col(rs, m), col(groups[ref], m), tol) for m in cfg["metrics"]}}
            decide = [row["metrics"][m] for m in cfg.get("accept_on", cfg["metrics"])]
            row["passes"] = v == ref or all(c["within_2se"] for c in decide)
            row["passes_tolerance"] = v == ref or all(c["within_2se"] and c["within_tolerance"] for c in decide)
            table.append(row)
        ref_row = next(t for t in table if t["value"] == ref)
        # the cost's measure: the spheres' work where the reference has spheres, else the
        # grass's (a grass-only case), else the wall time (noisy: the host's load enters it)
        basis = next((b for b in ("particle_steps_per_ensemble", "fibre_node_substeps_per_ensemble",
                                  "wall_time_per_ensemble_s") if ref_row[b] > 0), None)
        for t in table:  # per run: ensembles of a sweep that is still running differ in size
            per_run = t[basis] / t["n"] if basis else float("nan")
            ref_per_run = ref_row[basis] / ref_row["n"] if basis else float("nan")
            t["cost_ratio"] = per_run / ref_per_run if basis else float("nan")
            t["cost_basis"] = {"particle_steps_per_ensemble": "particle-steps",
                               "fibre_node_substeps_per_ensemble": "fibre node-substeps",
                               "wall_time_per_ensemble_s": "wall time"}.get(basis, "-")
        order = [t for t in table if (t["value"] > ref if cfg["accept"] == "largest" else t["value"] < ref)]
        order.sort(key=lambda t: t["value"], reverse=cfg["accept"] == "smallest")
        accepted = accepted_tol = ref
        for t in order:
            if not t["passes"]:
                break
            accepted = t["value"]
        for t in order:
            if not t["passes_tolerance"]:
                break
            accepted_tol = t["value"]
        res["variants"][variant] = {"table": table, "accepted": accepted, "accepted_within_tolerance": accepted_tol}
        if cfg.get("fit_order"):
            res["variants"][variant]["orders"] = observed_orders(table, ref, cfg["metrics"])
        _plot(out, variant, key, ref, tol, table, cfg["metrics"], tag)
    return res


def _fmt(x, nd=3):
    if x is None or not np.isfinite(x):
        return "-"
    return f"{x:.{nd}g}"


def markdown(res: dict, metrics) -> str:
    """The tables of :func:`analyse` as markdown (what ``independence.md`` holds)."""
    key, tol = res["key"], res["tolerance_percent"]
    lines = [f"# Independence of `{key}` (reference {res['reference']!r})", "",
             "mean +- SE over the seeds; the difference to the reference +- its SE (Welch), in percent of the "
             "reference mean, Welch's p, and the paired difference over the same seeds +- its SE (the same bed "
             "where the key does not change the bed, as a time scale; another bed where it does, as a box side). "
             f"pass: every metric the acceptance is decided on ({', '.join(res['accept_on'])}) within 2 SE; "
             f"tol: and within {tol:g} %; 'resolves' says whether 2 SE of the "
             f"difference is below {tol:g} % (whether the ensembles could see a {tol:g} % change).", ""]
    for variant, v in res["variants"].items():
        lines += [f"## {variant or 'runs'}", ""]
        lines += ["| value | n | metric | mean +- SE | difference +- SE | % | Welch p | paired +- SE | 2 SE | "
                  f"{tol:g} % | resolves |", "|---|---|---|---|---|---|---|---|---|---|---|"]
        for t in v["table"]:
            for i, m in enumerate(metrics):
                c = t["metrics"][m]
                head = f"| {_short(t['value'])} | {t['n']} " if i == 0 else "| | "
                lines.append(head + f"| {m} | {_fmt(c['mean'])} +- {_fmt(c['se'], 2)} | "
                             f"{_fmt(c['difference'])} +- {_fmt(c['difference_se'], 2)} | "
                             f"{_fmt(c['difference_percent'], 2)} | {_fmt(c['welch_p'], 2)} | "
                             f"{_fmt(c['paired_difference'])} +- {_fmt(c['paired_difference_se'], 2)} | "
                             f"{'yes' if c['within_2se'] else 'NO'} | {'yes' if c['within_tolerance'] else 'no'} | "
                             f"{'yes' if c['resolves_tolerance'] else 'no'} |")
        fibres = any(t.get("fibre_node_substeps_per_ensemble", 0) > 0 for t in v["table"])
        basis = v["table"][0].get("cost_basis", "particle-steps") if v["table"] else "-"
        lines += ["", "| value | pass | pass tol | spheres | steps | particle-steps per ensemble | "
                  + ("fibre node-substeps per ensemble | " if fibres else "")
                  + f"cost per run / reference ({basis}) | wall time per ensemble [s] |",
                  "|---|---|---|---|---|---|" + ("---|" if fibres else "") + "---|---|"]
        for t in v["table"]:
            lines.append(f"| {_short(t['value'])} | {'yes' if t['passes'] else 'NO'} | "
                         f"{'yes' if t['passes_tolerance'] else 'no'} | {t['spheres_mean']:.0f} | "
                         f"{t['steps_mean']:.0f} | {t['particle_steps_per_ensemble']:.3g} | "
                         + (f"{t.get('fibre_node_substeps_per_ensemble', 0):.3g} | " if fibres else "")
                         + f"{t['cost_ratio']:.3f} | {t['wall_time_per_ensemble_s']:.0f} |")
        if isinstance(res["reference"], str):  # named settings have no cheaper direction to accept along
            lines += ["", f"`{key}` names settings, not a scale: the tables above are the comparison; nothing is "
                      "accepted.", ""]
            continue
        if v.get("orders"):
            lines += ["", f"Observed order (slope of log|difference| against log {key}, from differences above 2 SE "
                      "only; n/a with fewer than two): " + "; ".join(
                          f"{m} {o['order']:.2f} ({len(o['points'])} of {o['values']}"
                          + ("; not a convergence: the differences do not grow with the step)" if o["order"] <= 0 else ")")
                          if np.isfinite(o["order"])
                          else f"{m} n/a ({len(o['points'])} of {o['values']} above 2 SE)"
                          for m, o in v["orders"].items()) + "."]
        lines += ["", f"Accepted ({res['accept']} value whose ensembles stay within 2 SE, all nearer values too): "
                  f"**{_short(v['accepted'])}**; within 2 SE and {tol:g} %: **{_short(v['accepted_within_tolerance'])}**.", ""]
    return "\n".join(lines) + "\n"


def _plot(out: Path, variant: str, key: str, ref, tol: float, table: list, metrics, tag: str = ""):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    n = len(metrics)
    cols = min(n, 3)
    rows_ = int(math.ceil(n / cols))
    fig, axes = plt.subplots(rows_, cols, figsize=(4.2 * cols, 3.4 * rows_), squeeze=False)
    values = [t["value"] for t in table]
    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)
    # a named setting (coupling.scheme = "rigid", "explicit") is drawn at one position per name
    x = np.array(values, float) if numeric else np.arange(len(values), dtype=float)
    at = dict(zip(map(str, values), x))
    logx = bool(numeric and np.all(x > 0) and x.max() / x.min() >= 10)
    for ax, m in zip(axes.flat, metrics):
        y = np.array([t["metrics"][m]["mean"] for t in table])
        e = np.array([t["metrics"][m]["se"] for t in table])
        r = next(t["metrics"][m]["mean"] for t in table if t["value"] == ref)
        ax.axhspan(r * (1 - tol / 100), r * (1 + tol / 100), color="0.85", label=f"reference +- {tol:g} %")
        ax.errorbar(x, y, yerr=np.nan_to_num(e), fmt="o-", capsize=3, label="mean +- SE")
        for t in table:
            s = t["metrics"][m]
            ax.plot([at[str(t["value"])]] * len(s["values"]), s["values"], ".", color="0.5")
        if logx:
            # the grid's own values as the ticks: log-axis minor labels (3e1, 4e1, 6e1) overlap
            ax.set_xscale("log")
            ax.minorticks_off()
            ax.set_xticks(x, [_short(v) for v in values])
        if not numeric:
            ax.set_xticks(x, [str(v) for v in values])
        ax.set_xlabel(key)
        ax.set_ylabel(m)
        ax.set_title(m, fontsize=9)
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    axes.flat[0].legend(fontsize=7)
    ns = sorted({t["n"] for t in table})
    seeds = f"{ns[0]}" if len(ns) == 1 else f"{ns[0]}-{ns[-1]}"
    fig.suptitle(f"{variant or 'runs'}{' (subset)' if tag else ''}: against {key} (reference {_short(ref)}; "
                 f"{seeds} seeds each)", fontsize=10)
    fig.tight_layout()
    atomic_savefig(fig, out / f"independence{'_' + variant if variant else ''}{tag}.png", dpi=110)


def _short(v) -> str:
    """A grid value as a title shows it (numbers in their shortest form)."""
    return f"{v:g}" if isinstance(v, (int, float)) and not isinstance(v, bool) else str(v)


# ------------------------------------------------------------------ as a sweep's analysis
RESULT_KEY = "independence"
SWEEP_TABLE = "independence"  # the sweep file's [independence] table


def check_sweep(path, data: dict, grid: dict) -> dict:
    return settings(path, data.get("independence", {}), grid)


def analyse_sweep(sw, rows, out: Path) -> dict:
    return analyse(rows, sw["independence"], out)
