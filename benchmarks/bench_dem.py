"""DEM speed benchmark: particle-steps per second and time per step by phase.

    python benchmarks/bench_dem.py                 # both scenes, all cores
    python benchmarks/bench_dem.py --scene thesis --threads 1
    python benchmarks/bench_dem.py --scene large --spheres 100000

(a) ``thesis``: r = 4 mm spheres filling the 212.3 mm box to 25 mm (radius-growth packing,
    settled), the three round studs lowered into it at 20 mm/s, then timed while lowering at
    the thesis's 0.444 mm/s.
(b) ``large``: about 100,000 smaller spheres (r = 1 mm) dropped from a jittered lattice
    into the same box, settled ``--settle-steps`` (3,000) and then on until the rms sphere
    speed is below ``--settle-vrms`` (default 0.9 mm/s: a bed at rest, as the cases settle
    theirs; about 25,000 steps, some minutes), then timed.  ``--settle-vrms 0`` times the
    bed after the first 3,000 steps, while some spheres still fall at 0.3 m/s (the fastest
    sphere sets the list rebuild rate of all: the rebuilds are then a third of the time).
    ``--bed FILE`` keeps the settled bed: loaded when FILE exists, else built and saved there.
    ``--tile K`` runs K x K copies of it side by side in a box K times as wide (``--spheres
    111112 --tile 3``: a settled bed of a million spheres).

``--vs-lammps`` runs the (b) bed side by side with LAMMPS (``benchmarks/lammps_peer.py``:
the same positions, velocities, Yade stiffnesses, friction, Cundall damping, time step and
skin), alternated studsim / LAMMPS for ``--rounds`` rounds at 1 thread (LAMMPS serial) and
2 threads (LAMMPS OPENMP and 2 MPI ranks), and prints both and the ratio to LAMMPS's best
at the same core count.  ``--competitor N`` keeps N CPU-bound processes running beside
every timed run (a busy machine), the way a sweep's other runs or a CI neighbour load it.

Particle-steps per second = spheres x steps / wall seconds, after compilation, list
rebuilds included (also reported apart: their count, time each, and the time per step
without them).  The phase split calls each compiled phase from Python in step order for
20 steps after a rebuild (a few microseconds of call overhead per phase); timing a phase
by repeating it alone would be wrong (the sphere phase would apply the same forces again
and again, and blow the bed apart).
"""
from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np


def _scene_arrays(s):
    from dem import engine
    from dem.fibres import fibre_step
    v = s.engine_views()
    disp2 = np.zeros(s.n_spheres)
    nw = max(1, len(s.wall_names))
    rec = engine.StepRecords(np.zeros((1, nw, 3)), np.zeros((1, nw, 3)), np.zeros((1, 2), np.int64),
                             np.zeros_like(v.walls.xv))
    ncontact = [0]
    rolling, _ = engine.law_flags(v.mprop)
    general = engine.pair_law(v.mprop)
    fb = v.fibres  # without tufts: the empty fibre slots
    has_fib = s.fibres is not None

    def pairs():
        ncontact[0] = engine.phase_pairs(v.ctl.dt, v.spheres, v.mprop, general, v.pairs, v.walls)

    def fibres():
        # the tufts' sub-steps as dem.engine.advance calls them (its _fibre_substeps), the lists'
        # budgets at 0.9 of the skin (mostly valid, as within a real step)
        sp, w, budget = v.spheres, v.walls, 0.9 * v.ctl.skin
        (fs_seg, fs_sph, fs_fs, fs_mr, fs_n, fs_on, fs_valid, fs_f, fs_t, fs_tuft_start, _, _, fx_build, fs_extra,
         fs_extra_ids) = fb.slots
        fibre_step(v.ctl.dt, int(fb.par[2]), v.ctl.gravity * fb.par[5], fb.par[3], fb.arrays, int(fb.par[0]),
                   fb.par[1], sp.pos, sp.vel, sp.angvel, sp.radius, sp.mass, sp.mat, v.mprop, fs_seg, fs_sph, fs_fs,
                   fs_mr, fs_n, fs_on, fs_valid, fs_f, fs_t, fs_tuft_start, fs_extra, fs_extra_ids, w.xv, w.vv,
                   w.tris, w.twall, w.mat, w.w, fb.wall, fb.tufts, fx_build, budget, budget)

    dmax2 = [0.0]

    def spheres():
        dmax2[0] = engine.phase_spheres(v.ctl, v.spheres, v.mprop, v.walls, v.pairs, v.slots, rolling, True, disp2,
                                        fb.slots, has_fib)

    def walls():
        engine.phase_walls(0, v.walls, v.slots, rec, False)

    def check():
        engine.lists_stale(dmax2[0], disp2, v.walls.xv, v.walls.xv_build, v.walls.vv, v.ctl.dt, v.ctl.skin)

    return {"contacts + wall vertices": pairs, **({"fibre sub-steps": fibres} if has_fib else {}),
            "wall contacts + integration": spheres, "wall totals": walls, "list check": check}


def measure(s, steps: int) -> dict:
    """Time ``steps`` steps of the scene as a case runs them (``Scene.run``), with the time in
    list rebuilds counted apart; then split one step into its compiled phases, called in
    step order (pairs, spheres, walls, list check) for 20 steps after a rebuild."""
    s.run(50)  # compile / warm
    r0, tr0 = s.n_rebuilds, s.rebuild_time_s
    t = time.perf_counter()
    s.run(steps)
    wall = time.perf_counter() - t
    rebuilds = s.n_rebuilds - r0
    t_reb = [s.rebuild_time_s - tr0]
    s.rebuild_lists()
    phases = _scene_arrays(s)
    for fn in phases.values():  # load each specialisation (from Numba's cache) before timing
        fn()
    acc = dict.fromkeys(phases, 0.0)
    reps = 20
    for _ in range(reps):
        for name, fn in phases.items():
            t = time.perf_counter()
            fn()
            acc[name] += time.perf_counter() - t
    ph = {name: v / reps * 1e3 for name, v in acc.items()}
    ph["list rebuilds (amortised)"] = t_reb[0] / steps * 1e3
    pc, wc = s.n_contacts()
    return {"spheres": s.n_spheres, "steps": steps, "wall_s": wall, "ms_per_step": wall / steps * 1e3,
            "particle_steps_per_s": s.n_spheres * steps / wall, "rebuilds": rebuilds,
            "ms_per_rebuild": t_reb[0] / max(rebuilds, 1) * 1e3,
            "stepping_ms_per_step": (wall - t_reb[0]) / steps * 1e3,
            "sphere_contacts": pc, "wall_contacts": wc, "phase_ms": ph}


def thesis_scene(seed=1, skin=0.3):
    from dem.materials import RUBBER, STEEL
    from dem.packing import bed_top, grow_pack, settle
    from dem.scene import Scene
    from geometry.builders import BOX_INSIDE_M, BracketSpec, box_surface, bracket_surface
    L = BOX_INSIDE_M
    pts, _ = grow_pack((-L / 2, -L / 2, 0), (L / 2, L / 2, 0.025), 4e-3, 0.50, seed, RUBBER)
    s = Scene(damping=0.2, skin_fraction=skin)
    mr, ms = s.add_material(RUBBER), s.add_material(STEEL)
    s.add_wall(box_surface(), ms, name="box")
    s.add_spheres(pts, 4e-3, mr)
    s.set_time_step(0.2 * s.rayleigh_time_step())
    settle(s, 1e-9, 8000, min_steps=1000)
    top = bed_top(s.pos, s.radius, (-L / 2, -L / 2), (L / 2, L / 2))
    w = s.add_wall(bracket_surface(BracketSpec("round", facets=32)), ms, name="studs")
    s.move_wall(w, (0, 0, top))
    s.set_wall_motion(w, (0, 0, -0.02))
    s.run(int(0.010 / 0.02 / s.dt))  # 10 mm in quickly
    s.set_wall_motion(w, (0, 0, -0.444e-3))
    return s


def large_scene(n_target=100_000, r=1e-3, seed=2, skin=0.3, settle_steps=3000, settle_vrms_m_s=None,
                max_settle_steps=60_000):
    """The (b) bed.  ``settle_vrms_m_s``: settle (after ``settle_steps``) until the root-mean-square
    sphere speed is below this [m/s], at most ``max_settle_steps`` in all; the cases' criterion
    (``solver.settle_ke_per_sphere_J`` = 1e-9 J on the 4 mm spheres of 9615.2 kg/m3) is about 0.9 mm/s."""
    from dem.materials import RUBBER, STEEL
    from dem.scene import Scene
    from geometry.builders import BOX_INSIDE_M, box_surface
    L = BOX_INSIDE_M
    a = 2.2 * r
    nx = int((L - 2 * r) // a)
    nz = math.ceil(n_target / nx**2)
    g = (np.arange(nx) - (nx - 1) / 2) * a
    X, Y, Z = np.meshgrid(g, g, r * 1.1 + np.arange(nz) * a, indexing="ij")
    pts = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])[:n_target]
    pts += np.random.default_rng(seed).uniform(-0.05 * r, 0.05 * r, pts.shape)
    s = Scene(damping=0.2, skin_fraction=skin)
    mr, ms = s.add_material(RUBBER), s.add_material(STEEL)
    s.add_wall(box_surface(), ms, name="box")
    s.add_spheres(pts, r, mr)
    s.set_time_step(0.2 * s.rayleigh_time_step())
    s.run(settle_steps)
    s.settle_steps = settle_steps
    if settle_vrms_m_s:
        from dem.packing import settle
        m = float(s.mass.mean())
        s.settle_steps += settle(s, 0.5 * m * settle_vrms_m_s**2, max(0, max_settle_steps - settle_steps), chunk=1000)
    return s


def large_bed(path, n_target=100_000, skin=0.3, settle_steps=3000, settle_vrms_m_s=0.0009, order="as-built",
              tile=1):
    """:func:`large_scene`, or its state loaded from ``path`` (.npz: positions, radii, velocities,
    time step, settling steps), which it is saved to when the file does not exist yet.

    ``tile`` K > 1: K x K copies of the bed side by side in a box K times as wide: a bed of K^2
    times the spheres at the copy's depth (so its pressure) in seconds, where settling one would
    take hours.  No sphere overlaps across a seam (each copy's spheres stood at least r off the
    side wall that was there); the grains that leaned on that wall now lean on the next copy's,
    and the bed is at rest but for that small slump."""
    import os
    if path is None or not os.path.exists(path):
        s = large_scene(n_target, skin=skin, settle_steps=settle_steps, settle_vrms_m_s=settle_vrms_m_s or None)
        d = dict(pos=s.pos, radius=s.radius, vel=s.vel, angvel=s.angvel, dt=s.dt, settle_steps=s.settle_steps)
        if path is not None:
            np.savez(path, **d)
        if tile == 1:
            return s
    else:
        d = dict(np.load(path))
    from dem.materials import RUBBER, STEEL
    from dem.packing import spatial_order
    from dem.scene import Scene
    from geometry.builders import BOX_INSIDE_M, box_surface
    if tile > 1:
        shifts = [((kx - (tile - 1) / 2) * BOX_INSIDE_M, (ky - (tile - 1) / 2) * BOX_INSIDE_M, 0.0)
                  for kx in range(tile) for ky in range(tile)]
        d["pos"] = np.concatenate([d["pos"] + np.array(o) for o in shifts])
        for k in ("radius", "vel", "angvel"):
            d[k] = np.concatenate([d[k]] * len(shifts))
    # the spheres' numbering: as the bed was built (here a lattice, ordered in space), shuffled
    # (as a random insertion numbers them), or in Morton order of their cells
    n = len(d["pos"])
    o = {"as-built": np.arange(n), "shuffled": np.random.default_rng(0).permutation(n),
         "morton": spatial_order(d["pos"], 2.0 * float(d["radius"].max()))}[order]
    s = Scene(damping=0.2, skin_fraction=skin)
    mr, ms = s.add_material(RUBBER), s.add_material(STEEL)
    s.add_wall(box_surface(tile * BOX_INSIDE_M), ms, name="box")
    s.add_spheres(d["pos"][o], d["radius"][o], mr)
    s.vel[:] = d["vel"][o]
    s.angvel[:] = d["angvel"][o]
    s.set_time_step(float(d["dt"]))
    s.run(200)  # the contacts' shear history builds up again
    s.settle_steps = int(d["settle_steps"]) + 200
    return s


class competitors:
    """``with competitors(n):`` n CPU-bound processes (a Python busy loop each) run until the
    block ends: the busy machine of a sweep's other runs."""

    def __init__(self, n: int):
        self.n = int(n)
        self.procs = []

    def __enter__(self):
        import subprocess
        import sys
        self.procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(self.n)]
        if self.procs:
            time.sleep(0.2)  # scheduled before the timing starts
        return self

    def __exit__(self, *exc):
        for p in self.procs:
            p.kill()
        for p in self.procs:
            p.wait()
        return False


def vs_lammps(a) -> dict:
    """The side-by-side runs: for each round, for 1 and 2 threads, studsim then LAMMPS."""
    import tempfile
    from pathlib import Path

    import numba
    import lammps_peer
    if lammps_peer.find_lmp() is None:
        raise SystemExit("--vs-lammps: no LAMMPS here (pip install lammps mpich, or apt-get install lammps)")
    steps = a.steps or 300
    folder = Path(a.lammps_dir or tempfile.mkdtemp(prefix="studsim_lammps_"))
    from geometry.builders import BOX_INSIDE_M
    inp = lammps_peer.write_inputs(large_bed(a.bed, a.spheres, a.skin, a.settle_steps, a.settle_vrms, tile=a.tile),
                                   folder, steps, box_half_m=a.tile * BOX_INSIDE_M / 2)
    print(f"LAMMPS input: {inp}", flush=True)
    threads = [a.threads] if a.threads else [1, 2]
    runs = []
    for rnd in range(a.rounds):
        for nt in threads:
            numba.set_num_threads(nt)
            sc = large_bed(a.bed, a.spheres, a.skin, a.settle_steps, a.settle_vrms, tile=a.tile)
            with competitors(a.competitor):
                d = measure(sc, steps)
            runs.append({"round": rnd, "engine": "studsim", "threads": nt,
                         "particle_steps_per_s": d["particle_steps_per_s"], "ms_per_step": d["ms_per_step"],
                         "rebuilds": d["rebuilds"], "phase_ms": d["phase_ms"]})
            print(f"  round {rnd + 1} studsim {nt} thread(s): {d['particle_steps_per_s'] / 1e6:.2f} M", flush=True)
            for mode in (["serial"] if nt == 1 else ["omp", "mpi"]):
                with competitors(a.competitor):
                    r = lammps_peer.run(inp, mode, nt)
                runs.append({"round": rnd, "engine": f"lammps-{mode}", **r})
                print(f"  round {rnd + 1} LAMMPS {mode} {nt}: {r['particle_steps_per_s'] / 1e6:.2f} M "
                      f"({r['list_builds']} list builds)", flush=True)
    summary = {}
    for nt in threads:
        ours = [r["particle_steps_per_s"] for r in runs if r["engine"] == "studsim" and r["threads"] == nt]
        peers = {}
        for r in runs:
            if r["engine"] != "studsim" and r["threads"] == nt:
                peers.setdefault(r["engine"], []).append(r["particle_steps_per_s"])
        best = max(peers, key=lambda k: float(np.median(peers[k])))
        summary[nt] = {"studsim_M": [x / 1e6 for x in ours],
                       "peers_M": {k: [x / 1e6 for x in v] for k, v in peers.items()},
                       "best_peer": best, "ratio_of_medians": float(np.median(ours) / np.median(peers[best]))}
        print(f"{nt} thread(s): studsim min / median {min(ours) / 1e6:.2f} / {np.median(ours) / 1e6:.2f} M; "
              + "; ".join(f"{k} {min(v) / 1e6:.2f} / {np.median(v) / 1e6:.2f} M" for k, v in peers.items())
              + f"; studsim / {best} (medians) = {summary[nt]['ratio_of_medians']:.2f}")
    import resource
    # the process's peak: the bed loaded (twice at once while a scene is replaced) and LAMMPS's input written
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(f"studsim's process peaked at {peak_mb:.0f} MB ({peak_mb * 2**20 / sc.n_spheres:.0f} bytes a sphere); "
          + "; ".join(f"LAMMPS {r['mode']} {r['threads']}: {r['memory_MB_per_rank']} MB a rank"
                      for r in runs if r["engine"] != "studsim" and r["round"] == 0), flush=True)
    return {"steps": steps, "competitors": a.competitor, "runs": runs, "summary": summary,
            "studsim_peak_rss_MB": peak_mb, "spheres": sc.n_spheres}


def main(argv=None):
    import numba
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", choices=["thesis", "large", "both", "case"], default="both",
                    help="case: a case's run from a checkpoint taken --warm-steps into its motion (--case, --state)")
    ap.add_argument("--case", default="infill-rotation-fine",
                    help="--scene case: the case (a folder of cases/ or a case path; with grass, its fibre sub-steps are a phase)")
    ap.add_argument("--state", help="--scene case: the checkpoint to time from, made when missing (default: "
                                    "<tmp>/studsim_bench_<case>_<warm-steps>.npz)")
    ap.add_argument("--warm-steps", type=int, default=130_000,
                    help="--scene case: steps into the motion (the fine preset's rotation begins after 99,569)")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--spheres", type=int, default=100_000)
    ap.add_argument("--skin", type=float, default=0.3, help="Verlet skin as a fraction of the smallest radius")
    ap.add_argument("--settle-steps", type=int, default=3000, help="settling steps of the large bed before timing")
    ap.add_argument("--settle-vrms", type=float, default=0.0009,
                    help="then settle the large bed until its rms sphere speed is below this [m/s] (0: do not) "
                         "(the cases' criterion, 1e-9 J per 4 mm sphere of 9615.2 kg/m3, is about 0.0009)")
    ap.add_argument("--bed", help="the settled (b) bed: loaded from this .npz file when it exists, else built and saved")
    ap.add_argument("--json", help="also write the figures to this file")
    ap.add_argument("--bed-order", choices=["as-built", "shuffled", "morton"], default="as-built",
                    help="number the loaded (b) bed's spheres as built (a lattice: ordered in space), at random, "
                         "or in Morton order of their cells (memory locality)")
    ap.add_argument("--tile", type=int, default=1,
                    help="the (b) bed as K x K copies side by side in a box K times as wide (--tile 3 of a "
                         "111,112-sphere bed: a settled bed of a million)")
    ap.add_argument("--vs-lammps", action="store_true", help="the (b) bed side by side with LAMMPS (see above)")
    ap.add_argument("--rounds", type=int, default=2, help="--vs-lammps: alternated rounds")
    ap.add_argument("--lammps-dir", help="--vs-lammps: write LAMMPS's inputs here (default: a temporary folder)")
    ap.add_argument("--competitor", type=int, default=0,
                    help="CPU-bound processes to run beside every timed run (a busy machine)")
    a = ap.parse_args(argv)
    if a.threads:
        numba.set_num_threads(a.threads)
    if a.vs_lammps:
        out = vs_lammps(a)
        out["threading_layer"] = numba.threading_layer()
        if a.json:
            with open(a.json, "w") as f:
                json.dump(out, f, indent=2)
        return out
    out = {"threads": numba.get_num_threads(), "competitors": a.competitor}
    if a.scene == "case":
        import tempfile
        from pathlib import Path

        from case_state import load_scene, make_state
        state = Path(a.state) if a.state else \
            Path(tempfile.gettempdir()) / f"studsim_bench_{Path(a.case).name}_{a.warm_steps}.npz"
        if not state.is_file():
            make_state(a.case, ["record.field_interval_s=0", f"solver.threads={numba.get_num_threads()}"],
                       a.warm_steps, state)
        sc = load_scene(state)
        numba.set_num_threads(out["threads"])
        with competitors(a.competitor):
            out["case"] = measure(sc, a.steps or 2000)
        out["case"].update(case=a.case, state=str(state), from_step=int(sc.step_count))
    if a.scene in ("thesis", "both"):
        sc = thesis_scene(skin=a.skin)
        with competitors(a.competitor):
            out["thesis"] = measure(sc, a.steps or 4000)
    if a.scene in ("large", "both"):
        import resource
        rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
        sc = large_bed(a.bed, a.spheres, a.skin, a.settle_steps, a.settle_vrms, order=a.bed_order, tile=a.tile)
        v = np.sqrt((sc.vel ** 2).sum(1))
        with competitors(a.competitor):
            out["large"] = measure(sc, a.steps or 300)
        # the growth of the peak resident memory over building (or loading) and stepping the
        # bed, per sphere: an upper bound on what a sphere costs (transients included)
        out["large"]["peak_rss_bytes_per_sphere"] = \
            (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) * 1024.0 / sc.n_spheres
        out["large"].update(settle_steps=sc.settle_steps, vrms_m_s_at_start=float(np.sqrt((v ** 2).mean())),
                            vmax_m_s_at_start=float(v.max()))
    for k in ("thesis", "large", "case"):
        if k in out:
            d = out[k]
            print(f"[{k if k != 'case' else d['case'] + ' from step ' + str(d['from_step'])}] {d['spheres']} spheres, {d['steps']} steps on {out['threads']} threads "
                  f"({numba.threading_layer()}; {a.competitor} competing processes): "
                  f"{d['particle_steps_per_s'] / 1e6:.2f} M particle-steps/s, {d['ms_per_step']:.3f} ms/step, "
                  f"{d['rebuilds']} rebuilds ({d['ms_per_rebuild']:.1f} ms each; {d['stepping_ms_per_step']:.3f} "
                  f"ms/step without them), {d['sphere_contacts']} sphere and {d['wall_contacts']} wall contacts"
                  + (f"; settled {d['settle_steps']} steps, rms / max speed {d['vrms_m_s_at_start'] * 1e3:.2f} / "
                     f"{d['vmax_m_s_at_start'] * 1e3:.1f} mm/s" if "settle_steps" in d else "")
                  + (f"; peak memory {d['peak_rss_bytes_per_sphere']:.0f} bytes a sphere"
                     if "peak_rss_bytes_per_sphere" in d else ""))
            for name, ms in d["phase_ms"].items():
                print(f"      {name:32s} {ms:8.3f} ms")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=2)
    return out


if __name__ == "__main__":
    main()
    from dem.jit import end_process
    end_process(0)  # no wait on the threading layer's shutdown (dem.jit.end_process)
