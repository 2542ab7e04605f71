"""Compile ahead: a first run's DEM kernels compiled by two processes at once.

Numba compiles in one thread, and a first run from an empty cache spends most of its first
minutes there (``benchmarks/bench_compile.py``): the two parallel phase kernels of a step,
``phase_spheres`` and ``phase_pairs``, take about two thirds of it, the list builders and
the rest a third.  When the cache lacks the step's kernels and the process may use more
than one CPU, :func:`start` launches a helper process (``python -m dem.precompile_helper``) that
builds a tiny scene of the same argument types and compiles its share of :data:`SPLIT`
into the shared cache, while the run goes on compiling the list builders and, at its first
step, its own share; it then waits for the helper, and ``engine.advance`` finds the helper's kernels
in the cache (Numba checks the cache each time it compiles a signature).  Nothing about the
results changes: the cached machine code is what the run would have compiled itself.

If the helper fails or is slow, the run compiles what is missing itself (a helper still
compiling after :data:`WAIT_S` is left to finish on its own).  ``STUDSIM_COMPILE_AHEAD=0``
turns the helper off.
"""
from __future__ import annotations

import logging
import os
import subprocess
import sys
import time

logger = logging.getLogger("studsim")

#: {scene with tufts: (compiled by the helper, compiled by the run meanwhile before it waits)}:
#: the split that keeps the two processes about equally busy (the run also compiles the list
#: builders first, and what is left of advance after)
SPLIT = {False: (("phase_spheres", "lists_stale", "update_wall_poses"), ("phase_pairs", "phase_walls")),
         True: (("phase_spheres", "_fibre_substeps"), ("phase_pairs", "phase_walls", "lists_stale",
                                                       "update_wall_poses"))}
#: how long a run waits for the helper [s] before compiling the rest itself
WAIT_S = 600.0

_helper: subprocess.Popen | None = None
_started_s = 0.0
_fibres = False


def _usable_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def cache_is_cold(fibres: bool = False) -> bool:
    """True when Numba's cache holds no machine code of ``engine.phase_spheres`` (and, for a
    scene with tufts, ``fibres``, of ``engine._fibre_substeps``) for this version of the
    sources: a first run, or a first run with grass after runs without (the fibre kernels
    compile for minutes of their own)."""
    from pathlib import Path

    from . import engine
    names = ("phase_spheres", "_fibre_substeps") if fibres else ("phase_spheres",)
    try:
        # Numba names a kernel's cache index <module>.<name>-<line>.py<version>.nbi; the
        # folder is this version's (dem/jit.py names it by a digest of the sources)
        folder = Path(engine.phase_spheres.stats.cache_path)
        return not all(any(folder.glob(f"*.{n}-*.nbi")) for n in names)
    except Exception:  # Numba's layout changed: assume warm (no helper; never wrong)
        return False


def start(fibres: bool = False) -> bool:
    """Launch the helper for a scene with tufts (``fibres``) or without when the cache is
    cold, more than one CPU is usable and ``STUDSIM_COMPILE_AHEAD`` is not ``0``; returns
    whether one runs."""
    global _helper, _started_s, _fibres
    if _helper is not None or os.environ.get("STUDSIM_COMPILE_AHEAD", "1") == "0":
        return _helper is not None
    if os.environ.get("NUMBA_DISABLE_JIT") == "1" or _usable_cpus() < 2 or not cache_is_cold(fibres):
        return False
    try:
        _helper = subprocess.Popen([sys.executable, "-m", "dem.precompile_helper", *(["--fibres"] if fibres else [])],
                                   stdin=subprocess.DEVNULL,
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=dict(os.environ))
    except OSError:
        _helper = None
        return False
    _started_s, _fibres = time.perf_counter(), bool(fibres)
    logger.info("a first run: compiling the DEM kernels in two processes (a helper compiles "
                f"{', '.join(SPLIT[_fibres][0])}; cached after)")
    return True


def helper_running() -> bool:
    """Whether a helper launched by :func:`start` has not been waited for yet."""
    return _helper is not None


def compile_while_helping(signatures: dict, fibres: bool) -> None:
    """Compile the run's share of :data:`SPLIT` for ``signatures`` ({kernel: argument
    types}) of a scene with tufts (``fibres``) or without, then wait for the helper (at most
    :data:`WAIT_S`); the helper's kernels then load from the cache.  A scene of the other
    kind than the helper's compiles whatever the helper did not."""
    global _helper
    from . import engine
    h, _helper = _helper, None
    if h is None:
        return
    ahead, own = SPLIT[_fibres]
    for name in own + (tuple(n for n in SPLIT[fibres][0] if n not in ahead) if fibres != _fibres else ()):
        getattr(engine, name).compile(signatures[name])
    try:
        rc = h.wait(timeout=max(0.0, WAIT_S - (time.perf_counter() - _started_s)))
    except subprocess.TimeoutExpired:
        logger.info("the compile-ahead helper is still compiling: this run compiles its kernels itself")
        return
    if rc != 0:
        logger.info(f"the compile-ahead helper ended with status {rc}: this run compiles its kernels itself")
