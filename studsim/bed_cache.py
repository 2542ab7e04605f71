"""Settled beds, cached: an ensemble or a sweep builds each seed's bed once.

Building and settling a bed is the same work for every run that shares the bed's defining
keys: a rate study runs four time scales on each seed's bed, a shape study six shapes.  The
settled scene's state (:meth:`dem.scene.Scene.to_state`: positions, velocities, contact
histories) is stored under a key of everything the bed depends on, and a later run with
the same key continues from it exactly as it would have from its own settling (the
checkpoints' restore: the same numbers to the bit; ``tests/test_grains.py``).

The key: every config key except those that act only after the bed is settled (the
protocol, save a push's travel for a graded bed's zone, studs, recording, coupling, FEM, the
funnel test, and the solver's threads, chunking and limits), the content of a packing file, the scene-state format, and a digest
of the source of the code that builds and settles the bed (``dem/``,
``studsim/scene_build.py``, ``studsim/specs.py``, ``geometry/builders.py``), so a change of
the engine never reuses a bed it would not build.

Folder: ``$STUDSIM_CACHE/beds`` (default ``~/.cache/studsim/beds``), one
``bed-<key>.npz`` per bed (about 0.7 kB a sphere).  Safe to delete at any time
(``rm -r ~/.cache/studsim/beds``); ``solver.bed_cache = false`` or
``STUDSIM_BED_CACHE=0`` turns it off.  Each file carries a SHA-256 checksum of its arrays:
a damaged or changed file (a sphere moved by hand) is rebuilt, with a warning.
"""
from __future__ import annotations

import contextlib
import fcntl
import functools
import hashlib
import json
import os
from pathlib import Path

import numpy as np

from .io.log import logger
from .io.outputs import arrays_digest, atomic_savez

#: the sections whose keys act only after the bed is settled
AFTER_BED_SECTIONS = ("protocol", "studs", "record", "coupling", "fem", "repose")
#: solver keys that do not change what the bed is
AFTER_BED_SOLVER = ("threads", "adaptive_threads", "chunk_steps", "max_total_steps", "max_memory_GiB", "bed_cache")
#: where the code that builds and settles a bed lives (relative to the repository root)
BED_CODE = ("dem", "studsim/scene_build.py", "studsim/specs.py", "geometry/builders.py")


def folder() -> Path:
    """The cache's folder (``$STUDSIM_CACHE/beds``)."""
    return Path(os.environ.get("STUDSIM_CACHE", Path.home() / ".cache" / "studsim")) / "beds"


def enabled(cfg) -> bool:
    return bool(cfg["solver"]["bed_cache"]) and os.environ.get("STUDSIM_BED_CACHE", "1") not in ("0", "off", "false")


@functools.lru_cache(maxsize=1)
def code_digest() -> str:
    """SHA-256 over the source files of :data:`BED_CODE`, in path order."""
    root = Path(__file__).resolve().parent.parent
    h = hashlib.sha256()
    for part in BED_CODE:
        p = root / part
        for f in sorted(p.rglob("*.py")) if p.is_dir() else [p]:
            h.update(str(f.relative_to(root)).encode())
            h.update(f.read_bytes())
    return h.hexdigest()


def key(cfg, case_dir: Path | None = None) -> str:
    """The bed's key (module docstring)."""
    from dem.scene import STATE_FORMAT
    keep = {k: v for k, v in cfg.items() if k not in AFTER_BED_SECTIONS}
    keep["solver"] = {k: v for k, v in cfg["solver"].items() if k not in AFTER_BED_SOLVER}
    if cfg["bed"]["fine_zone_radius_m"] > 0:
        # a push's graded bed follows the push's path (studsim.specs.zones): a protocol key that shapes the bed
        from .specs import zone_travel_xy_m
        keep["fine_zone_travel_xy_m"] = list(zone_travel_xy_m(cfg))
    h = hashlib.sha256(json.dumps(keep, sort_keys=True, default=str).encode())
    if cfg["bed"]["packing"] == "file":
        p = Path(cfg["bed"]["packing_file"])
        p = p if p.is_absolute() or case_dir is None else case_dir / p
        h.update(hashlib.sha256(p.read_bytes()).digest())
    h.update(f"|state {STATE_FORMAT}|code {code_digest()}".encode())
    return h.hexdigest()[:32]


@contextlib.contextmanager
def _building(path: Path):
    """Hold ``<bed>.building`` with an exclusive ``flock`` while the bed is looked up and
    built: two runs of one sweep that need the same bed at once (two shapes on one seed)
    build it once, the second waiting for the first and loading its file.  The kernel
    releases the lock when its holder ends, killed or not, so a dead builder never blocks
    anyone; the file is left in place (an unlinked lock file would let a waiter and a
    newcomer hold two locks).  Where the folder cannot hold it (read-only), no lock."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path.with_suffix(".building"), os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
    except OSError:
        yield
        return
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            logger.info(f"waiting for another run building the same bed ({path.name}): it is loaded from the cache "
                        "after")
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


def load_or_build(cfg, build, base_scene, case_dir: Path | None = None):
    """``build()`` -> (scene, top, settle steps, packing fraction), through the cache:
    returns that and whether it came from the cache."""
    if not enabled(cfg):
        return (*build(), False)
    k = key(cfg, case_dir)
    path = folder() / f"bed-{k}.npz"
    with _building(path):
        return _load_or_build(k, path, cfg, build, base_scene)


def _load_or_build(k, path, cfg, build, base_scene):
    if path.is_file():
        try:
            with np.load(path, allow_pickle=False) as z:
                d = {k: z[k] for k in z.files}
            want = str(d.pop("checksum", ""))
            if arrays_digest(d) != want:
                raise ValueError("its checksum does not match its content" if want else "it has no checksum")
            # the key inside the checksum binds the content to its name: another bed's file copied
            # under this name (valid, whole, the wrong bed) is caught too
            if str(d.get("key", "")) != k:
                raise ValueError("it holds another bed (its key is not its name's)" if "key" in d else
                                 "it does not name its key")
            scene = base_scene(cfg)
            scene.from_state({k[6:]: v for k, v in d.items() if k.startswith("scene.")})
            top, nset, frac = float(d["bed_top_m"]), int(d["settle_steps"]), float(d["packing_fraction"])
            logger.debug(f"bed from the cache: {path} ({scene.n_spheres} spheres; solver.bed_cache = false "
                        "builds it again)")
            return scene, top, nset, frac, True
        except Exception as e:  # a damaged or foreign file: build the bed, replace the file
            logger.warning(f"bed cache {path} unreadable or changed ({type(e).__name__}: {e}); building the bed "
                           "again")
    scene, top, nset, frac = build()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        arrs = {"key": np.array(k), "bed_top_m": np.array(top), "settle_steps": np.array(nset), "packing_fraction": np.array(frac),
                **{f"scene.{k}": np.asarray(v) for k, v in scene.to_state().items()}}
        atomic_savez(path, checksum=np.array(arrays_digest(arrs)), **arrs)
    except OSError as e:  # a full or read-only disk: the run goes on without caching
        logger.warning(f"bed cache {path} not written ({e.strerror or e})")
    return scene, top, nset, frac, False
