"""The stud-shape study's analysis (``analysis = "shapes"`` in a sweep file): per protocol
variant and stud shape, the mean and spread of the average and maximum torque or force over
the seeds, the percent difference to round, the ranking, a bar chart each
(``shapes_<variant>.png``, the thesis's Figs 4.5-4.10, 4.16, 4.17), and the thesis's checks of
chapter 5 on them (:func:`thesis_checks`)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..io.outputs import atomic_write_text
from ..postprocess import JAM_THRESHOLD_NMM  # noqa: F401 (the study's threshold, defined with the metrics)

RESULT_KEY = "shapes"  # where sweep.json's "analysis" keeps the result


UNJAMMED = "rotation-unjammed"


def shapes_analysis(rows, out: Path):
    """Per variant: mean and std by shape, percent to round, ranking, the spread across
    shapes; a bar chart each (``shapes_<variant>.png``).  When every rotation run has its
    ``start_torque_Nmm``, also the variant ``rotation-unjammed``: the rotations that start
    with at most ``JAM_THRESHOLD_NMM`` on the studs (the thesis's torque checks are made
    on both)."""
    from ..io.plots import shape_rows, shapes_plot
    res = {}
    groups = {v: [r for r in rows if r["variant"] == v] for v in dict.fromkeys(r["variant"] for r in rows)}
    rot = groups.get("rotation") or []
    if rot and all(r.get("start_torque_Nmm") is not None for r in rot):
        # the lowering can leave spheres pinched under the bracket: such a run starts its
        # rotation with hundreds of N mm on the studs, which set its maximum (docs/study-stud-shapes.md)
        groups[UNJAMMED] = [r for r in rot if abs(float(r["start_torque_Nmm"])) <= JAM_THRESHOLD_NMM]
    for variant, rs in groups.items():
        table, mk = shape_rows(rs)
        if not table:
            continue
        ranking = {m: [t["shape"] for t in sorted(table, key=lambda t: t[f"{m}_mean"])] for m in ("average", "maximum")}
        spread = {}
        for m in ("average", "maximum"):
            v = [t[f"{m}_mean"] for t in table]
            spread[f"{m}_percent"] = 100 * (max(v) - min(v)) / min(v) if min(v) > 0 else None
        res[variant or "all"] = {"metric": mk, "table": table, "ranking_low_to_high": ranking,
                                 "spread_across_shapes": spread, "vs_round": _vs_round(rs, mk)}
        shapes_plot(table, mk, out / f"shapes_{variant or 'all'}.png", title=variant)
    checks = thesis_checks(res)
    lines = []
    if checks:
        res["thesis_checks"] = checks
        lines = ["| thesis (sections 4.2-4.3) | here | confirmed | beyond 2 SE |", "|---|---|---|---|"]
        for c in checks:
            yes = {True: "yes", False: "no", None: "n/a"}
            lines.append(f"| {c['claim']} | {c['here']} | {yes[c['confirmed']]} | {yes[c['significant']]} |")
    if res:
        for variant, v in res.items():
            if not isinstance(v, dict) or "table" not in v:
                continue
            unit = "N·mm" if v["metric"] == "torque_Nmm" else "N"
            lines += ["", f"{variant}: seeds, mean ± standard deviation and median [{unit}], percent to round (means)",
                      "", "| shape | n | average | median | maximum | median |", "|---|---|---|---|---|---|"]
            for t in v["table"]:
                lines.append(f"| {t['shape']} | {t['n']} | {t['average_mean']:.1f} ± {t['average_std']:.1f} "
                             f"({t['average_vs_round_percent']:+.0f} %) | {t['average_median']:.1f} | "
                             f"{t['maximum_mean']:.1f} ± {t['maximum_std']:.1f} ({t['maximum_vs_round_percent']:+.0f} %) | "
                             f"{t['maximum_median']:.1f} |")
            if v.get("vs_round"):
                lines += ["", f"{variant}: difference to round [{unit}], Welch ± SE and, over the seeds both ran "
                          "(the same seed builds the same bed), paired ± SE", "",
                          "| shape | average: Welch | paired (n) | maximum: Welch | paired (n) |", "|---|---|---|---|---|"]
                for shape, c in v["vs_round"].items():
                    cells = [f"{c[m]['difference']:+.1f} ± {c[m]['difference_se']:.1f} | "
                             f"{c[m]['paired_difference']:+.1f} ± {c[m]['paired_difference_se']:.1f} ({c[m]['paired_n']})"
                             for m in ("average", "maximum")]
                    lines.append(f"| {shape} | " + " | ".join(cells) + " |")
        atomic_write_text(out / "shapes_thesis_checks.md", "\n".join(lines).lstrip("\n") + "\n")
    return res


def _vs_round(rows, metric_key):
    """Each shape's difference to round for the average and the maximum: Welch's and,
    over the seeds both ran, the paired one (``independence.compare``); empty without
    round runs or without seeds in the rows."""
    from .independence import compare
    by = {}
    for r in rows:
        if r.get("seed") is None:
            return {}
        for m in ("average", "maximum"):
            v = r.get(f"{m}_{metric_key}")
            if v is not None and np.isfinite(float(v)):
                by.setdefault(r["shape"], {}).setdefault(m, {})[r["seed"]] = float(v)
    ref = by.get("round")
    if not ref:
        return {}
    return {shape: {m: compare(d.get(m, {}), ref.get(m, {}), 5.0) for m in ("average", "maximum")}
            for shape, d in by.items() if shape != "round"}


def _row(table, shape):
    return next((t for t in table if t["shape"] == shape), None)


def _diff(a, b, m="average"):
    """Mean of a minus mean of b and its standard error (None without two seeds each)."""
    d = a[f"{m}_mean"] - b[f"{m}_mean"]
    if a["n"] < 2 or b["n"] < 2:
        return d, None
    return d, math.sqrt(a[f"{m}_std"] ** 2 / a["n"] + b[f"{m}_std"] ** 2 / b["n"])


def thesis_checks(res: dict) -> list[dict]:
    """The thesis's findings on the stud shapes (from sections
    4.2-4.3, Figs 4.5-4.10, 4.16, 4.17), each checked against the seed means of a shapes
    sweep: ``confirmed`` (the means say what the thesis says) and ``significant`` (the
    differences that decide it exceed two standard errors of the seed means; None where
    a shape has fewer than two seeds).  Claims whose shapes did not run are left out."""
    out = []

    def add(claim, here, confirmed, significant):
        out.append({"claim": claim, "here": here, "confirmed": bool(confirmed),
                    "significant": None if significant is None else bool(significant)})

    for variant, tail in (("rotation", ""), (UNJAMMED, f" (rotations starting below {JAM_THRESHOLD_NMM:.0f} N·mm)")):
        _torque_checks(res, variant, tail, add)
    _force_checks(res, add)
    return out


def _torque_checks(res, variant, tail, add):
    rot = res.get(variant, {}).get("table") or []
    if len(rot) >= 3:
        order = sorted(rot, key=lambda t: t["average_mean"])
        names = [t["shape"] for t in order]
        if _row(rot, "round") and _row(rot, "hex"):
            low = set(names[:2]) == {"round", "hex"}
            d, se = _diff(order[2], order[1])
            add("round and hex lowest in average torque" + tail, "lowest: " + ", ".join(names[:2]), low,
                None if se is None else (low and d > 2 * se))
        sq = _row(rot, "square")
        if sq:
            top = names.index("square") >= len(names) - 2
            d, se = _diff(sq, order[-3])
            add("square among the highest in average torque" + tail,
                f"square {names.index('square') + 1}. of {len(names)} from the lowest ({sq['average_mean']:.1f} N·mm)", top,
                None if se is None else (top and d > 2 * se))
        cr = _row(rot, "cross")
        if sq and cr:
            d, se = _diff(sq, cr)
            add("cross about 15 N·mm below square in average torque" + tail,
                f"{d:.1f}" + (f" ± {se:.1f}" if se is not None else "") + " N·mm", d > 0 and (se is None or abs(d - 15) <= 2 * se),
                None if se is None else d > 2 * se)
        sp = res[variant]["spread_across_shapes"]
        for m, thesis in (("average", 22.0), ("maximum", 38.0)):
            v = sp.get(f"{m}_percent")
            if v is not None:
                add(f"{m} torque differs across shapes by about {thesis:.0f} %" + tail, f"{v:.0f} %",
                    thesis / 1.5 <= v <= thesis * 1.5, None)


def _force_checks(res, add):
    pushes = [(k, v["table"]) for k, v in res.items() if k.startswith("push") and isinstance(v, dict)]
    for shape, thesis in (("bladed", 60.0), ("wedge", 50.0)):
        for name, table in pushes:
            a, r = _row(table, shape), _row(table, "round")
            if a and r and r["average_mean"]:
                d, se = _diff(a, r)
                pct, pse = 100 * d / r["average_mean"], (None if se is None else 100 * se / r["average_mean"])
                add(f"{shape} about {thesis:.0f} % more force than round ({name})",
                    f"{pct:+.0f}" + (f" ± {pse:.0f}" if pse is not None else "") + " %",
                    pct > 0 and (pse is None or abs(pct - thesis) <= 2 * pse), None if se is None else d > 2 * se)
    for name, table in pushes:
        if _row(table, "round") and len(table) >= 2:
            order = sorted(table, key=lambda t: t["average_mean"])
            least = order[0]["shape"] == "round"
            d, se = _diff(order[1], order[0])
            add(f"round least force ({name})", "least: " + order[0]["shape"], least,
                None if se is None else (least and d > 2 * se))


def analyse_sweep(sw, rows, out: Path) -> dict:
    """The sweep machinery's entry point (:data:`studsim.studies.sweep.ANALYSES`)."""
    return shapes_analysis(rows, out)
