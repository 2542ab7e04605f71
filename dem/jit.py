"""The one place that owns Numba's JIT flags.

Environment switches:

* ``NUMBA_DISABLE_JIT=1`` (Numba's own): run every kernel as plain Python, so the
  per-contact maths can be stepped through and unit-tested.
* ``STUDSIM_PARALLEL=0``: compile the parallel kernels serially (``prange`` becomes
  ``range``); results are the same to the bit, since no kernel reduces in parallel.
* ``STUDSIM_FASTMATH=1``: allow fastmath (off by default: it breaks bit-reproducibility
  between serial and parallel builds).
* ``NUMBA_THREADING_LAYER`` (Numba's own): the threading layer.  Unset, the project takes
  ``tbb`` when its library loads (a dependency on x86-64), since it is the one measured not to
  collapse on a busy host: with one competing CPU-bound process on two cores the thesis bed
  kept 53-69 % of its idle particle-steps/s under tbb, 19-35 % under omp with GNU OpenMP's
  default spinning (4 % with ``GOMP_SPINCOUNT=100000``), and workqueue ran 2.6x slower idle
  (docs/performance.md).  Without tbb, Numba falls back to omp, for which ``OMP_WAIT_POLICY``
  is set to ``PASSIVE`` unless the user set it (a waiting thread sleeps instead of spinning
  on a core another process needs).

The compiled kernels are cached (``cache=True``) under a folder named by a digest of this
package's sources: ``$NUMBA_CACHE_DIR/dem-<digest>`` when that variable is set, else
``~/.cache/studsim/numba/dem-<digest>``.  Numba checks a cached function against its own
file's time stamp only, so a kernel in ``engine.py`` that inlines a changed function of
``contact_physics.py`` would otherwise run its old machine code (an upgrade, or an edit,
silently running the old contact law); a new digest compiles afresh.  Old digests' folders
can be deleted at any time.
"""
from __future__ import annotations

import hashlib
import os
import time
from pathlib import Path

import numba


def _cache_dir() -> str:
    h = hashlib.sha256()
    for p in sorted(Path(__file__).resolve().parent.glob("*.py")):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    base = numba.config.CACHE_DIR or os.path.join(os.path.expanduser("~"), ".cache", "studsim", "numba")
    return os.path.join(base, "dem-" + h.hexdigest()[:16])


# before any kernel below is decorated: the cache locator reads it then
numba.config.CACHE_DIR = _cache_dir()


def _pick_threading_layer() -> None:
    if os.environ.get("NUMBA_THREADING_LAYER"):
        return
    try:
        import numba.np.ufunc.tbbpool  # noqa: F401  (loads libtbb; no threads start here)
    except Exception:
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
        return
    numba.config.THREADING_LAYER = "tbb"


_pick_threading_layer()

PARALLEL = os.environ.get("STUDSIM_PARALLEL", "1") != "0"
FASTMATH = os.environ.get("STUDSIM_FASTMATH", "0") == "1"


def kernel(fn=None, *, parallel: bool = False):
    """``@kernel`` / ``@kernel(parallel=True)``: njit with the project's flags and ``cache=True``."""
    def wrap(f):
        return numba.njit(cache=True, fastmath=FASTMATH, parallel=parallel and PARALLEL,
                          error_model="numpy")(f)
    return wrap(fn) if fn is not None else wrap


def inline(fn):
    """A small scalar function compiled into its callers (per-contact maths)."""
    return numba.njit(cache=True, fastmath=FASTMATH, inline="always", error_model="numpy")(fn)


prange = numba.prange


def set_threads(n: int | None):
    """Set Numba's thread count (None: leave it)."""
    if n:
        numba.set_num_threads(int(n))


def get_threads() -> int:
    return numba.get_num_threads()


def threading_layer() -> str | None:
    """The threading layer Numba launched ("tbb", "omp", "workqueue"), or None before the
    first parallel kernel ran."""
    try:
        return numba.threading_layer()
    except ValueError:
        return None


def end_process(code: int) -> None:
    """End the process with exit status ``code`` once its work is done and its files are
    closed, without waiting on the threading layer's shutdown.

    TBB's blocking finalize, which Numba runs when the interpreter unloads its pool, can
    spin in ``sched_yield`` for minutes on a busy host (numba/numba#10556, oneTBB 2022.3 and
    later); a sweep or CI then sees a timeout for a run that had finished.  With the tbb
    layer launched this flushes the logs and standard streams and leaves through
    ``os._exit`` (Python's atexit handlers do not run: the command-line tool closes its
    Dask clusters, files and progress bars before it gets here); otherwise it is
    ``sys.exit(code)``."""
    import sys
    if threading_layer() != "tbb":
        sys.exit(code)
    import logging
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except Exception:
            pass
    os._exit(int(code or 0))


class ThreadGovernor:
    """Chooses the Numba thread count chunk by chunk from the step rates it measures, so that a
    run on a busy machine degrades in proportion instead of collapsing.

    A parallel region ends when its slowest thread does: with more runnable processes than
    cores, every region of every step waits for a descheduled thread's next time slice, and a
    two-thread run beside three CPU-bound processes on two cores was seen at 41 steps/s
    against ~1500 idle (one thread then runs at its share of a core).  The kernels give the same
    bits for any thread count, so switching never changes a result.

    Policy: run ``max_threads``; measure every chunk's rate [steps/s]; probe the other setting
    (one thread, or back to ``max_threads``) for one chunk on the second chunk, every
    ``probe_every`` chunks or ``probe_every_s`` seconds of measured chunks after (whichever
    comes first: a large bed's chunk lasts a minute, and 50 of them kept a run on one thread
    for an hour after a passing load), and at once when the rate falls below ``slow_down`` of
    the setting's previous chunk; keep the probe's setting when it ran ``gain`` times faster.
    A probe that loses doubles both intervals to the next periodic one (up to 8x), since on a
    busy machine a probe of the slow setting costs several chunks' time.  Chunks shorter than
    ``min_chunk_s`` [s] are not measured.  The clock is the chunks' own recorded seconds."""

    def __init__(self, max_threads: int, probe_every: int = 50, slow_down: float = 0.6, gain: float = 1.1,
                 min_chunk_s: float = 0.05, probe_every_s: float = 300.0):
        self.max_threads = max(1, int(max_threads))
        self.n = self.max_threads
        self.probe_every, self.slow_down, self.gain, self.min_chunk_s = probe_every, slow_down, gain, min_chunk_s
        self.probe_every_s = float(probe_every_s)
        self.rate = {}        # threads -> the last measured rate [steps/s]
        self.rate_at = {}     # threads -> the chunk index of that measurement
        self.rate_t = {}      # threads -> the measured seconds run before that measurement
        self._t = 0.0         # the measured chunks' seconds so far
        self.chunks = {}      # threads -> chunks run
        self.switches = []    # (chunk index, from, to, rate from, rate to)
        self._i = 0
        self._every = probe_every
        self._probing = None
        self._suspect = False

    def choose(self) -> int:
        """The thread count for the next chunk (also set in Numba)."""
        self._i += 1
        n = self.n
        if self.max_threads > 1 and self._i > 1:
            other = 1 if self.n == self.max_threads else self.max_threads
            stale = other not in self.rate or self._i - self.rate_at[other] >= self._every \
                or self._t - self.rate_t[other] >= self.probe_every_s * self._every / self.probe_every
            if stale or self._suspect:
                n = other
                self._probing = other
                self._suspect = False
        numba.set_num_threads(n)
        return n

    def record(self, threads: int, steps: int, seconds: float):
        """The chunk just run with ``threads`` took ``seconds`` [s] for ``steps``.  Returns the
        switch it decided, (chunk index, from, to, rate from, rate to), or None."""
        self.chunks[threads] = self.chunks.get(threads, 0) + 1
        probe, self._probing = self._probing, None
        if seconds < self.min_chunk_s or steps <= 0:
            return None
        r = steps / seconds
        prev = self.rate.get(threads)
        self.rate[threads], self.rate_at[threads], self.rate_t[threads] = r, self._i, self._t
        self._t += seconds
        if probe is not None:
            cur = self.rate.get(self.n)
            if cur is not None and r > self.gain * cur:
                self.switches.append((self._i, self.n, threads, cur, r))
                self.n = threads
                self._every = self.probe_every
                return self.switches[-1]
            self._every = min(2 * self._every, 8 * self.probe_every)
        elif prev is not None and r < self.slow_down * prev:
            self._suspect = True
        return None

    def run(self, scene, steps: int):
        """``scene.run(steps)`` on the thread count :meth:`choose` gives, the chunk recorded;
        returns the switch :meth:`record` decides (or None)."""
        n = self.choose()
        t = time.perf_counter()
        scene.run(steps)
        return self.record(n, steps, time.perf_counter() - t)

    def describe(self) -> dict:
        return {"max_threads": self.max_threads, "chunks_by_threads": {str(k): v for k, v in sorted(self.chunks.items())},
                "switches": len(self.switches)}
