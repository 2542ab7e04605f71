"""How far from the studs' path a stud run disturbs the bed: the size of a graded bed's fine
zone, from the fields a run writes (docs/validation/graded-bed.md).

Reads a finished (or running) run's ``fields/particles_*.vtp`` and ``fields/contacts_*.vtp``
(``record.field_interval_s`` chosen so that a frame falls at the end of the lowering, and the
last frame is the end of the rotation; ``record.contact_network = true``), and bins, by
distance from the studs' rotation axis (shells ``--shell-mm`` wide), at each of those two
frames:

- the grains' displacement since the motion started (mean and 95th percentile of its
  magnitude, the mean of its horizontal part and of its vertical one, and the share of grains
  moved by more than a tenth of a grain diameter);
- the mean normal force of the grain-grain contacts whose midpoints lie there, over its mean
  in the outermost shells (the far field, ``--far-mm`` and beyond): the stress the studs add.

    python validation/fine_zone_extent.py studies/rate-independence-1mm/output/runs/time_scale=6__seed1

writes ``validation/results/fine_zone_extent.{csv,md,png}`` (``--out`` for another stem).
"""
from __future__ import annotations

import argparse
import csv
import sys
import tomllib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _frames(folder: Path, kind: str):
    from studsim.io.fields import read_pvd
    return read_pvd(folder / f"{kind}.pvd")


def shell_rows(pos, disp, d_grain, cmid, fn, edges, far_mm):
    rho = np.hypot(pos[:, 0], pos[:, 1])
    mag = np.linalg.norm(disp, axis=1)
    hor = np.hypot(disp[:, 0], disp[:, 1])
    rc = np.hypot(cmid[:, 0], cmid[:, 1])
    far = fn[rc >= far_mm * 1e-3].mean() if np.any(rc >= far_mm * 1e-3) else np.nan
    rows = []
    for a, b in zip(edges[:-1], edges[1:]):
        s = (rho >= a) & (rho < b)
        c = (rc >= a) & (rc < b)
        rows.append({"rho_lo_mm": a * 1e3, "rho_hi_mm": b * 1e3, "grains": int(s.sum()),
                     "mean_displacement_mm": float(mag[s].mean() * 1e3) if s.any() else np.nan,
                     "p95_displacement_mm": float(np.percentile(mag[s], 95) * 1e3) if s.any() else np.nan,
                     "moved_share": float((mag[s] > 0.1 * d_grain[s]).mean()) if s.any() else np.nan,
                     "mean_horizontal_mm": float(hor[s].mean() * 1e3) if s.any() else np.nan,
                     "mean_vertical_mm": float(disp[s, 2].mean() * 1e3) if s.any() else np.nan,
                     "normal_force_over_far": float(fn[c].mean() / far) if c.any() else np.nan})
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", help="a run folder (or its .partial staging folder) with fields/")
    ap.add_argument("--shell-mm", type=float, default=2.0)
    ap.add_argument("--far-mm", type=float, default=44.0, help="the far field: shells from this distance on")
    ap.add_argument("--out", default=str(ROOT / "validation" / "results" / "fine_zone_extent"))
    a = ap.parse_args(argv)
    import pyvista as pv

    from studsim.rates import lowering_speed_m_s
    run = Path(a.run)
    cfg = tomllib.loads((run / "config.resolved.toml").read_text())
    p = cfg["protocol"]
    t_lower = p["lower_depth_m"] / lowering_speed_m_s(p)
    parts = _frames(run / "fields", "particles")
    nets = dict(_frames(run / "fields", "contacts"))
    pick = {"end of lowering": min(parts, key=lambda f: abs(f[0] - t_lower)), "end of rotation": parts[-1]}
    L = cfg["bed"]["box_inside_m"]
    edges = np.arange(0.0, L / 2 + 1e-12, a.shell_mm * 1e-3)
    out = {}
    for name, (t, f) in pick.items():
        m = pv.read(f)
        pos = np.asarray(m.points, float)
        disp = np.asarray(m.point_data["displacement_m"], float)
        d = 2.0 * np.asarray(m.point_data["radius_m"], float)
        net = pv.read(nets[t])
        lines = np.asarray(net.lines).reshape(-1, 3)[:, 1:]
        P = np.asarray(net.points, float)
        mid = 0.5 * (P[lines[:, 0]] + P[lines[:, 1]])
        fn = np.asarray(net.cell_data["normal_force_N"], float)
        out[name] = {"t_s": t, "rows": shell_rows(pos, disp, d, mid, fn, edges, a.far_mm)}
        print(f"{name}: frame at {t:.3f} s ({f.name}), {len(pos)} grains, {len(fn)} contacts", flush=True)
    stem = Path(a.out)
    stem.parent.mkdir(parents=True, exist_ok=True)
    keys = ["rho_lo_mm", "rho_hi_mm", "grains", "mean_displacement_mm", "p95_displacement_mm", "moved_share",
            "mean_horizontal_mm", "mean_vertical_mm", "normal_force_over_far"]
    with open(stem.with_suffix(".csv"), "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["frame", "t_s"] + keys)
        for name, d in out.items():
            for r in d["rows"]:
                w.writerow([name, f"{d['t_s']:.4f}"] + [f"{r[k]:.4g}" if isinstance(r[k], float) else r[k] for k in keys])
    md = [f"# How far the studs disturb the bed: `{run}`", "",
          f"Command: `python validation/fine_zone_extent.py {a.run}`", "",
          "| shell [mm] | " + " | ".join(f"{n}: mean / p95 displacement, mean horizontal / vertical [mm]; moved > 0.1 d; "
                                          "contact force / far" for n in out) + " |",
          "|---|" + "---|" * len(out)]
    for k in range(len(edges) - 1):
        cells = []
        for d in out.values():
            r = d["rows"][k]
            cells.append(f"{r['mean_displacement_mm']:.3f} / {r['p95_displacement_mm']:.3f}, {r['mean_horizontal_mm']:.3f} / "
                         f"{r['mean_vertical_mm']:+.3f}; {r['moved_share']:.2f}; {r['normal_force_over_far']:.2f}")
        r0 = out["end of lowering"]["rows"][k]
        md.append(f"| {r0['rho_lo_mm']:.0f}-{r0['rho_hi_mm']:.0f} | " + " | ".join(cells) + " |")
    stem.with_suffix(".md").write_text("\n".join(md) + "\n")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(3, 1, figsize=(6.5, 7.5), sharex=True, constrained_layout=True)
    for name, d in out.items():
        x = [0.5 * (r["rho_lo_mm"] + r["rho_hi_mm"]) for r in d["rows"]]
        ax[0].semilogy(x, [r["p95_displacement_mm"] for r in d["rows"]], "o-", ms=3, label=f"{name}: 95th percentile")
        ax[0].semilogy(x, [r["mean_horizontal_mm"] for r in d["rows"]], "s--", ms=3, label=f"{name}: mean horizontal")
        ax[1].plot(x, [r["moved_share"] for r in d["rows"]], "o-", ms=3, label=name)
        ax[2].plot(x, [r["normal_force_over_far"] for r in d["rows"]], "o-", ms=3, label=name)
    ax[0].set_ylabel("grain displacement [mm]")
    ax[1].set_ylabel("share moved > 0.1 d")
    ax[2].set_ylabel("contact normal force / far field")
    ax[2].axhline(1.0, color="0.5", lw=0.8)
    ax[0].legend(fontsize=7)
    ax[2].set_xlabel("distance from the studs' rotation axis [mm]")
    ax[0].set_title(f"What the studs move and load: {run.name}", fontsize=10)
    fig.savefig(stem.with_suffix(".png"), dpi=130)
    print(f"wrote {stem}.csv, .md, .png")


if __name__ == "__main__":
    main()
