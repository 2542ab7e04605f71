"""Coupling convergence studies: ``studsim convergence CASE --vary KEY=V1,V2,...``.

Runs the case once per value of KEY (coupling.n_sub, fem.mesh_size_m, coupling.scheme,
...), each into ``OUT/<KEY>=<V>/`` (an existing finished run is reused), or with
``--seeds 1,2,3`` once per value and seed into ``OUT/<KEY>=<V>/seed<S>/`` (a DEM run is
chaotic: one run's metrics move with any perturbation by about the seed spread, so a
coupling parameter's effect shows only in ensemble means), then writes
``convergence.csv`` / ``convergence.md`` (metrics and their change against the finest
run: the smallest numeric value, or the first value for words) and
``convergence.png`` (log-log change against the varied value), and prints the
observed order (slope of log|change| against log value).
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..config import load_case, parse_set
from ..errors import UserError
from ..io import owned
from ..io.outputs import atomic_savefig, atomic_write_text
from .independence import order_fit

METRICS = ("average_torque_Nmm", "maximum_torque_Nmm", "average_force_N", "peak_von_mises_MPa",
           "max_tip_deflection_mm", "max_foot_force_N", "max_foot_moment_z_Nmm", "wall_time_s")


def _metrics(summary: dict) -> dict:
    c = summary.get("coupling") or {}
    out = {k: summary.get(k) for k in ("average_torque_Nmm", "maximum_torque_Nmm", "average_force_N")}
    pk = c.get("peak_von_mises_MPa") or {}
    out["peak_von_mises_MPa"] = max(pk.values()) if pk else None
    for k in ("max_tip_deflection_mm", "max_foot_force_N", "max_foot_moment_z_Nmm"):
        out[k] = c.get(k)
    out["wall_time_s"] = summary.get("wall_time_s")
    # the explicit scheme's fallbacks to the implicit one (diagnostics, not convergence metrics)
    out["fallbacks"] = len(c.get("fallbacks") or [])
    n = c.get("coupling_steps")
    out["implicit_steps_percent"] = 100.0 * c.get("implicit_steps", 0) / n if n else None
    return out


def parse_vary(text: str):
    if "=" not in text:
        raise UserError(f"--vary: expected KEY=V1,V2,..., got {text!r}")
    key, vals = text.split("=", 1)
    values = [v for _, v in parse_set([f"{key}={v}" for v in vals.split(",")])]
    if len(values) < 2:
        raise UserError(f"--vary {key}: give at least two values")
    return key.strip(), values


def parse_seeds(text: str | None):
    """``--seeds 1,2,3`` -> [1, 2, 3]; None -> None (one run per value, the case's seed)."""
    if text is None:
        return None
    try:
        seeds = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise UserError(f"--seeds: expected integers like 1,2,3, got {text!r}") from None
    if not seeds or len(set(seeds)) != len(seeds):
        raise UserError(f"--seeds: give distinct integers, got {text!r}")
    return seeds


def run_study(case: str, vary: str, sets=(), out: Path | None = None, force=False, progress=True, seeds=None):
    """Run the case for each value of the varied key (and, with ``seeds``, each seed: an
    ensemble per value, since one DEM run is chaotic), then write the table, plot and
    orders.  With seeds, a row holds the mean over the seeds, ``<metric>_std`` (sample
    standard deviation) and the change of the mean against the finest run with its
    standard error (``<metric>_change_se_percent``); the observed order uses only changes
    larger than two standard errors."""
    from ..runner import run
    key, values = parse_vary(vary)
    cfg0, path = load_case(case, list(sets))
    out = Path(out) if out else path.parent / "convergence"
    mine = [out / "convergence.csv", out / "convergence.md", out / "convergence.png"]
    owned.claim(mine)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for v in values:
        lit = json.dumps(v) if isinstance(v, str) else repr(v)
        per_seed = []
        for seed in (seeds or [None]):
            extra = [f"{key}={lit}"] + ([f"solver.seed={seed}"] if seed is not None else [])
            load_case(case, [*sets, *extra])  # every variant's keys checked before the first run
            run_dir = out / f"{key}={v}" / (f"seed{seed}" if seed is not None else "")
            sfile = run_dir / "summary.json"
            if sfile.exists() and not force:
                summary = json.loads(sfile.read_text())
            else:
                summary = run(case, [*sets, *extra], run_dir, force=True, progress=progress).summary
            per_seed.append(_metrics(summary))
        row = {key: v, "seeds": len(per_seed)}
        for m in METRICS:
            xs = [r[m] for r in per_seed if isinstance(r.get(m), (int, float))]
            if len(xs) == len(per_seed) and xs:
                row[m] = float(np.mean(xs))
                if seeds:
                    row[f"{m}_std"] = float(np.std(xs, ddof=1)) if len(xs) > 1 else 0.0
            else:
                row[m] = None
        row["fallbacks"] = sum(r["fallbacks"] for r in per_seed)
        imp = [r["implicit_steps_percent"] for r in per_seed if r["implicit_steps_percent"] is not None]
        row["implicit_steps_percent"] = float(np.mean(imp)) if imp else None
        rows.append(row)
        print(f"{key} = {v}: " + ", ".join(f"{k} {rows[-1][k]:.5g}" for k in METRICS
                                             if isinstance(rows[-1].get(k), (int, float))), flush=True)
    numeric = all(isinstance(v, (int, float)) for v in values)
    finest = int(np.argmin(values)) if numeric else 0
    orders = {}
    for m in METRICS:
        if m == "wall_time_s":
            continue
        ref = rows[finest].get(m)
        if not isinstance(ref, (int, float)):
            continue
        se_ref2 = rows[finest].get(f"{m}_std", 0.0) ** 2 / rows[finest]["seeds"]
        for r in rows:
            r[f"{m}_change_percent"] = (100.0 * (r[m] - ref) / ref) if ref else float("nan")
            if seeds:
                se = 0.0 if r is rows[finest] else math.sqrt(r[f"{m}_std"] ** 2 / r["seeds"] + se_ref2)
                r[f"{m}_change_se_percent"] = 100.0 * se / abs(ref) if ref else float("nan")
        if numeric:
            order, _ = order_fit((r[key], r[m] - ref, r[f"{m}_change_se_percent"] * abs(ref) / 100.0 if seeds else None)
                                 for i, r in enumerate(rows) if i != finest)
            if np.isfinite(order):
                orders[m] = order
    import csv
    import io
    names = list(dict.fromkeys(k for r in rows for k in r))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=names)
    w.writeheader()
    w.writerows(rows)
    atomic_write_text(out / "convergence.csv", buf.getvalue())
    head = [key] + [m for m in METRICS if any(isinstance(r.get(m), (int, float)) for r in rows)]
    diag = [d for d in ("fallbacks", "implicit_steps_percent") if any(r.get(d) for r in rows)]
    lines = ["| " + " | ".join(head + diag) + " |", "|" + "---|" * len(head + diag)]
    for r in rows:
        cells = [str(r[key])]
        for m in head[1:]:
            v = r.get(m)
            if v is None:
                cells.append("")
                continue
            txt = f"{v:.4g}" + (f" ± {r[f'{m}_std']:.2g}" if seeds else "")
            ch = r.get(f"{m}_change_percent")
            if ch is not None and math.isfinite(ch) and m != "wall_time_s":
                se = r.get(f"{m}_change_se_percent")
                txt += f" ({ch:+.2f}" + (f" ± {se:.2f}" if se is not None and math.isfinite(se) else "") + " %)"
            cells.append(txt)
        cells += [f"{r[d]:.3g}" if r.get(d) is not None else "" for d in diag]
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    ens = (f"means over seeds {', '.join(map(str, seeds))} ± sample standard deviation; changes ± their "
           "standard error; orders from changes above two standard errors only. ") if seeds else ""
    lines.append(f"{ens}finest: {key} = {values[finest]}; observed order (slope of log|change| vs log {key}): "
                 + (", ".join(f"{m} {o:.2f}" for m, o in orders.items()) if orders else "n/a"))
    atomic_write_text(out / "convergence.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    if numeric:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(figsize=(6, 4))
        for m in head[1:]:
            if m == "wall_time_s":
                continue
            ref = rows[finest][m]
            pts = [(r[key], abs(r[m] - ref) / abs(ref)) for i, r in enumerate(rows)
                   if i != finest and isinstance(r.get(m), (int, float)) and r[m] != ref and ref]
            if pts:
                ax.loglog(*zip(*pts), "o-", label=m)
        ax.set_xlabel(key)
        ax.set_ylabel("|change to finest| / finest")
        ax.legend(fontsize=7)
        fig.tight_layout()
        atomic_savefig(fig, out / "convergence.png", dpi=110)
    owned.record(mine)
    return rows, orders
