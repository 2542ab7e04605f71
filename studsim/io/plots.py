"""Plots like the thesis's figures, from finished runs' outputs.

- ``timeseries_figure``: torque (rotation) or force (push) against time, raw and
  filtered, for one or more runs, with reference curves overlaid (lab data or the
  thesis's curves as CSV files of ``time_s`` and one value column) — as Figs 4.12-4.15.
- ``shapes_figure``: bar charts of average and maximum torque or force by stud shape,
  with the percent difference to round on each bar (mean and standard deviation over
  repeats of a shape) — as Figs 4.5-4.10, 4.16, 4.17.

``studsim plot RUN_DIR ... [--reference CSV ...] [--out DIR]`` writes ``timeseries.png``
and, when the runs hold more than one shape, ``shapes.png`` and ``shapes.csv``.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import UserError
from .outputs import atomic_savefig

SHAPE_ORDER = ("round", "square", "hex", "wedge", "cross", "bladed")


def _read_run(d: Path):
    s = Path(d) / "summary.json"
    if not s.exists():
        raise UserError(f"{d}: no summary.json (not a finished run folder)")
    from .outputs import read_summary
    summary = read_summary(s)
    data = np.genfromtxt(Path(d) / "timeseries.csv", delimiter=",", names=True)
    return summary, data


def _main_rows(summary, data):
    code = 1 if "lower" in [p["name"] for p in summary["phases"]] else 0
    m = data["phase"] == code
    return data[m]


def resisting(rows, torque: bool):
    """(raw, filtered) resisting torque [N.mm] or force [N] of timeseries rows (also the
    single mixed-unit columns of runs written before the unit-named ones)."""
    names = rows.dtype.names
    if "resisting_torque_Nmm" in names:
        k = "resisting_torque" if torque else "resisting_force"
        u = "_Nmm" if torque else "_N"
        return rows[k + u], rows[k + "_filtered" + u]
    return rows["resisting_raw"], rows["resisting_filtered"]


#: the thesis's lab figures for its rotation protocol (60 deg at 1 deg/s, round studs): the
#: average and maximum torque its App. D formula implies (docs/validation-thesis.md)
THESIS_LAB_ROTATION_NMM = {"average": 113.6, "maximum": 391.7}


def thesis_reference_applies(summary) -> bool:
    """Whether the run is the thesis's rotation protocol with round studs (the lab figures apply)."""
    ph = {p["name"]: p for p in summary.get("phases", [])}
    rot = ph.get("rotate")
    return bool(rot and summary.get("shape") == "round" and abs(rot["steps"] * rot["dt_s"] - 60.0) < 0.5)


def draw_resisting(ax, rows, summary, color="C0", label="", raw=True):
    """The resisting torque or force of a run's main phase against time: filtered, with the
    raw signal behind it, clipped to the filtered signal's range (padded), raw samples beyond
    it marked at the edge with their count and extreme in the legend.  Returns (unit, low,
    high): the range the caller sets the axis to (over all it draws)."""
    torque = summary["kind"] == "rotation"
    r, f = resisting(rows, torque)
    t = rows["phase_time_s"]
    lo, hi = float(np.nanmin(f)), float(np.nanmax(f))
    pad = 0.15 * max(hi - lo, 1e-9)
    lo, hi = min(lo - pad, 0.0), hi + pad
    unit = "N.mm" if torque else "N"
    if raw:
        ax.plot(t, np.clip(r, lo, hi), color=color, lw=0.4, alpha=0.3,
                label=f"{label + ': ' if label else ''}raw (every sample)")
        out = (r < lo) | (r > hi)
        if out.any():
            worst = r[out][np.argmax(np.abs(r[out]))]
            ax.plot(t[out], np.clip(r[out], lo, hi), "v" if worst < 0 else "^", color=color, ms=4, alpha=0.6,
                    label=f"{label + ': ' if label else ''}{int(out.sum())} raw samples off the axis "
                          f"(extreme {worst:.4g} {unit})")
    ax.plot(t, f, color=color, lw=1.6, label=f"{label + ': ' if label else ''}filtered (20 Hz)")
    return unit, lo, hi


def read_reference(path: Path):
    """(time [s], value) from a CSV with a header; the first column is time, the second the value."""
    try:
        a = np.genfromtxt(path, delimiter=",", names=True)
    except OSError:
        raise UserError(f"{path}: cannot read the reference file") from None
    names = a.dtype.names or ()
    if len(names) < 2:
        raise UserError(f"{path}: a reference needs two columns (time_s, value), found {names}")
    return np.asarray(a[names[0]], float), np.asarray(a[names[1]], float), names[1]


def timeseries_figure(run_dirs, references=(), out: Path | None = None):
    """Resisting torque or force against time of each design: the seeds of one design (runs
    that differ only in ``solver.seed``) as their mean with a band of one standard error, a
    single run as its filtered signal (with the raw one behind it when it is the only run);
    labelled by design (:func:`studsim.tables.design_labels`), the legend inside the axes.
    A reference (``--reference``, lab data) is drawn on its own time axis (top) when its
    duration is not the runs' (a 0.5 s run beside the lab's 60 s), and the figure says so.
    Runs of different protocols (:data:`studsim.tables.PROTOCOL_KEYS`) are refused."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..tables import design_labels, expand_ensembles, protocol_difference, read_run
    run_dirs = expand_ensembles(run_dirs)
    configs = [read_run(d)[1] for d in run_dirs]
    why = protocol_difference(configs, [Path(d).name for d in run_dirs])
    if why:
        raise UserError(f"studsim plot: {why}; plot them apart")
    runs = [_read_run(d) for d in run_dirs]
    names = design_labels([s for s, _ in runs], configs)
    groups = {}
    for k, name in enumerate(names):
        groups.setdefault(name, []).append(k)
    fig, ax = plt.subplots(figsize=(8, 5.6))
    unit, summary, lo, hi = None, runs[-1][0], np.inf, -np.inf
    for g, (name, idx) in enumerate(groups.items()):
        color = f"C{g % 10}"
        if len(idx) == 1:
            s, data = runs[idx[0]]
            unit, a, b = draw_resisting(ax, _main_rows(s, data), s, color, name, raw=len(run_dirs) == 1)
        else:
            unit, a, b = _draw_mean_band(ax, [runs[k] for k in idx], color, name,
                                         [configs[k].get("solver.seed") for k in idx])
        lo, hi = min(lo, a), max(hi, b)
    c = configs[-1]
    travel = None
    if summary and c:
        travel = c.get("protocol.rotation_deg") if summary["kind"] == "rotation" else \
            1e3 * c.get("protocol.push_travel_m", 0.0)
    ph = {p["name"]: p for p in summary["phases"]}
    main = ph.get("rotate") or ph.get("push")
    run_dur = main["steps"] * main["dt_s"] if main else None
    ref_ax = None
    for j, r in enumerate(references):
        t, v, name = read_reference(Path(r))
        span = float(np.nanmax(t) - np.nanmin(t)) if len(t) else 0.0
        own = bool(run_dur and span and not (0.67 < span / run_dur < 1.5))
        if own and ref_ax is None:
            ref_ax = ax.twiny()
            ref_ax.set_xlabel("reference time [s] (its own time base)")
        (ref_ax if own else ax).plot(t, v, color="k", ls=["--", ":", "-."][j % 3], lw=1.4,
                                     label=f"reference {Path(r).stem} ({name})"
                                           + (f", {span:.3g} s on the top axis" if own else ""))
        lo, hi = min(lo, float(np.nanmin(v))), max(hi, 1.05 * float(np.nanmax(v)))
    ax.set_ylim(lo, hi)
    _finish_axes(ax, summary, unit, None if ref_ax is not None else travel, extra=ref_ax)
    kind = "rotation" if summary["kind"] == "rotation" else f"push ({summary.get('push_direction', '')})"
    what = (f"{travel:g} deg" if summary["kind"] == "rotation" else f"{travel:g} mm") if travel else ""
    n = len(run_dirs)
    ax.set_title(f"{kind}{', ' + what if what else ''}{f' in {run_dur:.3g} s' if run_dur else ''}: "
                 f"{len(groups)} design{'s' if len(groups) != 1 else ''}, {n} run{'s' if n != 1 else ''}",
                 fontsize=10)
    fig.tight_layout()
    if out:
        atomic_savefig(fig, out, dpi=120)
    return out


def _draw_mean_band(ax, runs, color, label, seeds):
    """The seeds of one design: the mean of their filtered signals on the first run's sample
    times, with a band of one standard error (sd / sqrt n).  Returns (unit, low, high)."""
    s0, d0 = runs[0]
    torque = s0["kind"] == "rotation"
    t = _main_rows(s0, d0)["phase_time_s"]
    curves = []
    for s, d in runs:
        rows = _main_rows(s, d)
        curves.append(np.interp(t, rows["phase_time_s"], resisting(rows, torque)[1]))
    a = np.array(curves)
    m = a.mean(axis=0)
    se = a.std(axis=0, ddof=1) / np.sqrt(len(a))
    seeds_txt = ",".join(str(x) for x in seeds if x is not None)
    ax.fill_between(t, m - se, m + se, color=color, alpha=0.25, lw=0)
    ax.plot(t, m, color=color, lw=1.6, label=f"{label}: mean of {len(a)} seeds ({seeds_txt}) ± SE, filtered (20 Hz)")
    lo, hi = float(np.nanmin(m - se)), float(np.nanmax(m + se))
    pad = 0.15 * max(hi - lo, 1e-9)
    return ("N.mm" if torque else "N"), min(lo - pad, 0.0), hi + pad


def _finish_axes(ax, summary, unit, travel=None, extra=None):
    """Labels, grid, legend; with ``travel`` (the main phase's angle [deg] or push travel
    [mm]) a top axis in it; ``extra``: a twin axis whose lines join the legend."""
    rot = summary["kind"] == "rotation"
    ax.set_xlabel("time [s]")
    ax.set_ylabel(f"resisting {'torque' if rot else 'force'} [{unit}]")
    ph = {p["name"]: p for p in summary["phases"]}
    main = ph.get("rotate") or ph.get("push")
    if main:  # the angle (rotation) or travel (push) on the top axis: both phases run at a constant rate
        dur = main["steps"] * main["dt_s"]
        if travel:
            ax2 = ax.secondary_xaxis("top", functions=(lambda t: t * travel / dur, lambda a: a * dur / travel))
            ax2.set_xlabel("rotation angle [deg]" if rot else "push travel [mm]")
    ax.grid(alpha=0.3)
    h, lab = ax.get_legend_handles_labels()
    if extra is not None:
        h2, l2 = extra.get_legend_handles_labels()
        h, lab = h + h2, lab + l2
    # inside the axes, where it cannot leave the canvas (placed where it hides the least)
    ax.legend(h, lab, fontsize=7, loc="best", framealpha=0.85)


def shape_table(run_dirs):
    """Rows per shape from run folders (see ``shape_rows``)."""
    return shape_rows([_read_run(d)[0] for d in run_dirs], [str(d) for d in run_dirs])


def shape_rows(summaries, names=None):
    """Rows per shape: n, mean, std and median of average and maximum, percent difference to
    round (of the means).  The median is there because a few runs jam (a sphere pinched
    under the bracket at the end of the lowering, see docs/known-limits.md): it shows what one such
    run does to the mean.
    ``summaries``: run summaries (dicts with kind, shape, average_*/maximum_* metric)."""
    by = {}
    kind = None
    for k, s in enumerate(summaries):
        key = "torque_Nmm" if s["kind"] == "rotation" else "force_N"
        if kind and kind != key:
            raise UserError(f"{names[k] if names else s.get('run_id', k)}: mixes rotation and push runs")
        kind = key
        a, m = s.get(f"average_{key}"), s.get(f"maximum_{key}")
        if a is None or m is None or not (np.isfinite(a) and np.isfinite(m)):
            continue
        # a design is the shape on its layout: 3 round studs on the ring and 4 in a layout are
        # two groups, not one
        st = s.get("studs") or {}
        where = (f"ring {st['ring_radius_m'] * 1e3:g} mm" if st.get("ring_radius_m") else "layout") if st else ""
        by.setdefault((s["shape"], st.get("count"), where), []).append((a, m))
    layouts = {k[1:] for k in by}
    order = {sh: i for i, sh in enumerate(SHAPE_ORDER)}
    rows = []
    for dk in sorted(by, key=lambda k: (order.get(k[0], len(order)), k[0], str(k[1]), k[2])):
        shape, count, where = dk
        a = np.array(by[dk])
        n = len(a)
        rows.append({"shape": shape, "design": shape if len(layouts) == 1 else f"{shape} ({count}, {where})",
                     "studs": count, "n": n, "average_mean": float(a[:, 0].mean()),
                     "average_std": float(a[:, 0].std(ddof=1)) if n > 1 else 0.0,
                     "maximum_mean": float(a[:, 1].mean()),
                     "maximum_std": float(a[:, 1].std(ddof=1)) if n > 1 else 0.0,
                     "average_se": float(a[:, 0].std(ddof=1) / np.sqrt(n)) if n > 1 else 0.0,
                     "maximum_se": float(a[:, 1].std(ddof=1) / np.sqrt(n)) if n > 1 else 0.0,
                     "average_median": float(np.median(a[:, 0])), "maximum_median": float(np.median(a[:, 1])),
                     "average_values": [float(x) for x in a[:, 0]], "maximum_values": [float(x) for x in a[:, 1]]})
    # each design against round on the same layout
    refs = {(r["studs"], r["design"].partition(" ")[2]): r for r in rows if r["shape"] == "round"}
    for r in rows:
        ref = refs.get((r["studs"], r["design"].partition(" ")[2]))
        for m in ("average", "maximum"):
            r[f"{m}_vs_round_percent"] = (100 * (r[f"{m}_mean"] / ref[f"{m}_mean"] - 1)
                                          if ref and ref[f"{m}_mean"] else float("nan"))
    return rows, kind


def shapes_figure(run_dirs, out: Path | None = None):
    rows, kind = shape_table(run_dirs)
    shapes_plot(rows, kind, out)
    return rows


def shapes_plot(rows, kind, out: Path | None = None, title: str = ""):
    """Average and maximum by design: each seed as a point, the mean as a bar with one
    standard error (sd / sqrt n), the percent to round (on the same layout) above the error
    bar; designs of different stud counts or layouts apart."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    unit = "torque [N·mm]" if kind == "torque_Nmm" else "force [N]"
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.4))
    rng = np.random.default_rng(0)  # the points' jitter only
    for ax, m in zip(axes, ("average", "maximum")):
        x = np.arange(len(rows))
        y = [r[f"{m}_mean"] for r in rows]
        e = [r.get(f"{m}_se", r[f"{m}_std"] / np.sqrt(max(r["n"], 1))) for r in rows]
        ax.bar(x, y, yerr=e, capsize=4, color=["0.7" if r["shape"] == "round" else "C0" for r in rows], alpha=0.6,
               error_kw={"lw": 1.4, "zorder": 4})
        for k, r in enumerate(rows):
            vals = r.get(f"{m}_values") or []
            ax.plot(k + rng.uniform(-0.22, 0.22, len(vals)), vals, "o", color="k", ms=3.2, alpha=0.7, zorder=5)
            p = r[f"{m}_vs_round_percent"]
            top = max([y[k] + e[k]] + list(vals))
            if r["shape"] != "round" and np.isfinite(p):
                ax.annotate(f"{p:+.0f} %", (k, top), ha="center", va="bottom", fontsize=8, xytext=(0, 4),
                            textcoords="offset points")
        ax.set_xticks(x, [f"{r.get('design', r['shape'])}\n(n={r['n']})" for r in rows], fontsize=8)
        ax.set_ylabel(f"{m} {unit}")
        lo, hi = ax.get_ylim()
        ax.set_ylim(min(lo, 0.0), hi * 1.08 if hi > 0 else hi)
        ax.axhline(0, color="k", lw=0.6)
        ax.set_title(f"{title + ': ' if title else ''}{m}: mean ± SE, points the seeds (% vs round)", fontsize=9)
        ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    if out:
        atomic_savefig(fig, out, dpi=120)


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def run_figure(path: Path, timeseries: Path, summary: dict, travel: float):
    """One run's figure from its ``timeseries.csv`` (the data ``studsim plot`` draws): the
    resisting torque or force of the main phase (filtered, raw behind it, the axis clipped to
    the filtered signal), its average and maximum, the thesis's lab figures where the
    protocol is the thesis's, the angle or travel on the top axis; beside it the lowering's
    vertical force against depth with the bed top marked.  ``travel``: the main phase's
    angle [deg] or travel [mm]."""
    plt = _pyplot()
    data = np.genfromtxt(timeseries, delimiter=",", names=True)
    lower = "lower" in [p["name"] for p in summary["phases"]]
    fig, axes = plt.subplots(1, 2 if lower else 1, figsize=(12, 5.0), squeeze=False,
                             gridspec_kw={"width_ratios": [1.6, 1]} if lower else None)
    ax = axes[0, 0]
    rows = _main_rows(summary, data)
    rot = summary["kind"] == "rotation"
    unit, lo_y, hi_y = draw_resisting(ax, rows, summary)
    key = "average_torque_Nmm" if rot else "average_force_N"
    mkey = key.replace("average", "maximum")
    ax.axhline(summary[key], color="C1", ls="--", lw=1, label=f"average {summary[key]:.4g} {unit}")
    if summary.get("time_of_maximum_s") is not None:
        # the rotation's maximum is of |torque| (App. F): the marker sits on the signed curve
        t_max = summary["time_of_maximum_s"]
        y_max = float(np.interp(t_max, rows["phase_time_s"], resisting(rows, rot)[1]))
        ax.plot([t_max], [y_max], "o", color="C3", ms=5,
                label=f"maximum{' |torque|' if rot else ''} {summary[mkey]:.4g} {unit}")
    if rot and thesis_reference_applies(summary):
        for k, ls in (("average", ":"), ("maximum", "-.")):
            ax.axhline(THESIS_LAB_ROTATION_NMM[k], color="0.3", ls=ls, lw=1,
                       label=f"thesis lab {k} (App. D) {THESIS_LAB_ROTATION_NMM[k]} {unit}")
        hi_y = max(hi_y, 1.08 * THESIS_LAB_ROTATION_NMM["maximum"])
    from ..postprocess import JAM_THRESHOLD_NMM
    from ..tables import design_words
    st = summary.get("start_torque_Nmm")
    ph_main = {p["name"]: p for p in summary["phases"]}.get("rotate" if rot else "push")
    dur = ph_main["steps"] * ph_main["dt_s"] if ph_main else None
    if rot and st is not None and abs(st) > JAM_THRESHOLD_NMM and dur and summary.get("time_of_maximum_s") is not None \
            and summary["time_of_maximum_s"] < 0.1 * dur:
        # the maximum sits at the start: the jam the lowering left on the studs, worked off by the turn
        ax.text(0.02, 0.96, f"the maximum is the jam the lowering left\n(start torque {st:.4g} {unit}; "
                f"|start| > {JAM_THRESHOLD_NMM:.0f}: docs/study-stud-shapes.md)", transform=ax.transAxes, va="top",
                fontsize=7.5, color="C3")
    ax.set_ylim(lo_y, hi_y)
    what = design_words(summary) + ", " + (f"rotation {travel:g} deg" if rot and travel else "rotation" if rot else
                                           f"push ({summary.get('push_direction')})")
    fig.suptitle(f"{what}: seed {summary.get('seed', '?')}, {summary['spheres']} spheres, "
                 f"{summary['infill_density_kg_m3'] if 'infill_density_kg_m3' in summary else '?'} kg/m3 infill",
                 fontsize=10)
    _finish_axes(ax, summary, unit, travel)
    if lower:
        lo = data[data["phase"] == 0]
        ax2 = axes[0, 1]
        r, f = resisting(lo, False)
        ax2.plot(lo["depth_mm"], r, color="0.75", lw=0.5, label="raw (every sample)")
        ax2.plot(lo["depth_mm"], f, color="C2", label="filtered (20 Hz)")
        bed = (summary["tip_start_m"] - summary["bed_top_m"]) * 1e3
        if bed > 0:
            ax2.axvline(bed, color="0.4", ls="--", lw=1, label=f"bed top ({summary['bed_top_m'] * 1e3:.1f} mm high)")
        ax2.set_xlabel("stud depth below the start [mm]")
        ax2.set_ylabel("vertical force on the studs [N]")
        end = summary.get("lowering_end_force_up_N")
        if end is not None:
            # the end force over its window: the window's mean on the trend's slope, ending at the
            # end force (postprocess.end_trend)
            from ..postprocess import end_trend
            w = summary["lowering_end_force_window_mm"]
            x = np.asarray(lo["depth_mm"], float)
            slope = end_trend(x, r, w)[1]
            if np.isfinite(slope):
                xs = np.array([max(x[-1] - w, x[0]), x[-1]])
                ax2.plot(xs, end + slope * (xs - x[-1]), color="k", lw=1.8,
                         label=f"end force: the last {w:.3g} mm's mean, on the trend")
                ax2.plot([x[-1]], [end], "ko", ms=4)
            ax2.set_title(f"lowering: end force {end:.4g} N (last sample {summary['lowering_final_force_up_N']:.4g} N)",
                          fontsize=10)
        else:
            ax2.set_title(f"lowering: final force {summary['lowering_final_force_up_N']:.4g} N", fontsize=10)
        ax2.grid(alpha=0.3)
        ax2.legend(fontsize=7, loc="best", framealpha=0.85)
    fig.tight_layout()
    atomic_savefig(fig, path, dpi=120)


def coupling_figure(path: Path, cols: dict, fc: dict, summary: dict | None = None):
    """A coupled run's figure from its coupling.csv and fem_fields.csv columns, on the
    motion's clock (as timeseries.csv): each stud's tip deflection (``stud_k``: the columns
    ``tip_k_*``), the peak von Mises stress by region, and the foot proxy's moment about z
    and vertical force on axes of their own; the phases marked (the lowering's end), the
    design and the scheme in the title (``summary``: the run's)."""
    plt = _pyplot()
    fig, ax = plt.subplots(1, 3, figsize=(14, 4.3))
    t = cols["time_s"]
    for k in range(3):
        if f"tip_{k}_x_mm" not in cols:
            continue
        mag = np.sqrt(sum(cols[f"tip_{k}_{a}_mm"] ** 2 for a in "xyz"))
        ax[0].plot(t, mag, label=f"stud_{k}")
    ax[0].set_ylabel("tip deflection [mm]")
    for name in fc:
        if name.startswith("peak_von_mises_"):
            ax[1].plot(fc["time_s"], fc[name], ".-", ms=3, label=name[len("peak_von_mises_"):-len("_MPa")])
    ax[1].set_ylabel("peak von Mises stress [MPa]")
    ax[2].plot(t, cols["foot_moment_z_Nmm"], color="C0", label="foot moment about z [N·mm] (left)")
    ax2 = ax[2].twinx()
    ax2.plot(t, cols["foot_force_z_N"], color="C3", label="foot force z [N] (right)")
    ax[2].set_ylabel("foot moment about z [N·mm]", color="C0")
    ax2.set_ylabel("foot vertical force [N]", color="C3")
    h1, l1 = ax[2].get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax[2].legend(h1 + h2, l1 + l2, fontsize=7, loc="best", framealpha=0.85)
    phases = (summary or {}).get("phases") or []
    t_lower = sum(p["steps"] * p["dt_s"] for p in phases[:1]) if phases and phases[0]["name"] == "lower" else None
    for a in ax:
        a.set_xlabel("time since the motion started [s]")
        a.grid(alpha=0.3)
        if t_lower:
            a.axvline(t_lower, color="0.4", ls=":", lw=1)
            a.text(t_lower, 0.98, f" {phases[1]['name'] if len(phases) > 1 else ''}", transform=a.get_xaxis_transform(),
                   va="top", fontsize=7, color="0.3")
            a.text(t_lower, 0.98, "lower ", transform=a.get_xaxis_transform(), va="top", ha="right", fontsize=7,
                   color="0.3")
    for a in ax[:2]:
        a.legend(fontsize=7, loc="best", framealpha=0.85)
    if summary:
        from ..tables import design_words
        cp = summary.get("coupling") or {}
        fig.suptitle(f"{design_words(summary)}, deformable studs ({cp.get('scheme', '?')} coupling): seed "
                     f"{summary.get('seed', '?')}", fontsize=10)
    fig.tight_layout()
    atomic_savefig(fig, path, dpi=110)


def compare_figure(a, b, res: dict, out: Path):
    """Two ensembles side by side (``studsim compare A B --plot``): per metric of ``res``
    (:func:`studsim.studies.ensemble.compare`) each design's seed values as points, its mean
    with one standard error, and the difference b - a with its SE and Welch's p in the panel's
    title; under the panels each design's studs (count, shape, volume per stud, height), with
    a note when the volumes differ by more than 10 % (not like for like: the thesis sized its
    shapes at equal volume, App. A)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..tables import design_words, expand_ensembles, read_run
    designs = []
    for x in (a, b):
        runs = expand_ensembles([x])
        summaries = [read_run(r)[0] for r in runs]
        designs.append({"name": Path(x).name, "summaries": summaries, "studs": summaries[0].get("studs") or {},
                        "words": design_words(summaries[0])})
    keys = [k for k in res if k in ("average_torque_Nmm", "maximum_torque_Nmm", "start_torque_Nmm",
                                    "average_force_N", "maximum_force_N", "lowering_end_force_up_N")][:4]
    if not keys:
        raise UserError(f"{a}, {b}: no metric to draw")
    fig, axes = plt.subplots(1, len(keys), figsize=(3.3 * len(keys) + 0.6, 4.6), squeeze=False)
    rng = np.random.default_rng(0)  # the points' jitter only (the same figure every time)
    for ax, k in zip(axes[0], keys):
        r = res[k]
        for j, (d, mean, se) in enumerate(zip(designs, (r["a_mean"], r["b_mean"]), (r["a_se"], r["b_se"]))):
            vals = [s.get(k) for s in d["summaries"] if isinstance(s.get(k), (int, float))]
            ax.plot(j + rng.uniform(-0.12, 0.12, len(vals)), vals, "o", color=f"C{j}", ms=5, alpha=0.55,
                    mec="none", zorder=2)
            ax.errorbar(j + 0.28, mean, yerr=se, fmt="s", color=f"C{j}", ms=6, capsize=5, lw=1.6, zorder=3)
        ax.set_xticks([0, 1], [d["name"] for d in designs], fontsize=8)
        ax.set_xlim(-0.5, 1.6)
        unit = k.rsplit("_", 1)[-1].replace("Nmm", "N·mm")
        ax.set_ylabel(f"{k.rsplit('_', 1)[0].replace('_', ' ')} [{unit}]", fontsize=9)
        lo, hi = ax.get_ylim()
        ax.set_ylim(min(lo, 0.0), max(hi, 0.0))
        ax.axhline(0, color="k", lw=0.6)
        ax.grid(alpha=0.3, axis="y")
        verdict = "beyond 2 SE" if r["exceeds_2se"] else "within 2 SE"
        ax.set_title(f"b - a = {r['difference']:+.3g} ± {r['difference_se']:.2g} {unit}\n{verdict}, Welch p = "
                     f"{r['welch_p']:.2g}", fontsize=8)
    lines = []
    for tag, d in zip("ab", designs):
        st = d["studs"]
        lines.append(f"{tag}: {d['name']}: {d['words']}, {len(d['summaries'])} seeds; "
                     f"{st.get('volume_mm3', float('nan')):.0f} mm³ per stud, {st.get('height_mm', float('nan')):.3g} mm tall")
    va, vb = (d["studs"].get("volume_mm3") for d in designs)
    if va and vb and abs(vb - va) > 0.1 * max(va, vb):
        lines.append(f"the stud volumes differ by {100 * (vb - va) / va:+.0f} %: not like for like "
                     "(the thesis compares shapes at equal volume)")
    fig.text(0.01, 0.01, "\n".join(lines), fontsize=7.5, va="bottom", ha="left")
    fig.suptitle("each design's seeds (points), mean ± SE (squares)", fontsize=9)
    fig.tight_layout(rect=(0, 0.05 + 0.035 * len(lines), 1, 0.95))
    atomic_savefig(fig, out, dpi=130)
    return out
