"""The one place that owns Numba's JIT flags.

Environment switches:

* ``NUMBA_DISABLE_JIT=1`` (Numba's own): run every kernel as plain Python, so the
  per-contact maths can be stepped through and unit-tested.
* ``STUDSIM_PARALLEL=0``: compile the parallel kernels serially (``prange`` becomes
  ``range``); results are the same to the bit, since no kernel reduces in parallel.
* ``STUDSIM_FASTMATH=1``: allow fastmath (off by default: it breaks bit-reproducibility
  between serial and parallel builds).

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
