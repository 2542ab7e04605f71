"""A first run's compilation shown as progress.

From an empty Numba cache a run compiles its DEM kernels for a minute or more (in two
processes: :mod:`dem.precompile`) before its first bar moves.  :class:`CompileWatch` counts
the run's kernels as their machine code lands in the cache and puts the count and the time
on the bar that is showing, so the first seconds show work going on.
"""
from __future__ import annotations

import os
import threading
import time
from pathlib import Path


#: the kernels a run compiles ({scene with tufts: names}), by the names Numba gives their cache
#: index files (``<module>.<function>``): the units of :class:`CompileWatch`'s count
RUN_KERNELS = {False: ("engine.advance", "engine.law_flags", "engine.lists_stale", "engine.phase_pairs",
                       "engine.phase_spheres", "engine.phase_walls", "engine.top2_of", "engine.update_wall_poses",
                       "neighbors._bounds", "neighbors._cell_of", "neighbors._counting_sort",
                       "neighbors._forward_pairs", "neighbors._prefix", "neighbors._scan_tris", "neighbors.build_pairs",
                       "neighbors.build_transpose", "neighbors.build_wall_slots", "neighbors.carry_history",
                       "neighbors.carry_pair_history")}
RUN_KERNELS[True] = RUN_KERNELS[False] + (
    "engine._fibre_substeps", "engine.fibres_stale", "engine.max_of", "fibres._scan_segments",
    "fibres._sphere_segment_law", "fibres._tuft_pair_distances", "fibres._unlisted_spheres",
    "fibres.build_fibre_slots", "fibres.fibre_step", "fibres.fibre_wall_records")


def cache_folder():
    """Numba's cache folder of this version of the kernels (dem/jit.py names it by a digest of
    the sources), or None where it cannot be told."""
    from dem import engine
    try:
        return Path(engine.phase_spheres.stats.cache_path)
    except Exception:
        return None


def compiled_kernels(folder, names) -> int:
    """How many of the kernels ``names`` have machine code in the cache ``folder`` (an index
    file ``<name>-<line>.py<version>.nbi``, written when the kernel's compilation ends)."""
    try:
        have = {f.rsplit("-", 1)[0] for f in os.listdir(folder) if f.endswith(".nbi")}
    except OSError:
        return 0
    return sum(1 for n in names if n in have)


class CompileWatch:
    """A first run's compilation as progress: a thread counts the run's kernels
    (:data:`RUN_KERNELS`) as they land in Numba's cache, the helper's and the run's own alike,
    and shows the count and the time on the bar :meth:`attach` names (its status text), every
    ``period_s``, until all are there or :meth:`stop`.  The count is what is cached, so it
    never runs ahead of the work; a kernel compiled for a second signature does not count again."""

    def __init__(self, fibres: bool = False, period_s: float = 1.0, folder=None, timeout_s: float = 1800.0):
        self.names = RUN_KERNELS[bool(fibres)]
        self.folder = folder if folder is not None else cache_folder()
        self.period_s = float(period_s)
        #: the watch ends by itself after this [s] (a run that failed before its motion compiled)
        self.timeout_s = float(timeout_s)
        self.bar = None
        self.done = compiled_kernels(self.folder, self.names) if self.folder is not None else len(self.names)
        self._t0 = time.perf_counter()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="studsim-compile-watch", daemon=True)

    @property
    def running(self) -> bool:
        """Whether the counting thread is alive."""
        return self._thread.is_alive()

    @property
    def total(self) -> int:
        return len(self.names)

    def text(self) -> str:
        return (f"compiling the DEM kernels: {self.done} of {self.total} cached, "
                f"{time.perf_counter() - self._t0:.0f} s (a first run's cost)")

    def attach(self, bar):
        """Show the count on ``bar`` (a :class:`studsim.io.progress.Progress`-like object with
        ``status(text)``) from now on; the bar shown before is cleared."""
        old, self.bar = self.bar, bar
        if old is not None and old is not bar:
            old.status("")
        if bar is not None and not self._stop.is_set():
            bar.status(self.text())

    def start(self):
        if self.folder is not None and self.done < self.total:
            self._thread.start()
        else:
            self._stop.set()
        return self

    def stop(self):
        """End the watch and clear the bar's status (idempotent)."""
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        if self.bar is not None:
            self.bar.status("")

    def _loop(self):
        while not self._stop.wait(self.period_s):
            self.done = compiled_kernels(self.folder, self.names)
            bar = self.bar
            if self.done >= self.total or time.perf_counter() - self._t0 > self.timeout_s:
                self._stop.set()
                if bar is not None:
                    bar.status("")
                return
            if bar is not None:
                bar.status(self.text())
