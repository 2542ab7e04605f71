"""The particle-size study's analysis (``analysis = "particle-size"``): torque and wall time
against the sphere radius, with a power-law fit of wall time and its extrapolation to the
radii not run (``particle_size.png``)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..errors import UserError
from ..io.outputs import atomic_savefig
from .rows import mean_std, metric_key

RESULT_KEY = "particle_size"


def check_sweep(path, data: dict, grid: dict):
    """The sweep file's requirements (a grid over the radius), checked when it is loaded."""
    if "bed.radius_m" not in grid:
        raise UserError(f"{path}: analysis = \"particle-size\" needs grid.\"bed.radius_m\"")
    return None


def particle_size_analysis(rows, out: Path):
    """Torque and wall time against the radius; wall time ~ a r^b fitted in log-log."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    mk = metric_key(rows)
    radii = sorted({float(r["bed.radius_m"]) for r in rows}, reverse=True)
    table = []
    for rad in radii:
        sel = [r for r in rows if float(r["bed.radius_m"]) == rad]
        a, m = mean_std([r.get(f"average_{mk}") for r in sel]), mean_std([r.get(f"maximum_{mk}") for r in sel])
        w = mean_std([r.get("wall_time_s") for r in sel])
        table.append({"radius_mm": rad * 1e3, "n": a["n"], "spheres": int(np.mean([r["spheres"] for r in sel])),
                      "steps": int(np.mean([r["steps"] for r in sel])), "average_mean": a["mean"],
                      "average_std": a["std"], "maximum_mean": m["mean"], "maximum_std": m["std"],
                      "wall_time_s": w["mean"]})
    res = {"metric": mk, "table": table}
    if len(table) >= 2:
        x = np.log([t["radius_mm"] for t in table])
        y = np.log([t["wall_time_s"] for t in table])
        b, a0 = np.polyfit(x, y, 1)
        res["wall_time_fit"] = {"exponent": float(b), "coefficient_s": float(math.exp(a0)),
                                "form": "wall_time_s = coefficient_s * radius_mm ** exponent"}
        res["wall_time_extrapolated_s"] = {f"{r:g}": float(math.exp(a0) * r ** b) for r in (4, 3, 2, 1)}
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    r = [t["radius_mm"] for t in table]
    unit = "torque [N.mm]" if mk == "torque_Nmm" else "force [N]"
    axes[0].errorbar(r, [t["average_mean"] for t in table], yerr=[t["average_std"] for t in table], fmt="o-",
                     label="average", capsize=3)
    axes[0].errorbar(r, [t["maximum_mean"] for t in table], yerr=[t["maximum_std"] for t in table], fmt="s-",
                     label="maximum", capsize=3)
    axes[0].set_xlabel("Sphere radius [mm]")
    axes[0].set_ylabel(unit.capitalize())
    axes[0].legend()
    axes[1].loglog(r, [t["wall_time_s"] for t in table], "o", label="measured")
    if "wall_time_fit" in res:
        rr = np.array([1.0, 4.0])
        f = res["wall_time_fit"]
        axes[1].loglog(rr, f["coefficient_s"] * rr ** f["exponent"], "--",
                       label=f"fit: r^{f['exponent']:.2f}")
    axes[1].axhline(7 * 86400, color="k", ls=":", lw=1, label="thesis 1 mm: over a week")
    axes[1].set_xlabel("Sphere radius [mm]")
    axes[1].set_ylabel("Wall time [s]")
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    atomic_savefig(fig, out / "particle_size.png", dpi=120)
    return res


def analyse_sweep(sw, rows, out: Path) -> dict:
    return particle_size_analysis(rows, out)
