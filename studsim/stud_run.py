"""Stud-case runs: the thesis's protocol (section 3.3, Appendices H and I), for every
kind of stud wall (the kinematic bracket or the coupled assembly, :mod:`coupling`).

The bed is built and settled (:mod:`studsim.scene_build`), the driver adds the stud wall
with its tips at the start height, and the studs are lowered ``protocol.lower_depth_m``
at ``protocol.lower_speed_m_s``, then rotated about the ring axis (torque recorded) or
pushed along +x (two-stud) / +y (three-stud) (force recorded).  The loop checkpoints at
``record.checkpoint_interval_s`` of wall time and resumes from the last checkpoint to
the same numbers; outputs are written into a staging folder and published whole.

Orchestration only: the physics is in :mod:`dem` and :mod:`coupling`, the formulas of
the post-processing in :mod:`studsim.postprocess`.
"""
from __future__ import annotations

import hashlib
import json
import math
import pickle
import time
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from coupling.driver import KinematicDriver
from dem.scene import STATE_FORMAT, Scene, StateError

from .version import __version__
from . import postprocess as pp
from .config import to_toml
from .errors import CheckpointDamaged, UserError
from .io.outputs import (arrays_digest, atomic_path, atomic_savez, atomic_write_json, atomic_write_text, git_commit,
                         write_csv)
from .io.compile_watch import CompileWatch
from .io.rundir import RunFolder, crash_point
from .io.log import logger, run_log
from .io.progress import Progress, ProgressFile
from .scene_build import (STEEL, base_scene, build_bed, light_contact, pinch, resume_bed, settled_fraction, surface_profile,
                          spheres_in_wall, time_step_for)
from .rates import lowering_speed_m_s, lowering_travel_m, motion_summary, rotation_rate_rad_s, time_scale
from .specs import PUSH_DIRECTIONS, grains, lowering_force_window_m

#: layout of a run checkpoint (``checkpoint.npz``): the run's own ``meta`` and records
#: beside the scene's state (:meth:`dem.scene.Scene.to_state`) under ``scene.``, and a
#: SHA-256 ``checksum`` over every array (format 3); format 2 is the same without the
#: checksum, format 1 (no ``checkpoint_format`` key) has the scene's arrays under their
#: former names.  All three read.
CHECKPOINT_FORMAT = 3


@dataclass
class Phase:
    """One driven phase: ``name``, steps, dt [s], wall velocity [m/s] and angular velocity [rad/s]."""

    name: str
    steps: int
    dt: float
    velocity: np.ndarray
    omega: np.ndarray
    dt_limit: str = ""
    speed_m_s: float = 0.0          # the fastest wall point's speed [m/s] (the inertial number's)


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
    bed_fraction: float = float("nan")  # solid fraction of the settled bed below its levelled top
    bed_cached: bool = False        # the bed came from the bed cache (studsim/bed_cache.py)
    pinch_max: float = float("nan")  # end of the lowering: the largest sphere-stud overlap / the sphere's radius
    pinch_count: int = -1           # ... and how many spheres the studs overlap by more than PINCH_FRACTION
    start_removed: int = 0          # spheres inside or overlapping the studs where they were placed, removed
    # the most tuft-tuft segment pairs touching at the end of any chunk of the motion (a run's
    # last step alone says nothing of the tufts that touched while the studs bent them)
    tuft_contacts_max: int = 0
    fields_pos0: np.ndarray | None = None  # the field exports' reference positions (float64, the motion's start)
    # the settled bed's surface height by distance from the studs' axis, before the studs
    # (scene_build.surface_profile): rows of (annulus inner edge, outer edge [m], mean height [m])
    bed_surface: np.ndarray | None = None


def _surface_summary(rows, cfg) -> dict:
    """The summary's view of the settled bed's surface (:func:`scene_build.surface_profile`):
    ``bed_surface_profile`` (per annulus about the studs' axis: inner and outer edge and mean
    height [m]) and ``bed_surface_under_studs_m``, the mean height within the studs' reach
    (their farthest point from the axis), weighted by each annulus's share of that disc."""
    if rows is None or not len(rows):
        return {}
    from .preflight import studs_farthest_m
    reach = studs_farthest_m(cfg)
    w = np.clip(np.minimum(rows[:, 1], reach) ** 2 - rows[:, 0] ** 2, 0.0, None)
    ok = np.isfinite(rows[:, 2]) & (w > 0)
    under = float(np.sum(w[ok] * rows[ok, 2]) / np.sum(w[ok])) if ok.any() else None
    return {"bed_surface_under_studs_m": under,
            "bed_surface_profile": [{"r_from_m": float(a), "r_to_m": float(b), "mean_height_m": float(c)}
                                    for a, b, c in rows]}


def plan_phases(scene: Scene, cfg, stud_wall: int, tip_start_m: float | None = None) -> list[Phase]:
    """The driven phases of the protocol (lowering, then rotation or push), each with its dt
    (``protocol.time_scale`` applied: :mod:`studsim.rates`); ``tip_start_m``: where the tips
    were placed [m] (a placed approach shortens the lowering by what it skipped)."""
    p = cfg["protocol"]
    lower_v = lowering_speed_m_s(p)
    phases = []
    travel = p["lower_depth_m"] if tip_start_m is None else lowering_travel_m(p, tip_start_m)
    if travel > 0:
        dt, why = time_step_for(scene, cfg, lower_v)
        n = int(round(travel / lower_v / dt))
        phases.append(Phase("lower", n, dt, np.array([0.0, 0.0, -lower_v]), np.zeros(3), why, lower_v))
    if p["kind"] == "rotation":
        w = rotation_rate_rad_s(p)
        # from the wall's body-frame mesh about its pivot: the same figure before the rotation and
        # on a resume from inside it (the turned vertices' radii differ at round-off)
        u, _ = scene.wall_elastic_offsets(stud_wall)
        body = scene.wall_reference_points(stud_wall) + u
        rmax = float(np.max(np.hypot(body[:, 0], body[:, 1])))
        dt, why = time_step_for(scene, cfg, w * rmax)
        n = int(round(math.radians(p["rotation_deg"]) / w / dt))
        phases.append(Phase("rotate", n, dt, np.zeros(3), np.array([0.0, 0.0, w]), why, w * rmax))
    else:
        d = PUSH_DIRECTIONS[p["push_direction"]]
        dt, why = time_step_for(scene, cfg, p["push_speed_m_s"])
        n = int(round(p["push_travel_m"] / p["push_speed_m_s"] / dt))
        phases.append(Phase("push", n, dt, d * p["push_speed_m_s"], np.zeros(3), why, p["push_speed_m_s"]))
    return phases


# ----------------------------------------------------------------------------- checkpoints
_V1_SCENE = {"pos": "scene_pos", "vel": "scene_vel", "angvel": "scene_angvel", "radius": "scene_radius",
             "mat": "scene_mat", "blocked": "scene_blocked", "lost": "scene_lost", "wall_R": "scene_wall_R",
             "wall_t": "scene_wall_t", "wall_p": "scene_wall_p", "wall_v": "scene_wall_v",
             "wall_w": "scene_wall_w", "u": "scene_u", "du": "scene_du"}


def save_checkpoint(path: Path, scene: Scene, state: RunState, cfg_text: str, driver_sha256: str = ""):
    """The scene's state, the run's records and position, and the config, in one file
    (written to a temporary name and renamed), with a checksum over all of it and the
    checksum of the driver's state file written just before it (coupled runs)."""
    arrs = {f"scene.{k}": v for k, v in scene.to_state().items()}
    for name, chunks in state.records.items():
        if chunks:
            arrs[f"rec_{name}_F"] = np.concatenate([c[0] for c in chunks])
            arrs[f"rec_{name}_T"] = np.concatenate([c[1] for c in chunks])
    meta = np.array([scene.time_s, scene.step_count, state.phase_index, state.phase_done, state.bed_top_m,
                     state.settle_steps, state.wall_s_before, state.packing_fraction, scene.dt or 0.0,
                     state.bed_level_m, state.bed_fraction, state.pinch_max, state.pinch_count,
                     state.start_removed, float(state.bed_cached), state.tuft_contacts_max])
    if state.fields_pos0 is not None:  # else a resume would read them back from the first frame's float32
        arrs["fields_pos0"] = np.asarray(state.fields_pos0, dtype=float)
    if state.bed_surface is not None:
        arrs["bed_surface"] = np.asarray(state.bed_surface, dtype=float)
    arrs.update(checkpoint_format=np.array(CHECKPOINT_FORMAT), meta=meta, config=np.array(cfg_text),
                driver_state_sha256=np.array(driver_sha256))
    atomic_savez(path, checksum=np.array(arrays_digest(arrs)), **arrs)
    crash_point("checkpoint:written")


def _scene_state_v1(d) -> dict:
    """A format-1 checkpoint's scene as a :meth:`Scene.to_state` dict."""
    meta = d["meta"]
    st = {"format": np.array(STATE_FORMAT), "time_s": meta[0], "step_count": meta[1], "dt": meta[8]}
    for k, old in _V1_SCENE.items():
        st[k] = d[old]
    for k in d:
        if k.startswith(("pairs_", "slots_", "fslots_", "fwall_", "ftuft_", "fibre_")):
            st[k] = d[k]
    if "pairs_c" not in st:  # the pair rows: shear force, normal, the rest rewritten by the next step
        c = np.zeros((len(st["pairs_j"]), 8))
        c[:, 0:3], c[:, 3:6] = d["pairs_fs"], d["pairs_n"]
        st["pairs_c"] = c
    return st


def _read_checked(path: Path, required=(), checksum_from_format: bool = True) -> dict:
    """Every array of a checkpoint file, checked against its ``checksum`` (a checkpoint of
    format 3, or any settle checkpoint); a file that does not read whole, lacks one of
    ``required`` or does not match is :class:`CheckpointDamaged`."""
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
        for k in required:
            d[k]  # noqa: B018 -- the keys every such file has
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error) as e:
        why = ("it holds Python objects, which no checkpoint does" if "allow_pickle" in str(e)
               else f"{type(e).__name__}: {e}")
        raise CheckpointDamaged(path, why) from None
    fmt = int(d["checkpoint_format"]) if "checkpoint_format" in d else 1
    if not checksum_from_format or fmt >= 3:
        want = str(d.pop("checksum", ""))
        if arrays_digest(d) != want:
            raise CheckpointDamaged(path, "its checksum does not match")
    return d


def open_checkpoint(path: Path) -> dict:
    """Every array of the checkpoint file, read and checked against its checksum (format 3);
    a file that does not read whole is :class:`CheckpointDamaged`."""
    return _read_checked(path, ("meta", "config"))


def load_checkpoint(path: Path, scene: Scene, cfg_text: str, d: dict | None = None) -> RunState:
    """Continue ``scene`` (built with the run's static parts) from the checkpoint at ``path``
    (``d``: its arrays, when already read by :func:`open_checkpoint`); returns the run's state."""
    d = open_checkpoint(path) if d is None else d
    if str(d["config"]) != cfg_text:
        raise UserError(f"{path}: the checkpoint was written with another configuration; run without --resume")
    fmt = int(d["checkpoint_format"]) if "checkpoint_format" in d else 1
    try:
        if fmt == 1:
            scene_state = _scene_state_v1(d)
        elif fmt in (2, CHECKPOINT_FORMAT):
            scene_state = {k[6:]: d[k] for k in d if k.startswith("scene.")}
        else:
            raise UserError(f"{path}: checkpoint format {fmt}, this version reads 1 to {CHECKPOINT_FORMAT}; "
                            "run again with --force")
        scene.from_state(scene_state)
    except (StateError, KeyError, ValueError, zipfile.BadZipFile) as e:
        raise UserError(f"{path}: the checkpoint does not fit this run ({type(e).__name__}: {e}); "
                        "run again with --force") from None
    meta = d["meta"]
    st = RunState(int(meta[2]), int(meta[3]), {}, float(meta[4]), int(meta[5]), float(meta[6]), float(meta[7]),
                  float(meta[9]), float(meta[10]) if len(meta) > 10 else float("nan"),
                  pinch_max=float(meta[11]) if len(meta) > 12 else float("nan"),
                  pinch_count=int(meta[12]) if len(meta) > 12 else -1,
                  start_removed=int(meta[13]) if len(meta) > 13 else 0,
                  bed_cached=bool(meta[14]) if len(meta) > 14 else False,
                  tuft_contacts_max=int(meta[15]) if len(meta) > 15 else 0,
                  fields_pos0=d["fields_pos0"].copy() if "fields_pos0" in d else None,
                  bed_surface=d["bed_surface"].copy() if "bed_surface" in d else None)
    for k in d:
        if k.startswith("rec_") and k.endswith("_F"):
            name = k[4:-2]
            st.records[name] = [(d[k].copy(), d[f"rec_{name}_T"].copy())]
    return st


#: a run killed while its bed settles continues from here (the scene's state after whole
#: settling chunks, the steps done, the packing's solid fraction, the config, a checksum)
SETTLE_CHECKPOINT = "settle_checkpoint.npz"


class _SettleSaver:
    """The settling's checkpoint, every ``interval_s`` of wall time (at a chunk's end)."""

    def __init__(self, path: Path, cfg_text: str, interval_s: float):
        self.path, self.cfg_text, self.interval_s = path, cfg_text, interval_s
        self.last = time.perf_counter()

    def __call__(self, scene: Scene, done: int, frac: float):
        now = time.perf_counter()
        if now - self.last < self.interval_s:
            return
        arrs = {f"scene.{k}": np.asarray(v) for k, v in scene.to_state().items()}
        arrs.update(settle_done=np.array(int(done)), packing_fraction=np.array(float(frac)),
                    config=np.array(self.cfg_text))
        atomic_savez(self.path, checksum=np.array(arrays_digest(arrs)), **arrs)
        self.last = time.perf_counter()
        crash_point("settle:checkpoint")


def open_settle_checkpoint(path: Path, cfg_text: str) -> dict:
    """{state, done, frac} of a settle checkpoint; one line when there is none, it is damaged
    or it was written with another configuration."""
    if not path.is_file():
        raise UserError(f"{path.parent}: no checkpoint to resume from")
    d = _read_checked(path, ("config", "settle_done", "packing_fraction", "checksum"), checksum_from_format=False)
    if str(d["config"]) != cfg_text:
        raise UserError(f"{path}: the checkpoint was written with another configuration; run without --resume")
    return {"state": {k[6:]: v for k, v in d.items() if k.startswith("scene.")},
            "done": int(d["settle_done"]), "frac": float(d["packing_fraction"])}


def _save_driver_state(staging: Path, driver, scene: Scene) -> str:
    """The driver's state (coupled runs), written before the scene's checkpoint, which keeps
    its checksum: a kill between the two writes, or a damaged file, is detected on resume.
    Returns the file's SHA-256 ("" when the driver has no state)."""
    st = driver.state()
    if st is None:
        return ""
    blob = pickle.dumps({"time_s": scene.time_s, "state": st}, protocol=pickle.HIGHEST_PROTOCOL)
    with atomic_path(staging / "driver_state.pkl") as tmp:
        Path(tmp).write_bytes(blob)
    return hashlib.sha256(blob).hexdigest()


def _load_driver_state(staging: Path, driver, scene: Scene, want_sha256: str):
    path = staging / "driver_state.pkl"
    if driver.state() is None and not path.exists():
        return
    if not path.exists():
        raise CheckpointDamaged(path, "missing: the checkpoint of a coupled run needs it")
    try:
        blob = path.read_bytes()
    except OSError as e:
        raise CheckpointDamaged(path, e.strerror) from None
    if want_sha256 and hashlib.sha256(blob).hexdigest() != want_sha256:
        raise CheckpointDamaged(path, "it does not match the checkpoint (damaged, or written after it)")
    try:
        d = pickle.loads(blob)
    except Exception as e:  # a damaged pickle raises almost anything
        raise CheckpointDamaged(path, type(e).__name__) from None
    if abs(d["time_s"] - scene.time_s) > 1e-12:
        raise CheckpointDamaged(path, f"written at t = {d['time_s']:.6g} s, the checkpoint at t = {scene.time_s:.6g} s "
                                      "(the run was killed between the two writes)")
    driver.load_state(d["state"])


# ----------------------------------------------------------------------------- the run
def run_stud_case(cfg: dict, out: Path, driver: KinematicDriver, case_path: Path | None = None, force=False,
                  resume=False, progress=True, stop_after_steps: int | None = None,
                  predicted: dict | None = None) -> dict | None:
    """Run a stud case into ``out`` with the stud wall of ``driver``; returns the summary
    (None when stopped early by ``stop_after_steps``, a test hook that leaves a checkpoint
    as a kill would).  Callers go through :func:`studsim.run`, which picks the driver."""
    if resume and not driver.checkpointable:
        raise UserError(f"{out}: this kind of run (coupling.scheme = {cfg['coupling']['scheme']!r}) "
                        "cannot resume from a checkpoint; run it again with --force")
    with RunFolder(out, force, resume, case_path, log=logger.info) as rf:
        if rf.finished:
            done = rf.out / "config.resolved.toml"
            if not done.is_file() or done.read_text(encoding="utf-8", errors="replace") != to_toml(cfg):
                # the finished run is not the one asked for: its figures are not this config's answer
                raise UserError(f"{rf.out}: holds a finished run of another configuration (its config.resolved.toml "
                                "differs from this one's); use --force to run this one in its place")
            logger.info(f"{rf.out}: the run had finished; nothing to resume")
            return json.loads((rf.out / "summary.json").read_text())
        with run_log(rf.staging):
            logger.info(f"{'resuming' if resume else 'running'} {case_path or 'a config'} into {rf.out} "
                        f"(staging {rf.staging.name})")
            summary = _run_in(rf.staging, cfg, driver, case_path, resume, progress, stop_after_steps, predicted)
        if summary is not None:
            rf.publish()
            logger.info(f"published {rf.out}")
        return summary


def place_studs(scene, cfg: dict, driver, bed_top_m: float, removed: list | None = None):
    """Add the driver's stud walls to ``scene`` where the protocol starts them: tips at the
    settled bed's top (``protocol.start = "bed-top"``), at ``protocol.start_height_m``
    ("height", App. J), or lowered from the bed top until they just touch it
    ("light-contact", the lab's start).  Returns (wall id, tip height [m]).

    A run never starts with a sphere inside a wall: the spheres that overlap the studs where
    they are placed, or whose centres lie inside them (grains that stand above the levelled
    top, a start height below the bed's top, a layout or a stud file reaching where the
    bed is), are removed before the first step; their count is appended to ``removed``
    (and reported as ``spheres_removed_at_start``)."""
    p = cfg["protocol"]
    top = p["start_height_m"] if p["start"] == "height" else bed_top_m
    w = driver.add_walls(scene, STEEL, top)
    if p["start"] == "light-contact":
        top += light_contact(scene, w, top)
    elif p["start"] == "height" and p["approach"] == "placed" and top > bed_top_m:
        # the tips put where the lowering would first bring them onto a grain (never below the
        # lowering's end, never above the start): nothing touches the studs over the travel skipped
        end = top - p["lower_depth_m"]
        at = max(bed_top_m, end)
        scene.move_wall(w, (0.0, 0.0, at - top))
        at += light_contact(scene, w, at)
        to = min(max(at, end), top)
        scene.move_wall(w, (0.0, 0.0, to - at))
        logger.info(f"approach placed: the tips put at {to * 1e3:.2f} mm (the start height "
                    f"{top * 1e3:.2f} mm; {(top - to) * 1e3:.2f} mm of travel through air skipped)")
        top = to
    bad = spheres_in_wall(scene, w)
    n = int(bad.sum())
    if n:
        inside_mm3 = float(np.sum(4.0 / 3.0 * np.pi * scene.radius[bad] ** 3)) * 1e9
        scene.remove_spheres(bad)
        logger.info(f"{n} sphere(s) ({inside_mm3:.4g} mm3) overlapped the studs where they start (tips at "
                    f"{top * 1e3:.2f} mm over a levelled bed top of {bed_top_m * 1e3:.2f} mm): removed before "
                    "the first step (summary: spheres_removed_at_start)")
    if top < bed_top_m:
        logger.warning(f"the tips start {(bed_top_m - top) * 1e3:.3g} mm below the levelled bed top "
                       f"({top * 1e3:.2f} against {bed_top_m * 1e3:.2f} mm; protocol.start = "
                       f"{cfg['protocol']['start']!r}): the lowering starts inside the bed")
    if removed is not None:
        removed.append(n)
    return w, top


def _run_in(staging: Path, cfg: dict, driver, case_path, resume, progress, stop_after_steps, predicted=None):
    import numba

    from dem import precompile
    from dem.jit import ThreadGovernor, set_threads
    t_start = time.perf_counter()
    fibres = cfg["grass"]["mode"] != "none"
    cold = precompile.start(fibres=fibres) or precompile.cache_is_cold(fibres)
    # a first run compiles for a minute or more before a bar moves: the count of compiled kernels shows it
    watch = CompileWatch(fibres).start() if cold and progress else None
    pfile = ProgressFile(staging)
    if cfg["solver"]["threads"]:
        set_threads(cfg["solver"]["threads"])
    threads = numba.get_num_threads()
    gov = ThreadGovernor(threads) if cfg["solver"]["adaptive_threads"] else None
    cfg_text = to_toml(cfg)
    ckpt = staging / "checkpoint.npz"
    settle_ckpt = staging / SETTLE_CHECKPOINT
    settled_from = None
    if resume and not ckpt.is_file():  # killed while the bed settled: go on from there
        settled_from = open_settle_checkpoint(settle_ckpt, cfg_text)
        resume = False
    elif not resume:
        atomic_write_text(staging / "config.resolved.toml", cfg_text)
    if resume:
        # rebuild the static parts (walls) deterministically, then load the dynamic state
        scene = base_scene(cfg)
        d = open_checkpoint(ckpt)
        w = driver.add_walls(scene, STEEL, float(d["meta"][4]))  # where the tips started
        state = load_checkpoint(ckpt, scene, cfg_text, d)
        _load_driver_state(staging, driver, scene, str(d.get("driver_state_sha256", "")))
    else:
        from . import bed_cache
        from .preflight import expected_kept_spheres
        from .specs import grains as grains_of
        b = cfg["bed"]
        gs = grains_of(cfg)
        size = (f"of radius {gs.radius_m * 1e3:g} mm" if gs.monodisperse else
                f"of radius {gs.r_min * 1e3:.3g}-{gs.r_max * 1e3:.3g} mm ({gs.name} x {gs.scale:g})")
        if b["fine_zone_radius_m"] > 0:
            size += (f" within {b['fine_zone_radius_m'] * 1e3:g} mm of the studs' axis"
                     + (" over the push's travel" if cfg["protocol"]["kind"] == "push" else "") + " and those x "
                     f"{b['outer_coarse_graining']:g} outside (a graded bed)")
        t_bed = time.perf_counter()
        with Progress(cfg["solver"]["settle_steps_max"], progress, desc="settle") as sbar:
            if watch is not None:
                watch.attach(sbar)

            def settle_progress(done, _bar=sbar, _n=cfg["solver"]["settle_steps_max"]):
                _bar.update_to(done)
                pfile.update("settle", done, _n)
            def build():
                logger.info(f"building the bed: about {expected_kept_spheres(cfg):.0f} spheres {size} "
                            f"(bed.packing = {b['packing']!r}), then settling for at most "
                            f"{cfg['solver']['settle_steps_max']} steps"
                            + ((f"; this first run compiles the DEM kernels before that ("
                                f"{'a few minutes with the fibre kernels' if fibres else '1-2 minutes'}; cached after)")
                               if cold else ""))
                # a governor of its own: the bed's step rates are not the motion's
                bed_gov = ThreadGovernor(threads) if gov is not None else None
                saver = _SettleSaver(settle_ckpt, cfg_text, cfg["record"]["checkpoint_interval_s"])
                try:
                    if settled_from is not None:
                        logger.info(f"resuming the settling at step {settled_from['done']}")
                        return resume_bed(cfg, settled_from["state"], settled_from["done"], settled_from["frac"],
                                          progress=settle_progress, governor=bed_gov, on_chunk=saver)
                    return build_bed(cfg, progress=settle_progress, src=str(case_path) if case_path else "config",
                                     governor=bed_gov, on_chunk=saver)
                finally:
                    numba.set_num_threads(threads)
            try:
                scene, top, nset, frac, cached = bed_cache.load_or_build(
                    cfg, build, base_scene, Path(case_path).parent if case_path else None)
            finally:
                if watch is not None:
                    watch.attach(None)  # the settle bar closes here
        logger.info(f"bed {'from the cache' if cached else 'settled'}: {scene.n_spheres} spheres, levelled top "
                    f"{top * 1e3:.2f} mm, {nset} settling steps, {time.perf_counter() - t_bed:.1f} s"
                    + (" (most of it compiling the DEM kernels: a first run's cost, cached after)" if cold else ""))
        level = top
        surface = None
        if scene.n_spheres and cfg["protocol"]["kind"] != "angle-of-repose":
            live = ~scene.lost
            prof = surface_profile(scene.pos[live], scene.radius[live], cfg["bed"]["box_inside_m"])
            e = prof["annulus_edges_m"]
            surface = np.array([(a, b, hgt) for a, b, hgt in zip(e[:-1], e[1:], prof["mean_height_m"])])
        removed = []
        w, top = place_studs(scene, cfg, driver, top, removed)
        if cfg["protocol"]["kind"] != "angle-of-repose" and lowering_travel_m(cfg["protocol"], top) >= top:
            raise UserError(f"{case_path}: key 'protocol.lower_depth_m' = {cfg['protocol']['lower_depth_m']}: the tips would end "
                            f"at or below the floor (protocol.start = {cfg['protocol']['start']!r} puts them at "
                            f"{top * 1e3:.2f} mm)")
        state = RunState(bed_top_m=top, settle_steps=nset, packing_fraction=frac, bed_level_m=level,
                         bed_fraction=settled_fraction(scene, cfg["bed"]["box_inside_m"], level), bed_cached=cached,
                         start_removed=removed[0], bed_surface=surface)
    phases = plan_phases(scene, cfg, w, state.bed_top_m)
    from .io.fields import FieldWriter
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
            if state.fields_pos0 is not None:
                fields.pos0 = state.fields_pos0
        state.fields_pos0 = fields.pos0
    wall_base = state.wall_s_before  # wall time of the earlier calls of a resumed run [s]
    total = sum(p.steps for p in phases)
    for ph in phases:
        logger.info(f"{ph.name}: {ph.steps} steps of {ph.dt:.4g} s ({ph.dt_limit})")
    bar = Progress(total, progress)
    bar.update(sum(p.steps for p in phases[:state.phase_index]) + state.phase_done)
    if watch is not None:
        watch.attach(bar)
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
            driver.phase_started(fresh=state.phase_done == 0)
            while state.phase_done < ph.steps:
                k = min(chunk_steps, ph.steps - state.phase_done)
                due = fields.steps_to_next(scene, ph.dt) if driver.free_chunks else None
                if due is not None:  # end the chunk on the next field frame's time
                    k = min(k, due)
                if stop_after_steps is not None:
                    k = min(k, stop_after_steps - steps_this_call)
                k = driver.chunk(k)
                n_thr = gov.choose() if gov is not None else threads
                t_chunk = time.perf_counter()
                rec = driver.run(scene, w, k)
                switch = gov.record(n_thr, k, time.perf_counter() - t_chunk) if gov is not None else None
                if switch is not None:
                    _, a, b, ra, rb = switch
                    logger.info(f"threads: {b} instead of {a} from here ({rb:.0f} against {ra:.0f} steps/s"
                                f"{': the machine is busy' if b < a else ''}; solver.adaptive_threads)")
                back = driver.dropped_steps
                if back:  # a coupled run redid the last `back` steps of earlier chunks
                    _drop_last(recs, back)
                    fields.rewind(driver.rewound_to_s - t_motion0, driver.rewound_to_s)
                recs.append((rec.wall_force_N[:, w].copy(), rec.wall_torque_Nm[:, w].copy()))
                if scene.fibres is not None:
                    state.tuft_contacts_max = max(state.tuft_contacts_max, scene.tuft_contact_counts()[0])
                state.phase_done += k
                if ph.name == "lower" and state.phase_done >= ph.steps:
                    # what the lowering left under the tips, from its last step's contacts: taken
                    # before any checkpoint of this state, so that a resume from it has it too
                    state.pinch_max, state.pinch_count = pinch(scene, w)
                steps_this_call += k
                if watch is not None:  # a chunk has run: every kernel of the step is compiled
                    watch.stop()
                    watch = None
                bar.update(k)
                pfile.update(ph.name, sum(p.steps for p in phases[:pi]) + state.phase_done, total)
                fields.maybe_write(scene, scene.time_s - t_motion0, driver)
                now = time.perf_counter()
                if stop_after_steps is not None and steps_this_call >= stop_after_steps:
                    state.phase_index = pi
                    state.wall_s_before = wall_base + now - t_start
                    save_checkpoint(ckpt, scene, state, cfg_text, _save_driver_state(staging, driver, scene))
                    return None
                if now - last_ckpt > interval and driver.checkpointable:
                    state.phase_index = pi
                    state.wall_s_before = wall_base + now - t_start  # a resumed run's wall time counts it
                    save_checkpoint(ckpt, scene, state, cfg_text, _save_driver_state(staging, driver, scene))
                    last_ckpt = now
            state.phase_index = pi + 1
            state.phase_done = 0
    finally:
        if watch is not None:
            watch.stop()
        bar.close()
        numba.set_num_threads(threads)  # the governor's choice ends with the run
    if fields.enabled and fields.last_t is not None and fields.last_t < scene.time_s - t_motion0 - 1e-9:
        fields.maybe_write(scene, scene.time_s - t_motion0, driver, force=True)  # the final state
    wall_s = wall_base + time.perf_counter() - t_start
    summary = write_outputs(staging, cfg, scene, phases, state, wall_s, threads, case_path, driver,
                            gov.describe() if gov is not None else None, predicted)
    for p in (ckpt, staging / "driver_state.pkl", settle_ckpt):
        p.unlink(missing_ok=True)
    pfile.remove()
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
        # the cut-off stays in time at any time scale: the noise it removes (contact rattle, the
        # transients of slips) has the contacts' time scales, not the motion's
        # (docs/validation/rate-and-domain.md: scaled with the motion it let one-step spikes set the maxima)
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


def write_outputs(staging: Path, cfg, scene, phases, state, wall_s, threads, case_path, driver=None,
                  thread_use=None, predicted: dict | None = None) -> dict:
    rec = cfg["record"]
    S = series(phases, state, cfg)
    lower_rows = None
    # timeseries.csv at the record rate
    # (phase_name last: the numeric columns before it load with np.loadtxt(..., usecols=range(18)))
    cols = {k: [] for k in ("phase", "time_s", "phase_time_s", "depth_mm", "angle_deg",
                            "displacement_mm", "force_x_N", "force_y_N", "force_z_N", "torque_z_Nmm",
                            "force_x_filtered_N", "force_y_filtered_N", "force_z_filtered_N",
                            "torque_z_filtered_Nmm", "resisting_force_N", "resisting_force_filtered_N",
                            "resisting_torque_Nmm", "resisting_torque_filtered_Nmm", "phase_name")}
    for code, ph in enumerate(phases):
        if ph.name not in S:
            continue
        d = S[ph.name]
        rate_hz = rec["sample_rate_hz"] * time_scale(cfg["protocol"], ph.name)  # rows per unit of travel kept
        step = max(1, int(round(1.0 / (rate_hz * ph.dt))))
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
        # the resisting load: a force [N] while lowering (up) and pushing (against the push), a
        # torque [N.mm] while rotating; the other pair of columns is empty in that phase
        torque = ph.name == "rotate"
        if ph.name == "lower":  # the rows the end force is fitted to, as timeseries.csv has them
            lower_rows = (d["depth_m"][idx], d["resist"][idx])
        for name, col in (("", "resist"), ("_filtered", "resist_filt")):
            cols[f"resisting_torque{name}_Nmm"].append(d[col][idx] if torque else nan)
            cols[f"resisting_force{name}_N"].append(nan if torque else d[col][idx])
        cols["phase_name"].append(np.full(len(idx), ph.name))
    write_csv(staging / "timeseries.csv", {k: np.concatenate(v) if v else np.zeros(0) for k, v in cols.items()})
    main = "rotate" if cfg["protocol"]["kind"] == "rotation" else "push"
    d = S[main]
    if main == "rotate":
        m = pp.rotation_metrics(d["phase_time_s"], d["resist_filt"])
        rate_deg_s = math.degrees(rotation_rate_rad_s(cfg["protocol"]))
        metrics = {"average_torque_Nmm": m["average"], "maximum_torque_Nmm": m["maximum"],
                   "time_of_maximum_s": m["time_of_maximum_s"], "angle_of_maximum_deg": m["time_of_maximum_s"] * rate_deg_s,
                   # the rotation's filtered resisting torque at its first sample: the zero-phase
                   # filter sees the first filter periods of the rotation's own rise too
                   "rotation_first_sample_torque_Nmm": float(d["resist_filt"][0]) if len(d["resist_filt"]) else None}
        # what the lowering leaves on the studs, in the rotation's resisting sense: the lowering's
        # z torque filtered over the lowering alone, at its last sample.  A large value is a jam
        # that the rotation works off, and it sets the maximum (docs/study-stud-shapes.md); over
        # the seeds of a mirror-symmetric set-up it averages to zero
        # (docs/validation/mirror-symmetry.md)
        lw = S.get("lower")
        metrics["start_torque_Nmm"] = (float(-np.sign(phases[-1].omega[2]) * lw["T_z_filt"][-1] * 1e3)
                                       if lw is not None and len(lw["T_z_filt"]) else
                                       metrics["rotation_first_sample_torque_Nmm"])
        # Table 4.1's split at 2 s of the thesis's 1 deg/s is a split at 2 degrees at any time scale
        sl = pp.slopes(d["phase_time_s"], d["resist_filt"], rec["slope_split_s"] / time_scale(cfg["protocol"], "rotate"))
        metrics.update({k.replace("_per_s", "_Nmm_per_s"): v for k, v in sl.items()})
        metrics.update({k.replace("_per_s", "_Nmm_per_deg"): v / rate_deg_s for k, v in sl.items()})
        # has the torque settled: its trend's change over the second half of the turn
        metrics["torque_drift_second_half_Nmm"] = pp.second_half_drift(d["phase_time_s"], d["resist_filt"])
    else:
        m = pp.push_metrics(d["phase_time_s"], d["resist_filt"])
        metrics = {"average_force_N": m["average"], "maximum_force_N": m["maximum"],
                   "time_of_maximum_s": m["time_of_maximum_s"], "average_until_s": m["average_until_s"]}
    lower = S.get("lower")
    summary = {
        "case": str(case_path) if case_path else None,
        "kind": cfg["protocol"]["kind"], "shape": cfg["studs"]["shape"] if not cfg["studs"]["mesh_file"] else f"file:{Path(cfg['studs']['mesh_file']).stem}",
        "seed": cfg["solver"]["seed"], "infill_density_kg_m3": cfg["materials"]["infill"]["density_kg_m3"],
        "push_direction": cfg["protocol"]["push_direction"] if main == "push" else None,
        **metrics,
        # the filtered force at the lowering's last sample: a near-instantaneous value (20 Hz is
        # 0.05 mm of travel at 1 mm/s), which the grain layers' oscillation makes noisy
        "lowering_final_force_up_N": float(lower["resist_filt"][-1]) if lower is not None else None,
        # the force at the end depth: the raw force's mean (the rows of timeseries.csv) over the
        # last grain diameter of travel (d50 of the grains the studs meet, the inner zone's on a
        # graded bed), carried to the end along its trend: the layers' oscillation averaged out
        # (postprocess.end_value)
        "lowering_end_force_up_N": (pp.end_value(*lower_rows, lowering_force_window_m(cfg))
                                    if lower_rows is not None else None),
        "lowering_end_force_window_mm": lowering_force_window_m(cfg) * 1e3 if lower is not None else None,
        # what the lowering leaves on the studs: T_z filtered over the lowering alone, its last sample
        # (start_torque_Nmm is it in the rotation's resisting sense); the mirror symmetry of a
        # symmetric set-up makes its ensemble mean zero
        "lowering_final_torque_z_Nmm": float(lower["T_z_filt"][-1] * 1e3) if lower is not None else None,
        "spheres": int(scene.n_spheres), "spheres_lost": scene.n_lost,
        # of the fill region as packed (cut: the kept spheres over the whole region), and of the
        # settled bed below its levelled top (what a bed's solid fraction usually means)
        "packing_fraction": state.packing_fraction, "bed_packing_fraction": state.bed_fraction,
        "bed_top_m": state.bed_level_m, "tip_start_m": state.bed_top_m, "start": cfg["protocol"]["start"],
        "tip_end_m": state.bed_top_m - lowering_travel_m(cfg["protocol"], state.bed_top_m),
        # the travel through air a placed approach skipped (protocol.approach = "placed")
        "approach_skipped_m": (cfg["protocol"]["start_height_m"] - state.bed_top_m
                               if cfg["protocol"]["start"] == "height" else 0.0),
        **_surface_summary(state.bed_surface, cfg),
        # spheres that overlapped the studs or lay inside them where they were placed, removed
        # before the first step (a run never starts with a sphere inside a wall)
        "spheres_removed_at_start": state.start_removed,
        "settle_steps": state.settle_steps, "bed_from_cache": state.bed_cached,
        # end of the lowering: the deepest sphere-stud overlap over the sphere's radius, and how many
        # spheres are pressed deeper than PINCH_FRACTION of theirs (a grain that cannot get out from
        # under a tip; docs/validation/rate-and-domain.md)
        "pinch_max_overlap_fraction": state.pinch_max if state.pinch_count >= 0 else None,
        "pinched_spheres": state.pinch_count if state.pinch_count >= 0 else None,
        "phases": [{"name": p.name, "steps": p.steps, "dt_s": p.dt, "dt_limited_by": p.dt_limit} for p in phases],
        "steps": int(state.settle_steps + sum(p.steps for p in phases)),
        "simulated_s": float(sum(p.steps * p.dt for p in phases)),
        "wall_time_s": wall_s, "threads": threads,
        # what the preflight predicted before the run (studsim/costs.py) beside what it measured
        "cost": {"predicted_particle_steps": (predicted or {}).get("particle_steps"),
                 "predicted_wall_s": (predicted or {}).get("wall_s"),
                 "prediction_basis": (predicted or {}).get("basis"),
                 "particle_steps": float(scene.n_spheres) * float(state.settle_steps + sum(p.steps for p in phases)),
                 "wall_s": wall_s},
        # the neighbour lists are rebuilt when the two largest displacements add up to the Verlet skin
        # (solver.skin_fraction of the mean radius): with a wide size distribution that decides much
        # of a run's cost
        "engine": {"list_rebuilds": int(scene.n_rebuilds), "steps": int(scene.step_count),
                   "skin_m": float(scene.skin),
                   "rebuild_wall_s_this_process": float(scene.rebuild_time_s),
                   # chunks run on each thread count (solver.adaptive_threads; this process)
                   "threads": thread_use},
        "version": __version__, "git_commit": git_commit(),
        "filter": {"kind": "Butterworth low-pass, zero phase (filtfilt)", "order": rec["filter_order"],
                   "cutoff_hz": rec["filter_cutoff_hz"]},
    }
    gs = grains(cfg)
    summary["motion"], warnings = motion_summary(
        phases, cfg["protocol"], state.bed_level_m, state.bed_top_m, state.bed_fraction,
        gs.d50_m, cfg["materials"]["infill"]["density_kg_m3"])
    for w_ in warnings:
        logger.warning(w_)
    summary["warnings"] = warnings
    summary["inertial_number"] = summary["motion"]["phases"][main]["inertial_number"]  # of the measured phase
    summary["grains"] = {**gs.describe(), "radius_min_in_bed_m": float(scene.radius.min()) if scene.n_spheres
                         else None, "radius_max_in_bed_m": float(scene.radius.max()) if scene.n_spheres else None}
    if cfg["bed"]["fine_zone_radius_m"] > 0:
        from .scene_build import describe_zones
        summary["grains"]["zones"] = describe_zones(scene, cfg)
    if cfg["bed"]["fines_mass_scaling_radius_m"] > 0:
        from .scene_build import describe_fines
        summary["grains"]["fines_mass_scaling"] = describe_fines(scene, cfg["bed"]["fines_mass_scaling_radius_m"])
    summary["studs"] = studs_summary(cfg)
    if scene.fibres is not None:
        summary["grass"] = grass_summary(scene, cfg, state)
    files = driver.finish(summary) if driver is not None else {}
    for name, arrays in files.items():
        if name.endswith(".csv"):
            write_csv(staging / name, arrays)
        else:
            atomic_savez(staging / name, **arrays)
    atomic_write_json(staging / "summary.json", summary)
    if rec["plots"]:
        from .io.plots import coupling_figure, run_figure
        p = cfg["protocol"]
        travel = p["rotation_deg"] if main == "rotate" else p["push_travel_m"] * 1e3
        run_figure(staging / f"{main}.png", staging / "timeseries.csv", summary, travel)
        if "coupling.csv" in files:
            coupling_figure(staging / "coupling.png", files["coupling.csv"], files["fem_fields.csv"], summary)
    return summary


def studs_summary(cfg) -> dict:
    """The stud design and layout: shape or file, the positions and turns, and the design's
    volume, height, flat tip area, base area and reach (:func:`geometry.stud_files.stud_metrics`),
    so that designs can be compared at equal volume."""
    from geometry.builders import stud_design_surface
    from geometry.stud_files import stud_metrics

    from .specs import bracket_spec
    st = cfg["studs"]
    spec = bracket_spec(cfg)
    places = spec.placements()
    return {"shape": st["shape"] if not st["mesh_file"] else None, "mesh_file": st["mesh_file"] or None,
            "count": len(places), "ring_radius_m": None if st["layout"] else st["ring_radius_m"],
            "layout": [[x, y, t] for x, y, t in places], **stud_metrics(stud_design_surface(spec))}


def grass_summary(scene, cfg, state: RunState | None = None) -> dict:
    """What the grass was and how it ran: tufts, segments, the fibre sub-steps per DEM step
    and the critical fibre step, the largest tip deflection at the end of the run, the
    contacts at its last step and the most tuft-tuft contacts at the end of any chunk
    (``solver.chunk_steps``) of the motion."""
    f = scene.fibres
    tips = f.tip_nodes()
    defl = np.linalg.norm(f.x[tips] - f.x0[tips], axis=1)
    nsf, nfw = scene.fibre_contact_counts()
    return {"mode": cfg["grass"]["mode"], "tufts": int(f.n_tufts), "segments_per_tuft": int(f.spec.segments),
            "radius_m": f.spec.radius_m, "young_Pa": f.spec.young_Pa, "density_kg_m3": f.spec.density_kg_m3,
            "bending_stiffness_EI_Nm2": f.spec.young_Pa * f.spec.second_moment_m4,
            "torsion_stiffness_GJ_Nm2": f.spec.torsion_stiffness_Nm2,
            "mass_scaling": f.mass_scaling, "substeps_per_step": int(scene.fibre_substeps),
            "critical_substep_s": (f.critical_substep(scene.fibre_contact_stiffness()) if not f.rigid else None),
            "max_tip_deflection_mm": float(defl.max() * 1e3), "mean_tip_deflection_mm": float(defl.mean() * 1e3),
            "sphere_fibre_contacts": nsf, "fibre_wall_contacts": nfw,
            **dict(zip(("tuft_tuft_contacts", "tuft_tuft_candidates"), scene.tuft_contact_counts())),
            "tuft_tuft_contacts_most_at_a_chunk_end": int(state.tuft_contacts_max) if state is not None else None,
            # nodes that moved beyond their contact lists' reach within a step (a tuft snapping
            # free): those node sub-steps scanned every wall triangle; beyond the sphere-segment
            # lists their segments were tested against every sphere, the contacts found so acted
            # (without history until the rebuild), and what could not act is the last count
            # (0: nothing left out; this process)
            "list_escapes": {"node_substeps_scanning_all_triangles": int(scene.fibre_escapes[0]),
                             "steps_with_such": int(scene.fibre_escapes[1]),
                             "node_substeps_beyond_sphere_lists": int(scene.fibre_escapes[2]),
                             "sphere_contact_substeps_outside_lists": int(scene.fibre_escapes[3]),
                             "sphere_contacts_left_out": int(scene.fibre_escapes[4])}}
