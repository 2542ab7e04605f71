"""Reproduce the thesis's rigid-stud DEM figures and write a table and a figure.

    python validation/validate_thesis.py --out out/validation            # both densities, seeds 1-3
    python validation/validate_thesis.py --out out/validation --fast     # also the fast protocol
    python validation/validate_thesis.py --seeds 1 --densities 15220     # a quick look

Round studs, rotation protocol (App. H): the thesis reports (App. D) average / maximum
filtered torque 201.255 / 401.39 N.mm at 15220 kg/m3 and 16.251 / 136.223 N.mm at 1522 kg/m3;
Yade 2023.02a here,
on the thesis's own packing (``validation/yade_crosscheck.py``), gives 94.7 / 147.7 at 15220 kg/m3.  Each run is a
full case run (:func:`studsim.run`); finished runs are reused unless ``--force``.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

THESIS = {15220.0: (201.255, 401.39), 1522.0: (16.251, 136.223)}
YADE_2023 = {15220.0: (212.0, 393.0), 1522.0: (54.0, 133.0)}


def run_all(out: Path, densities, seeds, fast: bool, force: bool, threads: int = 0):
    from studsim.runner import run
    case = Path(__file__).resolve().parents[1] / "cases" / "infill-rotation"
    rows = []
    protocols = [False, True] if fast else [False]
    for fast_ in protocols:
        for rho in densities:
            for seed in seeds:
                name = f"rho{rho:g}_seed{seed}" + ("_fast" if fast_ else "")
                d = out / name
                if (d / "summary.json").exists() and not force:
                    s = json.loads((d / "summary.json").read_text())
                else:
                    s = run(case, [f"materials.infill.density_kg_m3={rho}", f"solver.seed={seed}",
                                   f"protocol.fast={'true' if fast_ else 'false'}", f"solver.threads={threads}"],
                            d, force=True).summary
                rows.append({"protocol": "fast" if fast_ else "thesis", "density_kg_m3": rho, "seed": seed,
                             "average_torque_Nmm": s["average_torque_Nmm"], "maximum_torque_Nmm": s["maximum_torque_Nmm"],
                             "initial_slope_Nmm_per_s": s.get("initial_slope_Nmm_per_s"),
                             "spheres": s["spheres"], "spheres_lost": s.get("spheres_lost", 0),
                             "wall_time_s": s["wall_time_s"]})
    return rows


def summarise(rows):
    out = []
    keys = sorted({(r["protocol"], r["density_kg_m3"]) for r in rows})
    for prot, rho in keys:
        r = [x for x in rows if x["protocol"] == prot and x["density_kg_m3"] == rho]
        a = np.array([x["average_torque_Nmm"] for x in r])
        m = np.array([x["maximum_torque_Nmm"] for x in r])
        th = THESIS.get(rho, (np.nan, np.nan))
        out.append({"protocol": prot, "density_kg_m3": rho, "runs": len(r),
                    "average_mean_Nmm": a.mean(), "average_sd_Nmm": a.std(ddof=1) if len(a) > 1 else 0.0,
                    "maximum_mean_Nmm": m.mean(), "maximum_sd_Nmm": m.std(ddof=1) if len(m) > 1 else 0.0,
                    "thesis_average_Nmm": th[0], "thesis_maximum_Nmm": th[1],
                    "average_vs_thesis_pct": 100 * (a.mean() / th[0] - 1),
                    "maximum_vs_thesis_pct": 100 * (m.mean() / th[1] - 1),
                    "yade2023_average_Nmm": YADE_2023.get(rho, (np.nan,))[0],
                    "yade2023_maximum_Nmm": YADE_2023.get(rho, (np.nan, np.nan))[1]})
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out/validation")
    ap.add_argument("--densities", default="1522,15220")
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--fast", action="store_true", help="also run the fast protocol (lowering 10x faster)")
    ap.add_argument("--force", action="store_true")
    ap.add_argument("--threads", type=int, default=0, help="threads per run (0: all)")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = run_all(out, [float(x) for x in a.densities.split(",")], [int(x) for x in a.seeds.split(",")],
                   a.fast, a.force, a.threads)
    table = summarise(rows)
    from studsim.io.outputs import atomic_write_json, write_csv
    atomic_write_json(out / "validation.json", {"runs": rows, "summary": table})
    write_csv(out / "validation.csv", {k: [t[k] for t in table] for k in table[0] if k != "protocol"})
    for t in table:
        print(f"{t['protocol']:6s} rho {t['density_kg_m3']:7.0f}: average {t['average_mean_Nmm']:7.1f} +- "
              f"{t['average_sd_Nmm']:5.1f} N.mm (thesis {t['thesis_average_Nmm']}, {t['average_vs_thesis_pct']:+.0f} %), "
              f"maximum {t['maximum_mean_Nmm']:7.1f} +- {t['maximum_sd_Nmm']:5.1f} (thesis {t['thesis_maximum_Nmm']}, "
              f"{t['maximum_vs_thesis_pct']:+.0f} %)")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, key, th_i in ((axes[0], "average", 0), (axes[1], "maximum", 1)):
        x = np.arange(len(table))
        ax.bar(x - 0.25, [t[f"{key}_mean_Nmm"] for t in table], 0.25, yerr=[t[f"{key}_sd_Nmm"] for t in table],
               label="studsim (mean, sd)")
        ax.bar(x, [t[f"thesis_{key}_Nmm"] for t in table], 0.25, label="thesis (Yade 2018)")
        ax.bar(x + 0.25, [t[f"yade2023_{key}_Nmm"] for t in table], 0.25, label="Yade 2023")
        ax.set_xticks(x, [f"{t['protocol']}\n{t['density_kg_m3']:.0f} kg/m3" for t in table])
        ax.set_ylabel(f"{key} torque [N.mm]")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "validation.png", dpi=120)
    return table


if __name__ == "__main__":
    main()
    from dem.jit import end_process
    end_process(0)  # no wait on the threading layer's shutdown (dem.jit.end_process)
