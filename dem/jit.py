"""The one place that owns Numba's JIT flags.

Environment switches:

* ``NUMBA_DISABLE_JIT=1`` (Numba's own): run every kernel as plain Python, so the
  per-contact maths can be stepped through and unit-tested.
* ``STUDSIM_PARALLEL=0``: compile the parallel kernels serially (``prange`` becomes
  ``range``); results are the same to the bit, since no kernel reduces in parallel.
* ``STUDSIM_FASTMATH=1``: allow fastmath (off by default: it breaks bit-reproducibility
  between serial and parallel builds).
"""
from __future__ import annotations

import os

import numba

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
