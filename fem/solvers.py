"""Sparse direct factorizations of a symmetric positive definite stiffness.

``factorize(A)`` returns an object with ``solve(b)`` (b of shape (n,) or (n, k)).
Backends:

- ``pardiso``: Intel MKL PARDISO through pypardiso (symmetric positive definite,
  METIS ordering, multithreaded).  The default: a P2 assembly of 1.4e5 unknowns
  factorizes in about 4 s and back-substitutes in 0.2 s on 2 cores, where SuperLU
  needs over 2 minutes (``benchmarks/bench_fem.py``).
- ``superlu``: scipy's SuperLU (``scipy.sparse.linalg.splu``), always available; fine
  below ~3e4 unknowns.

``backend="auto"`` picks pardiso when importable, else superlu.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla


class SuperLUFactor:
    def __init__(self, A):
        self.n = A.shape[0]
        self._lu = sla.splu(sp.csc_matrix(A), permc_spec="COLAMD")
        self.backend = "superlu"

    def solve(self, b):
        return self._lu.solve(np.asarray(b, dtype=float))


class PardisoFactor:
    """SPD factorization with MKL PARDISO; the factor is kept for repeated solves."""

    def __init__(self, A):
        import pypardiso
        self.n = A.shape[0]
        self._A = sp.triu(sp.csr_matrix(A), format="csr")
        self._A.sort_indices()
        self._s = pypardiso.PyPardisoSolver(mtype=2)
        self._s.factorize(self._A)
        self.backend = "pardiso"

    def solve(self, b):
        b = np.asarray(b, dtype=float)
        # pypardiso's public solve: it finds the matrix factorized (hash check) and runs
        # PARDISO's solve phase with the stored factor
        return self._s.solve(self._A, np.asfortranarray(b) if b.ndim == 2 else b)

    def __del__(self):
        try:
            self._s.free_memory(everything=True)
        except Exception:
            pass


def available_backends() -> list[str]:
    out = ["superlu"]
    try:
        import pypardiso  # noqa: F401
        out.insert(0, "pardiso")
    except Exception:
        pass
    return out


def factorize(A, backend: str = "auto"):
    """Factorize the SPD sparse matrix ``A`` once; see the module docstring."""
    if backend == "auto":
        backend = available_backends()[0]
    if backend == "pardiso":
        return PardisoFactor(A)
    if backend == "superlu":
        return SuperLUFactor(A)
    raise ValueError(f"unknown linear solver backend {backend!r} (choose from auto, pardiso, superlu)")
