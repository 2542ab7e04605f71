"""The coupling's deterministic benchmarks as studies: tables, fitted orders, plots.

Runs :mod:`coupling.verification`'s scenes on the deformable assembly of
``cases/coupled-rotation`` (a coarse FEM mesh: the benchmarks test the loop, not the
mesh; steel frictionless, ``coupling.fallback = "none"`` so that an unstable explicit run
shows):

- ``static``: benchmark (a), the staggered answer against the monolithic one, the error at
  the end of the ramp against ``n_sub`` (both schemes), relaxation (explicit) and
  tolerance (implicit), and after the hold; the explicit scheme's stability against
  relaxation and the loop gain (a soft foot proxy), against the prediction omega lambda < 2.
- ``impact``: benchmark (b), a sphere striking a tip: impulse, peak force and peak tip
  deflection against ``n_sub`` for both schemes, against the monolithic integration (itself
  checked against the mass-spring solution, F_peak = v0 sqrt(m k_eff), k_eff = kn / (1 + lambda)).
- ``stability``: the explicit scheme in a sustained contact (a sphere pushed onto a tip)
  against ``n_sub`` and the loop gain.

``python validation/coupling_benchmarks.py [--quick] [--only static,impact,stability]``
writes ``coupling_<study>.csv`` / ``.md`` / ``.png`` (``docs/validation/coupling-convergence.md``).
"""
from __future__ import annotations

import csv
import math
import time
from pathlib import Path

import numpy as np

from coupling import verification as V

from ..config import load_case
from ..runner import make_driver
from ..specs import material

ROOT = Path(__file__).resolve().parents[2]
CASE = ROOT / "cases" / "coupled-rotation"
#: the benchmarks' settings on top of the case: a coarse assembly mesh (236 surface nodes),
#: frictionless steel, divergence reported instead of rewound
BASE = ["fem.mesh_size_m=0.01", "fem.curvature_points=10", "studs.ring_radius_m=0.015", "solver.threads=1",
        "materials.steel.friction_deg=0", 'coupling.fallback="none"', "coupling.max_displacement_m=1e-3"]


def driver(sets=()):
    """(config, :class:`coupling.staggered.StaggeredDriver`) of the benchmark assembly with
    ``sets`` (``key=value`` overrides) on top of :data:`BASE`."""
    cfg, _ = load_case(CASE, BASE + list(sets))
    return cfg, make_driver(cfg)


def materials(cfg):
    return material(cfg, "infill"), material(cfg, "steel")


def fitted_order(x, err, min_points: int = 3) -> float:
    """Least-squares slope of log(err) against log(x) (NaN with fewer than ``min_points``
    finite, positive errors)."""
    x, err = np.asarray(x, float), np.asarray(err, float)
    ok = np.isfinite(err) & (err > 0)
    if ok.sum() < min_points:
        return float("nan")
    return float(np.polyfit(np.log(x[ok]), np.log(err[ok]), 1)[0])


# ----------------------------------------------------------------------------- static
def static_runs(n_subs=(10, 20, 50, 100, 200), relaxations=(1.0, 0.75, 0.5, 0.25), tolerances=(1e-2, 1e-4, 1e-6, 1e-8),
                foot_young_Pa: float = 2e5, soft_foot_young_Pa: float = 3e4, stability_relaxations=(1.0, 0.75, 0.7, 0.66, 0.5),
                medium_foot_young_Pa: float = 6e4, stability_n_subs=(1, 2, 3, 4, 8), ramp_steps: int = 4000,
                hold_steps: int = 4000, depth_m: float = 5e-5, progress=print) -> list[dict]:
    """Benchmark (a) runs: one row per (scheme, n_sub, relaxation, tolerance, foot).  The
    stability rows: relaxations on the soft foot at the middle n_sub, and n_sub values at
    relaxation 1 on the medium foot (its loop gain between 1 and 2)."""
    rows = []
    plan = [("explicit", n, 1.0, 0.0, foot_young_Pa, "n_sub") for n in n_subs]
    plan += [("implicit", n, 1.0, 1e-8, foot_young_Pa, "n_sub") for n in n_subs]
    mid = n_subs[len(n_subs) // 2]
    plan += [("explicit", mid, w, 0.0, foot_young_Pa, "relaxation") for w in relaxations if w != 1.0]
    plan += [("implicit", mid, 1.0, t, foot_young_Pa, "tolerance") for t in tolerances if t != 1e-8]
    plan += [("explicit", mid, w, 0.0, soft_foot_young_Pa, "stability") for w in stability_relaxations]
    plan += [("explicit", n, 1.0, 0.0, medium_foot_young_Pa, "stability") for n in stability_n_subs]
    for scheme, n, w, tol, foot, study in plan:
        sets = [f'coupling.scheme="{scheme}"', f"coupling.n_sub={n}", f"coupling.relaxation={w}",
                f"fem.foot.young_Pa={foot}", "coupling.max_iterations=60"]
        if tol:
            sets.append(f"coupling.tolerance={tol}")
        cfg, d = driver(sets)
        sc, wall = V.fixed_spheres_under_tips(d, *materials(cfg))
        r = V.static_press(d, sc, wall, depth_m, ramp_steps, hold_steps)
        row = {"study": study, "scheme": scheme, "n_sub": n, "relaxation": w, "tolerance": tol,
               "foot_young_Pa": foot, "coupling_step_s": n * sc.dt, "ramp_error": r.ramp_error,
               "hold_error": r.hold_error, "ramp_force_error": r.ramp_force_error,
               "hold_force_error": r.hold_force_error, "force_N": r.force_N,
               "tip_deflection_um": r.tip_deflection_m * 1e6, "loop_gain": r.loop_gain,
               "omega_lambda": w * r.loop_gain,
               "predicted_stable": V.explicit_stable(r.loop_gain, n, w) if np.isfinite(r.loop_gain) else "",
               "predicted_rate": V.explicit_rate(r.loop_gain, n, w) if scheme == "explicit" else "",
               "measured_rate": r.hold_rate,
               "stable": r.stable,
               "diverged": r.diverged.split(": ", 1)[-1][:120],
               "coupling_steps": r.coupling_steps, "iterations": r.iterations, "wall_s": r.wall_s}
        rows.append(row)
        progress(f"static {study}: {scheme} n_sub={n} relaxation={w} tolerance={tol} foot={foot:g} Pa: ramp error "
                 f"{r.ramp_error:.3g}, hold error {r.hold_error:.3g}, lambda {r.loop_gain:.3g}"
                 + (f" (diverged: {row['diverged']})" if r.diverged else ""))
    return rows


# ----------------------------------------------------------------------------- impact
def impact_runs(n_subs=(1, 2, 4, 8, 16, 32, 64, 128), foot_young_Pa: float = 2e5, dt_fraction: float = 0.001,
                speed_m_s: float = 0.5, steps: int | None = None, progress=print) -> tuple[list[dict], dict]:
    """Benchmark (b) runs: the monolithic reference and one row per (scheme, n_sub)."""
    cfg, d = driver(['coupling.scheme="implicit"', f"fem.foot.young_Pa={foot_young_Pa}"])
    sc, wall = V.sphere_under_tip(d, *materials(cfg), speed_m_s=speed_m_s, dt_fraction=dt_fraction)
    # the contact's loop gain and the mass-spring answer, from a pressed copy of the scene
    probe, pw = V.sphere_under_tip(d, *materials(cfg), speed_m_s=0.0, gap_m=-1e-5, dt_fraction=dt_fraction)
    um, _, _ = V.monolithic_static(probe, pw, d.C)
    gain = V.loop_gain(probe, pw, d.C, um)
    mass = float(sc.mass[0])
    kn = _normal_stiffness(probe, pw)
    k_eff = kn / (1.0 + gain)
    duration = math.pi * math.sqrt(mass / k_eff)
    if steps is None:
        steps = int(round(1.6 * duration / sc.dt))
    ref = V.monolithic_impact(d, sc, wall, steps)
    analytic = {"impulse_Ns": 2 * mass * speed_m_s, "peak_force_N": speed_m_s * math.sqrt(mass * k_eff),
                "contact_steps": duration / sc.dt}
    reference = {"foot_young_Pa": foot_young_Pa, "dt_s": sc.dt, "steps": steps, "loop_gain": gain, "kn_N_m": kn,
                 "mass_kg": mass, "impulse_Ns": ref.impulse_Ns, "peak_force_N": ref.peak_force_N,
                 "peak_tip_deflection_um": ref.peak_tip_deflection_m * 1e6, "contact_steps": ref.contact_steps,
                 "rebound_speed_m_s": ref.rebound_speed_m_s, "analytic": analytic, "wall_s": ref.wall_s,
                 "time_s": sc.dt * np.arange(1, steps + 1), "force_N": ref.force_N, "tip_um": ref.tip_m * 1e6}
    progress(f"impact reference (monolithic, foot {foot_young_Pa:g} Pa): impulse {ref.impulse_Ns:.5g} N s "
             f"(2 m v0 = {analytic['impulse_Ns']:.5g}), peak force {ref.peak_force_N:.5g} N (mass-spring "
             f"{analytic['peak_force_N']:.5g}), {ref.contact_steps} contact steps, lambda {gain:.3g}")
    rows = []
    for scheme in ("explicit", "implicit"):
        for n in n_subs:
            sets = [f'coupling.scheme="{scheme}"', f"coupling.n_sub={n}", f"fem.foot.young_Pa={foot_young_Pa}",
                    "coupling.tolerance=1e-10", "coupling.max_iterations=100"]
            cfg, d = driver(sets)
            sc, wall = V.sphere_under_tip(d, *materials(cfg), speed_m_s=speed_m_s, dt_fraction=dt_fraction)
            r = V.impact(d, sc, wall, steps)
            row = {"scheme": scheme, "n_sub": n, "foot_young_Pa": foot_young_Pa,
                   "coupling_steps_per_contact": ref.contact_steps / n,
                   "impulse_error": abs(r.impulse_Ns / ref.impulse_Ns - 1),
                   "peak_force_error": abs(r.peak_force_N / ref.peak_force_N - 1),
                   "peak_tip_error": abs(r.peak_tip_deflection_m / ref.peak_tip_deflection_m - 1),
                   "impulse_Ns": r.impulse_Ns, "peak_force_N": r.peak_force_N,
                   "peak_tip_deflection_um": r.peak_tip_deflection_m * 1e6, "rebound_speed_m_s": r.rebound_speed_m_s,
                   "iterations": r.iterations, "wall_s": r.wall_s, "diverged": r.diverged.split(": ", 1)[-1][:120],
                   "_force_N": r.force_N, "_tip_um": r.tip_m * 1e6}
            rows.append(row)
            progress(f"impact: {scheme} n_sub={n}: impulse error {row['impulse_error']:.3g}, peak force error "
                     f"{row['peak_force_error']:.3g}, peak tip error {row['peak_tip_error']:.3g}")
    return rows, reference


def _normal_stiffness(scene, wall) -> float:
    """kn of the scene's one sphere-wall contact: the normal force over the overlap."""
    from dem.materials import contact_stiffness
    m_s, m_w = scene.materials[0], scene.materials[1]
    r = float(scene.radius[0])
    kn, _ = contact_stiffness(m_s.young_Pa, r, m_s.poisson, m_w.young_Pa, r, m_w.poisson)
    return float(kn)


# -------------------------------------------------------------------------- stability
def stability_runs(feet_young_Pa=(3e4, 1.5e4, 1e4, 7e3, 5e3), n_subs=(2, 8, 32, 128, 512), dt_fraction: float = 0.01,
                   min_steps: int = 6400, progress=print) -> list[dict]:
    """The explicit scheme in a sustained contact: stable or not, per loop gain and n_sub."""
    rows = []
    for foot in feet_young_Pa:
        cfg, d = driver([f"fem.foot.young_Pa={foot}"])
        probe, pw = V.sphere_under_tip(d, *materials(cfg), speed_m_s=0.0, gap_m=-1e-5)
        um, _, _ = V.monolithic_static(probe, pw, d.C)
        gain = V.loop_gain(probe, pw, d.C, um)
        for n in n_subs:
            cfg, d = driver([f"fem.foot.young_Pa={foot}", 'coupling.scheme="explicit"', f"coupling.n_sub={n}"])
            sc, wall = V.sphere_under_tip(d, *materials(cfg), speed_m_s=0.0, gap_m=0.0, push_m_s2=1000.0,
                                          damping=0.2, dt_fraction=dt_fraction)
            half_period = math.pi * math.sqrt(float(sc.mass[0]) * (1 + gain) / _normal_stiffness(sc, wall)) / sc.dt
            r = V.pressed_sphere(d, sc, wall, max(min_steps, 40 * n))
            rows.append({"foot_young_Pa": foot, "loop_gain": gain, "n_sub": n,
                         "coupling_step_over_half_period": n / half_period,
                         "frozen_bed_stable": V.explicit_stable(gain, n), "stable": r.stable,
                         "force_error": r.force_error, "growth": r.growth, "diverged": r.diverged.split(": ", 1)[-1][:120],
                         "coupling_steps": r.coupling_steps, "wall_s": r.wall_s})
            progress(f"stability: foot {foot:g} Pa (lambda {gain:.3g}) n_sub={n}: {'stable' if r.stable else 'UNSTABLE'} "
                     f"(force error {r.force_error:.2g}, growth {r.growth:.2g})")
    return rows


# ------------------------------------------------------------------------ the real bed
def bed_loop_gain(sets=(), progress=print) -> dict:
    """The loop gain lambda of ``cases/coupled-rotation`` (with ``sets``) at the end of its
    lowering: the bed built as a run builds it (through the bed cache), the assembly lowered
    rigidly, then lambda = rho(C dF/du) with the grains frozen (:func:`coupling.verification.
    loop_gain`), beside the contact half period pi sqrt(m / kn) of one grain on the steel
    and the time step, so that the case's n_sub can be read against the stability map."""
    from coupling.loop_gain import loop_gain_estimate
    from dem.materials import contact_stiffness

    from .. import bed_cache
    from ..scene_build import base_scene, build_bed
    from ..stud_run import place_studs, plan_phases
    cfg, _ = load_case(CASE, list(sets))
    d = make_driver(cfg)
    t0 = time.perf_counter()
    scene, top, _, _, _ = bed_cache.load_or_build(cfg, lambda: build_bed(cfg), base_scene, CASE)
    w, top = place_studs(scene, cfg, d, top)  # where a run starts the tips
    lower = [ph for ph in plan_phases(scene, cfg, w) if ph.name == "lower"][0]
    scene.set_time_step(lower.dt)
    scene.set_wall_motion(w, lower.velocity, lower.omega)
    progress(f"bed loop gain: {scene.n_spheres} spheres, lowering {lower.steps} steps rigidly")
    scene.run(lower.steps)
    scene.set_wall_motion(w, (0.0, 0.0, 0.0))
    u0 = np.zeros((len(d.nodes), 3))
    t_exact = time.perf_counter()
    gain = V.loop_gain(scene, w, d.C, u0)
    t_exact = time.perf_counter() - t_exact
    t_est = time.perf_counter()
    estimate = loop_gain_estimate(scene, w, d.C, u0)
    t_est = time.perf_counter() - t_est
    F = V.wall_force_function(scene, w)(u0)
    inf, steel = materials(cfg)
    r = float(np.median(scene.radius))
    kn, _ = contact_stiffness(inf.young_Pa, r, inf.poisson, steel.young_Pa, r, steel.poisson)
    m = inf.density_kg_m3 * 4.0 / 3.0 * math.pi * r**3
    half = math.pi * math.sqrt(m / kn)
    rot = [ph for ph in plan_phases(scene, cfg, w) if ph.name == "rotate"][0]
    out = {"spheres": scene.n_spheres, "loop_gain": gain, "loop_gain_estimate": estimate, "exact_s": t_exact,
           "estimate_s": t_est, "loaded_vertices": int(np.count_nonzero(np.abs(F).sum(1))),
           "force_z_N": float(F[:, 2].sum()), "contact_half_period_s": half, "lower_dt_s": lower.dt,
           "rotate_dt_s": rot.dt, "half_period_steps": half / rot.dt, "n_sub": cfg["coupling"]["n_sub"],
           "frozen_bed_min_n_sub": V.explicit_min_n_sub(gain, cfg["coupling"]["relaxation"]),
           "wall_s": time.perf_counter() - t0}
    progress(f"bed loop gain {gain:.3g} ({out['loaded_vertices']} loaded vertices, {out['force_z_N']:.1f} N); "
             f"contact half period {half * 1e3:.3g} ms = {out['half_period_steps']:.0f} rotation steps")
    return out


# ----------------------------------------------------------------------------- output
def write_csv(path: Path, rows: list[dict]):
    keys = [k for k in rows[0] if not k.startswith("_")]
    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    tmp.replace(path)


def _md_table(rows, cols, fmt=None) -> str:
    fmt = fmt or {}
    out = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        out.append("| " + " | ".join(fmt.get(c, _fmt)(r[c]) for c in cols) + " |")
    return "\n".join(out)


def _fmt(v):
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


def static_report(rows) -> tuple[str, dict]:
    orders = {s: fitted_order([r["n_sub"] for r in rows if r["study"] == "n_sub" and r["scheme"] == s],
                              [r["ramp_error"] for r in rows if r["study"] == "n_sub" and r["scheme"] == s])
              for s in ("explicit", "implicit")}
    rel = [r for r in rows if r["study"] in ("relaxation", "n_sub") and r["scheme"] == "explicit"
           and r["n_sub"] == next(x["n_sub"] for x in rows if x["study"] == "relaxation")]
    md = ["## Benchmark (a): quasi-static press, staggered against monolithic", "",
          f"Fitted order of the ramp error in n_sub: explicit {orders['explicit']:.3f}, implicit {orders['implicit']:.3f}.", "",
          _md_table([r for r in rows if r["study"] == "n_sub"],
                    ["scheme", "n_sub", "ramp_error", "hold_error", "ramp_force_error", "hold_force_error", "iterations",
                     "loop_gain"]), "",
          "Relaxation (explicit) and tolerance (implicit):", "",
          _md_table(sorted(rel, key=lambda r: -r["relaxation"]) + [r for r in rows if r["study"] == "tolerance"],
                    ["scheme", "n_sub", "relaxation", "tolerance", "ramp_error", "hold_error", "iterations"]), "",
          "Stability of the explicit scheme on soft foot proxies (prediction: stable iff omega lambda < 2 n_sub / "
          "(n_sub + 1)):", "",
          _md_table([r for r in rows if r["study"] == "stability"],
                    ["foot_young_Pa", "n_sub", "relaxation", "loop_gain", "omega_lambda", "predicted_rate", "measured_rate",
                     "predicted_stable", "stable", "hold_error", "diverged"])]
    return "\n".join(md), orders


def impact_report(rows, ref) -> tuple[str, dict]:
    orders = {}
    for s in ("explicit", "implicit"):
        # past the one DEM step of lag that even n_sub = 1 has, and with the contact resolved
        sel = [r for r in rows if r["scheme"] == s and r["n_sub"] >= 4 and r["coupling_steps_per_contact"] >= 8]
        for m in ("impulse_error", "peak_force_error", "peak_tip_error"):
            orders[f"{s}_{m}"] = fitted_order([r["n_sub"] for r in sel], [r[m] for r in sel])
    a = ref["analytic"]
    md = ["## Benchmark (b): a sphere striking a stud tip", "",
          f"Monolithic reference: foot E = {ref['foot_young_Pa']:g} Pa, loop gain {ref['loop_gain']:.4g}, dt = "
          f"{ref['dt_s']:.4g} s, {ref['contact_steps']} contact steps; impulse {ref['impulse_Ns']:.6g} N s (2 m v0 = "
          f"{a['impulse_Ns']:.6g}), peak force {ref['peak_force_N']:.6g} N (mass-spring v0 sqrt(m kn / (1 + lambda)) = "
          f"{a['peak_force_N']:.6g}), rebound {ref['rebound_speed_m_s']:.6g} m/s, peak tip deflection "
          f"{ref['peak_tip_deflection_um']:.4g} um.", "",
          "Fitted orders (n_sub >= 4 with at least 8 coupling steps per contact): "
          + ", ".join(f"{k} {v:.2f}" for k, v in orders.items()), "",
          _md_table(rows, ["scheme", "n_sub", "coupling_steps_per_contact", "impulse_error", "peak_force_error",
                           "peak_tip_error", "iterations", "wall_s"])]
    return "\n".join(md), orders


def stability_report(rows) -> str:
    feet = sorted({r["foot_young_Pa"] for r in rows}, reverse=True)
    n_subs = sorted({r["n_sub"] for r in rows})
    head = "| foot E [Pa] | lambda | " + " | ".join(f"n_sub {n}" for n in n_subs) + " |"
    out = ["## The explicit scheme's stability in a sustained contact", "",
           "A sphere pushed onto a tip (body force 1000 m/s2, Cundall damping 0.2); stable = no divergence detected, "
           "the wall force at the load within 1 % and the step-to-step change decaying.", "", head,
           "|" + "---|" * (len(n_subs) + 2)]
    for f in feet:
        sel = {r["n_sub"]: r for r in rows if r["foot_young_Pa"] == f}
        g = next(iter(sel.values()))["loop_gain"]
        out.append(f"| {f:g} | {g:.3g} | " + " | ".join(
            ("stable" if sel[n]["stable"] else "unstable") + f" ({sel[n]['coupling_step_over_half_period']:.2g})"
            for n in n_subs) + " |")
    out += ["", "(in brackets: the coupling step over the contact's half period)"]
    return "\n".join(out)


def plot_static(rows, path: Path):
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 3, figsize=(14, 4.2))
    for s, mk in (("explicit", "o-"), ("implicit", "s-")):
        sel = [r for r in rows if r["study"] == "n_sub" and r["scheme"] == s]
        ax[0].loglog([r["n_sub"] for r in sel], [r["ramp_error"] for r in sel], mk, label=f"{s}, end of ramp")
        ax[0].loglog([r["n_sub"] for r in sel], [max(r["hold_error"], 1e-16) for r in sel], mk, alpha=0.4,
                     label=f"{s}, after hold")
    ax[0].set(xlabel="n_sub", ylabel="max |u - u_monolithic| / max |u_monolithic|", title="(a) error against n_sub")
    ax[0].legend(fontsize=7)
    rel = sorted([r for r in rows if r["scheme"] == "explicit" and r["study"] in ("relaxation", "n_sub")
                  and r["n_sub"] == next(x["n_sub"] for x in rows if x["study"] == "relaxation")],
                 key=lambda r: r["relaxation"])
    ax[1].loglog([r["relaxation"] for r in rel], [r["ramp_error"] for r in rel], "o-")
    ax[1].set(xlabel="relaxation (explicit)", ylabel="ramp error", title="relaxation")
    tol = sorted([r for r in rows if r["scheme"] == "implicit" and (r["study"] == "tolerance" or
                  (r["study"] == "n_sub" and r["n_sub"] == rel[0]["n_sub"]))], key=lambda r: r["tolerance"])
    ax[2].loglog([r["tolerance"] for r in tol], [max(r["hold_error"], 1e-16) for r in tol], "s-", label="after hold")
    ax[2].loglog([r["tolerance"] for r in tol], [r["ramp_error"] for r in tol], "s--", label="end of ramp")
    ax[2].set(xlabel="coupling.tolerance (implicit)", ylabel="error", title="tolerance")
    ax[2].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_impact(rows, ref, path: Path):
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 3, figsize=(14, 4.2))
    for s, mk in (("explicit", "o-"), ("implicit", "s-")):
        sel = [r for r in rows if r["scheme"] == s]
        for m, ls in (("impulse_error", "-"), ("peak_force_error", "--"), ("peak_tip_error", ":")):
            ax[0].loglog([r["n_sub"] for r in sel], [max(r[m], 1e-16) for r in sel], marker=mk[0], ls=ls,
                         label=f"{s}: {m.replace('_error', '')}")
    ax[0].set(xlabel="n_sub", ylabel="relative error against monolithic", title="(b) error against n_sub")
    ax[0].legend(fontsize=6)
    t = ref["time_s"] * 1e3
    ax[1].plot(t, ref["force_N"], "k-", lw=2, label="monolithic")
    ax[2].plot(t, ref["tip_um"], "k-", lw=2, label="monolithic")
    for r in rows:
        if r["n_sub"] in (4, 16, 64):
            ax[1].plot(t[: len(r["_force_N"])], r["_force_N"], lw=0.8, label=f"{r['scheme']} n_sub={r['n_sub']}")
            tc = t[np.minimum(np.arange(1, len(r["_tip_um"]) + 1) * r["n_sub"] - 1, len(t) - 1)]
            ax[2].step(tc, r["_tip_um"], where="post", lw=0.8, label=f"{r['scheme']} n_sub={r['n_sub']}")
    ax[1].set(xlabel="time [ms]", ylabel="wall normal force [N]", title="force")
    ax[2].set(xlabel="time [ms]", ylabel="stud 0 tip deflection [um]", title="tip (per coupling step)")
    ax[1].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_stability(rows, path: Path):
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 4.2))
    for stable, mk, lab in ((True, "o", "stable"), (False, "x", "unstable")):
        sel = [r for r in rows if r["stable"] == stable]
        ax.scatter([r["n_sub"] for r in sel], [r["loop_gain"] for r in sel], marker=mk, s=50, label=lab)
    ax.axhline(2.0, color="k", ls="--", lw=0.8, label="frozen-bed limit omega lambda = 2")
    ax.set(xscale="log", xlabel="n_sub", ylabel="loop gain lambda = rho(C dF/du)",
           title="explicit scheme, sustained contact")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    import argparse
    p = argparse.ArgumentParser(description="the coupling's deterministic benchmarks (docs/validation/coupling-convergence.md)")
    p.add_argument("--out", default=str(ROOT / "validation" / "results"), help="folder of the tables and plots")
    p.add_argument("--only", default="static,impact,stability,bed", help="comma-separated: static, impact, stability, bed")
    p.add_argument("--quick", action="store_true", help="fewer and shorter runs (a minute or two)")
    a = p.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    only = set(a.only.split(","))
    t0 = time.perf_counter()
    say = lambda m: print(f"[{time.perf_counter() - t0:6.0f} s] {m}", flush=True)  # noqa: E731
    tag = "_quick" if a.quick else ""

    def report(name, md):
        """Each study its own table, plot and report, so that one can be rerun alone."""
        path = out / f"coupling_{name}{tag}.md"
        cmd = f"python validation/coupling_benchmarks.py{' --quick' if a.quick else ''} --only {name}"
        path.write_text(f"# Coupling benchmark: {name}\n\n`{cmd}`\n\n{md}\n")
        say(f"wrote {path}")

    if "static" in only:
        kw = dict(n_subs=(20, 40, 80), relaxations=(1.0, 0.5), tolerances=(1e-4, 1e-8), ramp_steps=1600,
                  hold_steps=1600, stability_relaxations=(1.0, 0.66), stability_n_subs=(2, 3)) if a.quick else {}
        rows = static_runs(progress=say, **kw)
        write_csv(out / f"coupling_static{tag}.csv", rows)
        plot_static(rows, out / f"coupling_static{tag}.png")
        report("static", static_report(rows)[0])
    if "impact" in only:
        kw = dict(n_subs=(1, 4, 16), dt_fraction=0.02) if a.quick else {}
        rows, ref = impact_runs(progress=say, **kw)
        write_csv(out / f"coupling_impact{tag}.csv", rows)
        plot_impact(rows, ref, out / f"coupling_impact{tag}.png")
        report("impact", impact_report(rows, ref)[0])
    if "stability" in only:
        kw = dict(feet_young_Pa=(1.5e4, 5e3), n_subs=(4, 64)) if a.quick else {}
        rows = stability_runs(progress=say, **kw)
        write_csv(out / f"coupling_stability{tag}.csv", rows)
        plot_stability(rows, out / f"coupling_stability{tag}.png")
        report("stability", stability_report(rows))
    if "bed" in only:
        b = bed_loop_gain(progress=say)
        report("bed", "The loop gain of `cases/coupled-rotation` at the end of its lowering (grains frozen):\n\n"
               + _md_table([b], list(b)))
    return 0
