"""How the calibrated infill density changes with grain size: one figure and one table from the
density calibrations archived at the grain-size study's settings (``protocol.time_scale = 3``,
100 mm box), without running any.

``python validation/calibration_by_grain_size.py [OUT]`` (default ``validation/results``): reads
the calibration tables ``calibrate_density_r4_fast.json``, ``calibrate_density_r2.json`` and
``calibrate_density_r2_near.json`` and ``calibrate_density_r1.json`` from ``OUT`` (each written by its sweep's analysis and copied there:
``studsim sweep studies/calibrate-density-r<k>...``; the sizes whose table is missing are left out)
and writes ``calibration_by_grain_size.{md,png}``: per grain diameter [mm] the density [kg/m³]
that matches the lab's average torque, the one that matches its maximum, and the one to use, each
with its 95 % interval from the bootstrap over the seeds.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

#: (grain set, diameter [mm], table): with the thesis's two densities (1522 and 15220 kg/m³)
#: and with two near the answer (9615.2 and 15220)
SIZES = (("r = 4 mm", 8.0, "calibrate_density_r4_fast.json"),
         ("r = 2 mm", 4.0, "calibrate_density_r2.json"),
         ("r = 2 mm", 4.0, "calibrate_density_r2_near.json"),
         ("r = 1 mm", 2.0, "calibrate_density_r1.json"))
KEYS = (("density_for_average_kg_m3", "for the average torque"),
        ("density_for_maximum_kg_m3", "for the maximum torque"),
        ("density_to_use_kg_m3", "to use"))


def load(out: Path) -> list[dict]:
    rows = []
    for label, d_mm, name in SIZES:
        f = out / name
        if not f.exists():
            continue
        cal = json.loads(f.read_text())
        row = {"grain set": label, "d_mm": d_mm, "densities_kg_m3": cal["densities_kg_m3"],
               "seeds": cal.get("seeds"), "file": name,
               "runs_per_density": [sum(1 for x in cal["runs"] if x["density_kg_m3"] == rho)
                                    for rho in cal["densities_kg_m3"]]}
        for key, _ in KEYS:
            row[key] = cal[key]
            row[key + "_ci95"] = ((cal.get("bootstrap") or {}).get(key) or {}).get("ci95")
        rows.append(row)
    return rows


def write(rows: list[dict], out: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker
    lines = ["Calibrated infill density by grain size (k = 3, 100 mm box; 95 % bootstrap intervals over the seeds)",
             "", "| grain set | d [mm] | densities run [kg/m³] | runs at each | " + " | ".join(t for _, t in KEYS)
             + " | table |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        cells = []
        for key, _ in KEYS:
            ci = r[key + "_ci95"]
            cells.append(f"{r[key]:,.0f}" + (f" ({ci[0]:,.0f}-{ci[1]:,.0f})" if ci else ""))
        lines.append(f"| {r['grain set']} | {r['d_mm']:.0f} | {' / '.join(f'{x:g}' for x in r['densities_kg_m3'])} | "
                     + " / ".join(str(n) for n in r["runs_per_density"]) + " | "
                     + " | ".join(cells) + f" | `{r['file']}` |")
    lines += ["", "Where a density has one run, the bootstrap holds it fixed: the interval carries the other density's spread only (a lower bound); with one run at each, no interval."]
    (out / "calibration_by_grain_size.md").write_text("\n".join(lines) + "\n")
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    schemes = {}
    for r in rows:
        schemes.setdefault(tuple(r["densities_kg_m3"]), []).append(r)
    for j, (key, title) in enumerate(KEYS):
        for si, (dens, rs) in enumerate(schemes.items()):
            x = [r["d_mm"] * (1 + 0.03 * (j - 1) + 0.012 * si) for r in rs]
            y = [r[key] for r in rs]
            lo = [r[key] - r[key + "_ci95"][0] if r[key + "_ci95"] else 0.0 for r in rs]
            hi = [r[key + "_ci95"][1] - r[key] if r[key + "_ci95"] else 0.0 for r in rs]
            ax.errorbar(x, y, yerr=[lo, hi], fmt="o-" if si == 0 else "s--", mfc=None if si == 0 else "none",
                        capsize=3, color=f"C{j}", label=f"{title} ({' / '.join(f'{d:g}' for d in dens)} kg/m³)")
    ax.set_xscale("log")
    ds = sorted({r["d_mm"] for r in rows})
    ax.set_xticks(ds, [f"{d:g}" for d in ds])
    ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax.set_xlabel("grain diameter [mm]")
    ax.set_ylabel("calibrated density [kg/m³]")
    ax.set_title("Density calibration against grain size (95 % intervals)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "calibration_by_grain_size.png", dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    out = Path(argv[0]) if argv else Path("validation/results")
    rows = load(out)
    if not rows:
        print(f"{out}: no calibration tables ({', '.join(n for *_, n in SIZES)})", file=sys.stderr)
        return 2
    write(rows, out)
    print(f"{len(rows)} grain sizes; wrote calibration_by_grain_size.md and .png in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
