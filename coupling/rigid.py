"""Rigid-stud case runs: the thesis's protocol (section 3.3, Appendices H and I).

Bed: spheres packed in the box from 0 to ``bed.fill_height_m`` (radius growth), settled under
gravity; studs: the reference bracket with its tips at the settled bed top, lowered
``protocol.lower_depth_m`` at ``protocol.lower_speed_m_s``, then rotated about the ring axis
(torque recorded) or pushed along +x (two-stud) / +y (three-stud) (force recorded).

Orchestration only: the physics is in :mod:`dem`, the formulas of the post-processing in
:mod:`coupling.postprocess`.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dem.materials import FrictMat
from dem.packing import bed_top, cut_pack, grow_pack, load_packing, settle
from dem.scene import Scene, TimeStepError
from geometry.builders import BracketSpec, box_surface, bracket_surface

from . import __version__
from . import postprocess as pp
from .config import to_toml
from .errors import UserError
from .outputs import (atomic_savez, atomic_write_json, atomic_write_text, git_commit, prepare_staging,
                      publish, write_csv)

PUSH_DIRECTIONS = {"two-stud": np.array([1.0, 0.0, 0.0]), "three-stud": np.array([0.0, 1.0, 0.0])}


def material(cfg, name) -> FrictMat:
    m = cfg["materials"][name]
    return FrictMat(m["young_Pa"], m["poisson"], m["density_kg_m3"], m["friction_deg"],
                    m["restitution"], m["rolling_friction"], name=name)


@dataclass
class Phase:
    """One driven phase: ``name``, steps, dt [s], wall velocity [m/s] and angular velocity [rad/s]."""

    name: str
    steps: int
    dt: float
    velocity: np.ndarray
    omega: np.ndarray
    dt_limit: str = ""


@dataclass
class RunState:
    """What a checkpoint holds besides the scene."""

    phase_index: int = 0
    phase_done: int = 0
    records: dict = field(default_factory=dict)  # phase name -> list of (F (n,3), T (n,3))
    bed_top_m: float = 0.0          # where the tips start [m]
    settle_steps: int = 0
    wall_s_before: float = 0.0
    packing_fraction: float = 0.0
    bed_level_m: float = 0.0        # the levelled bed top (dem.packing.bed_top) [m]


def _dt_for(scene: Scene, cfg, wall_speed_m_s: float):
    """dt = min(factor x Rayleigh, wall-travel limit); refuses above the critical step."""
    s = cfg["solver"]
    if scene.n_spheres:
        dt_r = s["time_step_factor"] * scene.rayleigh_time_step()
        rmin = float(scene.radius.min())
    else:  # bare fibres: the step the infill would have (same sub-cycling as a grass+infill run)
        from dem.materials import rayleigh_time_step
        m = cfg["materials"]["infill"]
        rmin = cfg["bed"]["radius_m"]
        dt_r = s["time_step_factor"] * rayleigh_time_step(np.array([rmin]), np.array([m["density_kg_m3"]]),
                                                           np.array([m["young_Pa"]]), np.array([m["poisson"]]))
    reason = f"{s['time_step_factor']} x Rayleigh time step"
    dt = dt_r
    if wall_speed_m_s > 0:
        dt_w = s["wall_travel_fraction"] * rmin / wall_speed_m_s
        if dt_w < dt:
            dt = dt_w
            reason = (f"wall travel: {wall_speed_m_s:.4g} m/s may move {s['wall_travel_fraction']} "
                      f"of the smallest radius per step")
    crit, who = scene.critical_time_step()
    if dt > crit:
        raise UserError(f"solver.time_step_factor = {s['time_step_factor']}: dt {dt:.4g} s is above the "
                        f"critical step {crit:.4g} s of {who}; largest safe dt is {crit:.4g} s")
    return dt, reason


def base_scene(cfg) -> Scene:
    """The scene before the bed: materials (infill 0, steel 1, fibre 2 with grass), the box,
    the grass (``grass.mode`` rigid or flexible), the domain."""
    b, s = cfg["bed"], cfg["solver"]
    scene = Scene(damping=s["damping"], skin_fraction=s["skin_fraction"])
    scene.add_material(material(cfg, "infill"))
    ms = scene.add_material(material(cfg, "steel"))
    scene.add_wall(box_surface(b["box_inside_m"], b["box_wall_height_m"]), ms, name="box")
    g = cfg["grass"]
    if g["mode"] != "none":
        from dem.fibres import FibreSet, FibreSpec, lean_directions, tuft_layout
        mf = scene.add_material(material(cfg, "fibre"))
        fm = cfg["materials"]["fibre"]
        spec = FibreSpec(young_Pa=fm["young_Pa"], density_kg_m3=fm["density_kg_m3"], radius_m=g["radius_m"],
                         poisson_continuum=g["poisson_continuum"], height_m=g["height_m"], segments=int(g["segments"]))
        if spec.segments < 1 or (g["mode"] == "flexible" and spec.segments < 2):
            raise UserError(f"grass.segments = {g['segments']}: a flexible tuft needs at least 2 segments")
        roots = tuft_layout(b["box_inside_m"], g["spacing_x_m"], g["spacing_y_m"])
        # flexible tufts lean (they must be able to buckle); frozen ones stand plumb as App. J's
        dirs = lean_directions(len(roots), g["lean_deg"] if g["mode"] == "flexible" else 0.0, s["seed"])
        scene.add_fibres(FibreSet(roots, spec, mf, direction=dirs, rigid=g["mode"] == "rigid", damping=g["damping"],
                                  mass_scaling=g["mass_scaling"]), max_substeps=int(g["max_substeps"]))
    scene.domain = domain_of(cfg)
    return scene


def build_bed(cfg, progress=None):
    """Packed and settled bed: (scene, bed top [m], settle steps, packing fraction).

    With grass the infill is packed above the tufts (from ``grass.height_m`` +
    ``grass.infill_gap_m``, ``bed.fill_height_m`` thick) and settles into them, as App. J."""
    b, s, g = cfg["bed"], cfg["solver"], cfg["grass"]
    L = b["box_inside_m"]
    scene = base_scene(cfg)
    z0 = g["height_m"] + g["infill_gap_m"] if g["mode"] != "none" else 0.0
    if g["mode"] != "none" and not g["infill"]:  # bare fibres: the tuft tops are the "bed"
        dt, _ = _dt_for(scene, cfg, 0.0)
        scene.set_time_step(dt)
        return scene, g["height_m"], 0, 0.0
    if b["packing"] == "file":
        pts, radii = load_packing(b["packing_file"])
        frac = float(np.sum(4.0 / 3.0 * math.pi * radii**3)) / (L * L * b["fill_height_m"])
    else:
        pack = cut_pack if b["packing"] == "cut" else grow_pack
        pts, frac = pack((-L / 2, -L / 2, z0), (L / 2, L / 2, z0 + b["fill_height_m"]), b["radius_m"],
                         b["packing_fraction"], s["seed"], scene.materials[0])
        radii = b["radius_m"]
    scene.add_spheres(pts, radii, 0)
    dt, _ = _dt_for(scene, cfg, 0.0)
    scene.set_time_step(dt)
    n = settle(scene, s["settle_ke_per_sphere_J"], s["settle_steps_max"], s["settle_steps_min"],
               progress=progress)
    top = bed_top(scene.pos, scene.radius, (-L / 2, -L / 2), (L / 2, L / 2))
    return scene, top, n, frac


def domain_of(cfg):
    """The box interior grown by two radii (top: the wall height plus two radii): a sphere
    thrown out of it is frozen and counted lost (reported in the summary)."""
    b = cfg["bed"]
    m = 2.0 * b["radius_m"]
    h = b["box_inside_m"] / 2 + m
    return (np.array([-h, -h, -m]), np.array([h, h, b["box_wall_height_m"] + m]))


def add_studs(scene: Scene, cfg, tip_z: float) -> int:
    st = cfg["studs"]
    spec = BracketSpec(shape=st["shape"], ring_radius_m=st["ring_radius_m"], turn_deg=st["turn_deg"],
                       include_plate=st["include_plate"], mesh_size_m=st["mesh_size_m"],
                       curvature_points=st["curvature_points"], facets=st["facets"])
    ms = [m.name for m in scene.materials].index("steel")
    w = scene.add_wall(bracket_surface(spec), ms, name="studs", pivot=(0.0, 0.0, 0.0))
    scene.move_wall(w, (0.0, 0.0, tip_z))
    return w


def touches(scene: Scene, wall: int) -> bool:
    """Does any sphere overlap ``wall`` now?  (Candidate search with zero skin.)"""
    from dem import neighbors
    scene._build_walls()
    scene._place_vertices()
    sel = scene.twall == wall
    lo, cell, dims = neighbors.grid_for(scene.pos, scene.radius, 0.0)
    start, tri = neighbors.build_wall_slots(scene.pos, scene.radius, 0.0, scene.xv, scene.tris[sel],
                                            lo, cell, dims, float(scene.radius.max()))
    return len(tri) > 0


def light_contact(scene: Scene, wall: int, z_top: float, tol_m: float = 1e-6) -> float:
    """Move ``wall`` (its tips at ``z_top``, where spheres may overlap it) up to the height at
    which it just touches the highest sphere under it (bisection to ``tol_m``); returns the shift."""
    lo, hi = 0.0, 2.0 * float(scene.radius.max())
    scene.move_wall(wall, (0.0, 0.0, hi))
    if touches(scene, wall):
        scene.move_wall(wall, (0.0, 0.0, -hi))
        return 0.0
    scene.move_wall(wall, (0.0, 0.0, -hi))
    if not touches(scene, wall):
        return 0.0
    at = 0.0
    while hi - lo > tol_m:
        mid = 0.5 * (lo + hi)
        scene.move_wall(wall, (0.0, 0.0, mid - at))
        at = mid
        if touches(scene, wall):
            lo = mid
        else:
            hi = mid
    scene.move_wall(wall, (0.0, 0.0, hi - at))
    return hi


def plan_phases(scene: Scene, cfg, stud_wall: int) -> list[Phase]:
    p = cfg["protocol"]
    lower_v = p["lower_speed_m_s"] * (p["fast_factor"] if p["fast"] else 1.0)
    phases = []
    if p["lower_depth_m"] > 0:
        dt, why = _dt_for(scene, cfg, lower_v)
        n = int(round(p["lower_depth_m"] / lower_v / dt))
        phases.append(Phase("lower", n, dt, np.array([0.0, 0.0, -lower_v]), np.zeros(3), why))
    if p["kind"] == "rotation":
        w = math.radians(p["rotation_rate_deg_s"])
        rmax = float(np.max(np.linalg.norm(scene.wall_vertices(stud_wall)[:, :2], axis=1)))
        dt, why = _dt_for(scene, cfg, w * rmax)
        n = int(round(math.radians(p["rotation_deg"]) / w / dt))
        phases.append(Phase("rotate", n, dt, np.zeros(3), np.array([0.0, 0.0, w]), why))
    else:
        d = PUSH_DIRECTIONS[p["push_direction"]]
        dt, why = _dt_for(scene, cfg, p["push_speed_m_s"])
        n = int(round(p["push_travel_m"] / p["push_speed_m_s"] / dt))
        phases.append(Phase("push", n, dt, d * p["push_speed_m_s"], np.zeros(3), why))
    return phases


# ----------------------------------------------------------------------------- checkpoints
_SCENE_ARRAYS = ("pos", "vel", "angvel", "radius", "mat", "blocked", "wall_R", "wall_t", "wall_p", "wall_v",
                 "wall_w", "u", "du")


def save_checkpoint(path: Path, scene: Scene, state: RunState, cfg_text: str):
    arrs = {f"scene_{k}": getattr(scene, k) for k in _SCENE_ARRAYS}
    arrs["scene_lost"] = scene.lost
    for k in ("i", "j", "start", "c", "mr", "on"):
        arrs[f"pairs_{k}"] = scene._pairs[k]
    for k in ("start", "tri", "fs", "mr", "n", "on"):
        arrs[f"slots_{k}"] = scene._slots[k]
    if scene.fibres is not None:
        arrs["fibre_x"], arrs["fibre_v"] = scene.fibres.x, scene.fibres.v
        arrs["fibre_substeps"] = np.array(scene.fibre_substeps)
        for k in ("seg", "sph", "fs", "mr", "n", "on"):
            arrs[f"fslots_{k}"] = scene._fslots[k]
        for k, a in enumerate(scene._fwall):
            arrs[f"fwall_{k}"] = a
    for name, chunks in state.records.items():
        if chunks:
            arrs[f"rec_{name}_F"] = np.concatenate([c[0] for c in chunks])
            arrs[f"rec_{name}_T"] = np.concatenate([c[1] for c in chunks])
    meta = np.array([scene.time_s, scene.step_count, state.phase_index, state.phase_done, state.bed_top_m,
                     state.settle_steps, state.wall_s_before, state.packing_fraction, scene.dt or 0.0,
                     state.bed_level_m])
    atomic_savez(path, meta=meta, config=np.array(cfg_text), **arrs)


def _save_driver_state(staging: Path, driver, scene: Scene):
    """The driver's state (coupled runs), written before the scene's checkpoint and stamped
    with the scene time, so that a kill between the two writes is detected on resume."""
    st = driver.state()
    if st is None:
        return
    import pickle
    path = staging / "driver_state.pkl"
    tmp = path.with_suffix(".tmp")
    with open(tmp, "wb") as fh:
        pickle.dump({"time_s": scene.time_s, "state": st}, fh, protocol=pickle.HIGHEST_PROTOCOL)
    tmp.replace(path)


def _load_driver_state(staging: Path, driver, scene: Scene):
    path = staging / "driver_state.pkl"
    if driver.state() is None and not path.exists():
        return
    import pickle
    if not path.exists():
        raise UserError(f"{path}: missing (the checkpoint of a coupled run needs it); run again with --force")
    with open(path, "rb") as fh:
        d = pickle.load(fh)
    if abs(d["time_s"] - scene.time_s) > 1e-12:
        raise UserError(f"{path}: written at t = {d['time_s']:.6g} s, the checkpoint at t = {scene.time_s:.6g} s "
                        "(the run was killed between the two writes); run again with --force")
    driver.load_state(d["state"])


def load_checkpoint(path: Path, scene: Scene, cfg_text: str) -> RunState:
    d = np.load(path, allow_pickle=False)
    if str(d["config"]) != cfg_text:
        raise UserError(f"{path}: the checkpoint was written with another configuration; run without --resume")
    for k in _SCENE_ARRAYS:
        setattr(scene, k, np.ascontiguousarray(d[f"scene_{k}"]))
    scene._pairs = {k: d[f"pairs_{k}"].copy() for k in ("i", "j", "start", "mr", "on")}
    if "pairs_c" in d:
        scene._pairs["c"] = d["pairs_c"].copy()
    else:  # written before the pair rows (2026-12-15): shear force and normal; the rest is rewritten
        c = np.zeros((len(scene._pairs["j"]), 8))
        c[:, 0:3], c[:, 3:6] = d["pairs_fs"], d["pairs_n"]
        scene._pairs["c"] = c
    scene._slots = {k: d[f"slots_{k}"].copy() for k in ("start", "tri", "fs", "mr", "n", "on")}
    if scene.fibres is not None:
        scene.fibres.x[:] = d["fibre_x"]
        scene.fibres.v[:] = d["fibre_v"]
        scene.fibre_substeps = int(d["fibre_substeps"])
        scene._fslots = {k: d[f"fslots_{k}"].copy() for k in ("seg", "sph", "fs", "mr", "n", "on")}
        scene._fwall = tuple(d[f"fwall_{k}"].copy() for k in range(9))
    scene._lists_ok = False
    meta = d["meta"]
    scene.time_s, scene.step_count = float(meta[0]), int(meta[1])
    scene.dt = float(meta[8]) or None
    st = RunState(int(meta[2]), int(meta[3]), {}, float(meta[4]), int(meta[5]), float(meta[6]), float(meta[7]),
                  float(meta[9]))
    for k in d.files:
        if k.startswith("rec_") and k.endswith("_F"):
            name = k[4:-2]
            st.records[name] = [(d[k].copy(), d[f"rec_{name}_T"].copy())]
    return st


# ----------------------------------------------------------------------------- the run
class Progress:
    """A tqdm bar over all driven steps, with the phase in its description and an ETA."""

    def __init__(self, total: int, enabled: bool):
        self.bar = None
        if enabled:
            from tqdm import tqdm
            self.bar = tqdm(total=total, unit="step", dynamic_ncols=True, smoothing=0.1)

    def phase(self, name):
        if self.bar:
            self.bar.set_description(name)

    def update(self, n):
        if self.bar:
            self.bar.update(n)

    def close(self):
        if self.bar:
            self.bar.close()


class RigidDriver:
    """How a run makes its stud wall and advances the DEM: the rigid bracket.  The coupled
    runner (``coupling.coupled.CoupledDriver``) replaces these hooks."""

    checkpointable = True

    def add_walls(self, scene: Scene, cfg, tip_z: float) -> int:
        return add_studs(scene, cfg, tip_z)

    def chunk(self, k: int) -> int:
        return k

    def run(self, scene: Scene, wall: int, k: int):
        return scene.run(k)

    def phase_started(self):
        """A phase (a new wall motion) starts."""

    def finish(self, staging: Path, cfg, summary: dict, S: dict):
        """Add outputs and summary keys (called before summary.json is written)."""

    def state(self):
        """The driver's own state for a checkpoint (picklable), or None."""
        return None

    def load_state(self, state):
        """Continue from :meth:`state` (after the scene's checkpoint was loaded)."""


def run_case(cfg: dict, out: Path, case_path: Path | None = None, force=False, resume=False,
             progress=True, stop_after_steps: int | None = None, driver: RigidDriver | None = None) -> dict | None:
    """Run a rigid-stud case into ``out``; returns the summary (None when stopped early by
    ``stop_after_steps``, a test hook that leaves a checkpoint as a kill would)."""
    import numba

    from dem.jit import set_threads
    t_start = time.perf_counter()
    driver = driver or RigidDriver()
    if resume and not driver.checkpointable:
        raise UserError(f"{out}: this kind of run (coupling.scheme = {cfg['coupling']['scheme']!r}) "
                        "cannot resume from a checkpoint; run it again with --force")
    if cfg["solver"]["threads"]:
        set_threads(cfg["solver"]["threads"])
    cfg_text = to_toml(cfg)
    staging = prepare_staging(out, force, resume)
    ckpt = staging / "checkpoint.npz"
    if not resume:
        atomic_write_text(staging / "config.resolved.toml", cfg_text)
    if resume:
        # rebuild the static parts (walls) deterministically, then load the dynamic state
        scene = base_scene(cfg)
        d = np.load(ckpt)
        top = float(d["meta"][4])
        if len(d["scene_radius"]):
            scene.add_spheres(np.zeros((len(d["scene_radius"]), 3)), 1.0, 0)
        w = driver.add_walls(scene, cfg, top)
        scene._build_walls()
        state = load_checkpoint(ckpt, scene, cfg_text)
        _load_driver_state(staging, driver, scene)
        scene.lost = np.asarray(d["scene_lost"], dtype=bool)
        scene._rebuild()  # fresh lists, the saved contact history carried over
    else:
        scene, top, nset, frac = build_bed(cfg)
        level = top
        if cfg["protocol"]["start"] == "height":  # App. J: the studs start at a set height
            top = cfg["protocol"]["start_height_m"]
        w = driver.add_walls(scene, cfg, top)
        if cfg["protocol"]["start"] == "light-contact":
            top += light_contact(scene, w, top)
        if cfg["protocol"]["kind"] != "angle-of-repose" and cfg["protocol"]["lower_depth_m"] >= top:
            raise UserError(f"{case_path}: key 'protocol.lower_depth_m' = {cfg['protocol']['lower_depth_m']}: the tips would end "
                            f"at or below the floor (protocol.start = {cfg['protocol']['start']!r} puts them at "
                            f"{top * 1e3:.2f} mm)")
        state = RunState(bed_top_m=top, settle_steps=nset, packing_fraction=frac, bed_level_m=level)
    phases = plan_phases(scene, cfg, w)
    from .fields import FieldWriter
    fields = FieldWriter(staging / "fields", cfg["record"]["field_interval_s"], cfg["record"]["contact_network"],
                         static_walls=[i for i, n in enumerate(scene.wall_names) if n == "box"])
    t_motion0 = scene.time_s - sum(p.steps * p.dt for p in phases[:state.phase_index]) - state.phase_done * (
        phases[state.phase_index].dt if state.phase_index < len(phases) else 0.0)
    if fields.enabled:
        last = fields.resume(scene) if resume else None
        if last is None:
            fields.start_motion(scene)
            fields.maybe_write(scene, 0.0, driver)
        else:
            fields.next_t = t_motion0 + last + fields.interval_s
    wall_base = state.wall_s_before  # wall time of the earlier calls of a resumed run [s]
    total = sum(p.steps for p in phases)
    bar = Progress(total, progress)
    bar.update(sum(p.steps for p in phases[:state.phase_index]) + state.phase_done)
    last_ckpt = time.perf_counter()
    interval = cfg["record"]["checkpoint_interval_s"]
    chunk_steps = cfg["solver"]["chunk_steps"]
    steps_this_call = 0
    try:
        for pi in range(state.phase_index, len(phases)):
            ph = phases[pi]
            bar.phase(ph.name)
            scene.set_time_step(ph.dt)  # (also the fibre sub-steps for this dt)
            scene.set_wall_motion(w, ph.velocity, ph.omega)
            recs = state.records.setdefault(ph.name, [])
            driver.phase_started()
            while state.phase_done < ph.steps:
                k = min(chunk_steps, ph.steps - state.phase_done)
                if stop_after_steps is not None:
                    k = min(k, stop_after_steps - steps_this_call)
                k = driver.chunk(k)
                rec = driver.run(scene, w, k)
                back = getattr(driver, "dropped_steps", 0)
                if back:  # a coupled run redid the last `back` steps of earlier chunks
                    _drop_last(recs, back)
                    fields.rewind(driver.rewound_to_s - t_motion0, driver.rewound_to_s)
                recs.append((rec.wall_force_N[:, w].copy(), rec.wall_torque_Nm[:, w].copy()))
                state.phase_done += k
                steps_this_call += k
                bar.update(k)
                fields.maybe_write(scene, scene.time_s - t_motion0, driver)
                now = time.perf_counter()
                if stop_after_steps is not None and steps_this_call >= stop_after_steps:
                    state.phase_index = pi
                    state.wall_s_before = wall_base + now - t_start
                    _save_driver_state(staging, driver, scene)
                    save_checkpoint(ckpt, scene, state, cfg_text)
                    return None
                if now - last_ckpt > interval and driver.checkpointable:
                    state.phase_index = pi
                    state.wall_s_before = wall_base + now - t_start  # a resumed run's wall time counts it
                    _save_driver_state(staging, driver, scene)
                    save_checkpoint(ckpt, scene, state, cfg_text)
                    last_ckpt = now
            state.phase_index = pi + 1
            state.phase_done = 0
    finally:
        bar.close()
    if fields.enabled and fields.last_t is not None and fields.last_t < scene.time_s - t_motion0 - 1e-9:
        fields.maybe_write(scene, scene.time_s - t_motion0, driver, force=True)  # the final state
    wall_s = wall_base + time.perf_counter() - t_start
    summary = write_outputs(staging, cfg, scene, phases, state, wall_s, numba.get_num_threads(), case_path,
                            driver)
    if ckpt.exists():
        ckpt.unlink()
    publish(staging, out)
    return summary


def _drop_last(recs: list, n: int):
    """Remove the last n steps from a phase's list of per-chunk (force, torque) records."""
    while n > 0:
        F, T = recs[-1]
        if len(F) <= n:
            recs.pop()
            n -= len(F)
        else:
            recs[-1] = (F[:-n], T[:-n])
            n = 0


def series(phases, state, cfg):
    """Per-phase arrays: time, kinematics, force [N], torque [N m], raw and filtered."""
    out = {}
    t0 = 0.0
    rec = cfg["record"]
    for ph in phases:
        chunks = state.records.get(ph.name, [])
        if not chunks:
            continue
        F = np.concatenate([c[0] for c in chunks])
        T = np.concatenate([c[1] for c in chunks])
        n = len(F)
        tp = ph.dt * np.arange(1, n + 1)
        fs = 1.0 / ph.dt
        filt = lambda y: pp.lowpass(y, fs, rec["filter_cutoff_hz"], rec["filter_order"])  # noqa: E731
        d = {"time_s": t0 + tp, "phase_time_s": tp, "dt": ph.dt, "F": F, "T": T,
             "depth_m": None, "angle_deg": None, "displacement_m": None}
        if ph.name == "lower":
            d["depth_m"] = -ph.velocity[2] * tp
            d["resist"] = F[:, 2] * 1.0  # the infill pushes the studs up: +z
            d["resist_name"] = "force_up_N"
        elif ph.name == "rotate":
            d["angle_deg"] = np.degrees(ph.omega[2] * tp)
            d["resist"] = -np.sign(ph.omega[2]) * T[:, 2] * 1e3
            d["resist_name"] = "resisting_torque_Nmm"
        else:
            v = ph.velocity / np.linalg.norm(ph.velocity)
            d["displacement_m"] = np.linalg.norm(ph.velocity) * tp
            d["resist"] = -(F @ v)
            d["resist_name"] = "resisting_force_N"
        d["resist_filt"] = filt(d["resist"])
        d["T_z_filt"] = filt(T[:, 2])
        d["F_filt"] = np.column_stack([filt(F[:, k]) for k in range(3)])
        out[ph.name] = d
        t0 += n * ph.dt
    return out


def write_outputs(staging: Path, cfg, scene, phases, state, wall_s, threads, case_path, driver=None) -> dict:
    rec = cfg["record"]
    S = series(phases, state, cfg)
    # timeseries.csv at the record rate
    cols = {k: [] for k in ("phase", "time_s", "phase_time_s", "depth_mm", "angle_deg", "displacement_mm",
                            "force_x_N", "force_y_N", "force_z_N", "torque_z_Nmm",
                            "force_x_filtered_N", "force_y_filtered_N", "force_z_filtered_N",
                            "torque_z_filtered_Nmm", "resisting_raw", "resisting_filtered")}
    for code, ph in enumerate(phases):
        if ph.name not in S:
            continue
        d = S[ph.name]
        step = max(1, int(round(1.0 / (rec["sample_rate_hz"] * ph.dt))))
        idx = np.arange(step - 1, len(d["time_s"]), step)
        nan = np.full(len(idx), np.nan)
        cols["phase"].append(np.full(len(idx), code))
        cols["time_s"].append(d["time_s"][idx])
        cols["phase_time_s"].append(d["phase_time_s"][idx])
        cols["depth_mm"].append(d["depth_m"][idx] * 1e3 if d["depth_m"] is not None else nan)
        cols["angle_deg"].append(d["angle_deg"][idx] if d["angle_deg"] is not None else nan)
        cols["displacement_mm"].append(d["displacement_m"][idx] * 1e3 if d["displacement_m"] is not None else nan)
        for k, ax in enumerate("xyz"):
            cols[f"force_{ax}_N"].append(d["F"][idx, k])
            cols[f"force_{ax}_filtered_N"].append(d["F_filt"][idx, k])
        cols["torque_z_Nmm"].append(d["T"][idx, 2] * 1e3)
        cols["torque_z_filtered_Nmm"].append(d["T_z_filt"][idx] * 1e3)
        cols["resisting_raw"].append(d["resist"][idx])
        cols["resisting_filtered"].append(d["resist_filt"][idx])
    write_csv(staging / "timeseries.csv", {k: np.concatenate(v) if v else np.zeros(0) for k, v in cols.items()})
    main = "rotate" if cfg["protocol"]["kind"] == "rotation" else "push"
    d = S[main]
    if main == "rotate":
        m = pp.rotation_metrics(d["phase_time_s"], d["resist_filt"])
        metrics = {"average_torque_Nmm": m["average"], "maximum_torque_Nmm": m["maximum"],
                   "time_of_maximum_s": m["time_of_maximum_s"],
                   # what the lowering leaves on the studs: a large value is a jam that the
                   # rotation works off, and it sets the maximum (README, stud shapes)
                   "start_torque_Nmm": float(d["resist_filt"][0]) if len(d["resist_filt"]) else None}
        sl = pp.slopes(d["phase_time_s"], d["resist_filt"], rec["slope_split_s"])
        metrics.update({k.replace("_per_s", "_Nmm_per_s"): v for k, v in sl.items()})
    else:
        m = pp.push_metrics(d["phase_time_s"], d["resist_filt"])
        metrics = {"average_force_N": m["average"], "maximum_force_N": m["maximum"],
                   "time_of_maximum_s": m["time_of_maximum_s"], "average_until_s": m["average_until_s"]}
    lower = S.get("lower")
    summary = {
        "case": str(case_path) if case_path else None,
        "kind": cfg["protocol"]["kind"], "shape": cfg["studs"]["shape"],
        "push_direction": cfg["protocol"]["push_direction"] if main == "push" else None,
        **metrics,
        "lowering_final_force_up_N": float(lower["resist_filt"][-1]) if lower is not None else None,
        "spheres": int(scene.n_spheres), "spheres_lost": scene.n_lost,
        "packing_fraction": state.packing_fraction,
        "bed_top_m": state.bed_level_m, "tip_start_m": state.bed_top_m, "start": cfg["protocol"]["start"],
        "settle_steps": state.settle_steps,
        "phases": [{"name": p.name, "steps": p.steps, "dt_s": p.dt, "dt_limited_by": p.dt_limit} for p in phases],
        "steps": int(state.settle_steps + sum(p.steps for p in phases)),
        "simulated_s": float(sum(p.steps * p.dt for p in phases)),
        "wall_time_s": wall_s, "threads": threads,
        "version": __version__, "git_commit": git_commit(),
        "filter": {"kind": "Butterworth low-pass, zero phase (filtfilt)", "order": rec["filter_order"],
                   "cutoff_hz": rec["filter_cutoff_hz"]},
    }
    if scene.fibres is not None:
        summary["grass"] = grass_summary(scene, cfg)
    if driver is not None:
        driver.finish(staging, cfg, summary, S)
    atomic_write_json(staging / "summary.json", summary)
    if rec["plots"]:
        plot_run(staging, S, main, summary)
    return summary


def grass_summary(scene, cfg) -> dict:
    """What the grass was and how it ran: tufts, segments, the fibre sub-steps per DEM step
    and the critical fibre step, the largest tip deflection at the end of the run."""
    f = scene.fibres
    tips = f.tip_nodes()
    defl = np.linalg.norm(f.x[tips] - f.x0[tips], axis=1)
    return {"mode": cfg["grass"]["mode"], "tufts": int(f.n_tufts), "segments_per_tuft": int(f.spec.segments),
            "radius_m": f.spec.radius_m, "young_Pa": f.spec.young_Pa, "density_kg_m3": f.spec.density_kg_m3,
            "bending_stiffness_EI_Nm2": f.spec.young_Pa * f.spec.second_moment_m4,
            "torsion_stiffness_GJ_Nm2": f.spec.torsion_stiffness_Nm2,
            "mass_scaling": f.mass_scaling, "substeps_per_step": int(scene.fibre_substeps),
            "critical_substep_s": (f.critical_substep(scene._fibre_contact_kn()) if not f.rigid else None),
            "max_tip_deflection_mm": float(defl.max() * 1e3), "mean_tip_deflection_mm": float(defl.mean() * 1e3),
            "sphere_fibre_contacts": int((scene._fslots["valid"] > 0).sum()),
            "fibre_wall_contacts": int((scene._fwall[4] > 0).sum())}


def plot_run(folder: Path, S, main, summary):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    d = S[main]
    fig, axes = plt.subplots(1, 2 if "lower" in S else 1, figsize=(11, 4), squeeze=False)
    ax = axes[0, 0]
    unit = "Torque [N.mm]" if main == "rotate" else "Force [N]"
    ax.plot(d["phase_time_s"], d["resist"], color="0.75", lw=0.5, label="raw")
    ax.plot(d["phase_time_s"], d["resist_filt"], color="C0", lw=1.5, label="filtered (20 Hz)")
    key = "average_torque_Nmm" if main == "rotate" else "average_force_N"
    mkey = key.replace("average", "maximum")
    ax.axhline(summary[key], color="C1", ls="--", lw=1, label=f"average {summary[key]:.4g}")
    ax.set_title(f"{summary['shape']} studs, {main}: max {summary[mkey]:.4g}")
    ax.set_xlabel("Time [s]")
    ax.set_ylabel(unit)
    ax.legend(fontsize=8)
    if "lower" in S:
        lo = S["lower"]
        ax2 = axes[0, 1]
        ax2.plot(lo["depth_m"] * 1e3, lo["resist"], color="0.75", lw=0.5)
        ax2.plot(lo["depth_m"] * 1e3, lo["resist_filt"], color="C2")
        ax2.set_xlabel("Depth [mm]")
        ax2.set_ylabel("Vertical force on studs [N]")
        ax2.set_title("lowering")
    fig.tight_layout()
    tmp = folder / f"{main}.tmp.png"
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    tmp.replace(folder / f"{main}.png")
