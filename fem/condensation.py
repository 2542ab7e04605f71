"""Static condensation of the elastic assembly onto its loaded surface, and its cache.

The coupling needs only the displacement of the load nodes (the DEM wall's vertices)
under forces on the same nodes: the surface compliance C = S K^-1 P [m/N] (S picks the
vertex displacements, P the consistent load transfer of :meth:`fem.model.ElasticModel.load_vector`),
a dense (3 n, 3 n) matrix, node-major (index 3 node + component).  One coupling step is
then one dense mat-vec, u = C F.  Computing C costs 3 n back-substitutions, so it is
cached on disk under a key of everything it depends on (mesh, regions, load and fixed
nodes, materials, element order).

Cache folder: ``$STUDSIM_CACHE`` or ``~/.cache/studsim``; files ``compliance-<key>.npy``,
safe to delete at any time (they are rebuilt).
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np


def cache_dir() -> Path:
    """The folder of cached compliances (created when missing)."""
    d = Path(os.environ.get("STUDSIM_CACHE", Path.home() / ".cache" / "studsim"))
    d.mkdir(parents=True, exist_ok=True)
    return d


def surface_compliance(model, block: int = 256, progress=None) -> np.ndarray:
    """Dense compliance (3 n, 3 n) [m/N] of the load nodes: u_i = C_ij F_j, node-major
    (index 3 node + component), from the factorized stiffness (``block`` right-hand sides
    at a time; ``progress(done, total)`` after each block)."""
    nl = len(model.load_nodes)
    n = 3 * nl
    vd = model.basis.nodal_dofs[:, model.load_nodes].T.ravel()
    C = np.empty((n, n))
    for s in range(0, n, block):
        cols = np.arange(s, min(n, s + block))
        F = np.zeros((nl, 3, len(cols)))
        F[cols // 3, cols % 3, np.arange(len(cols))] = 1.0
        f = model.load_vector(F)
        U = np.zeros((model.ndofs, len(cols)))
        U[model.free] = model.solve_free(f[model.free])
        C[:, cols] = U[vd]
        if progress:
            progress(min(n, s + block), n)
    return C


def model_key(vm, model, materials) -> str:
    """Hash of what the compliance depends on: mesh, regions, load and fixed nodes, the
    materials' E and nu, the element order."""
    h = hashlib.sha1()
    for a in (vm.points, vm.tets, vm.region, model.load_nodes, model.fixed):
        h.update(np.ascontiguousarray(a).tobytes())
    h.update(repr(sorted((k, m.young_Pa, m.poisson) for k, m in materials.items())).encode())
    h.update(str(model.order).encode())
    return h.hexdigest()[:16]


def cached_surface_compliance(vm, model, materials, folder: Path | None = None):
    """(C, from_cache): the surface compliance, read from the cache or computed and stored
    (written to a temporary name and renamed, so a kill never leaves a partial file)."""
    path = (folder or cache_dir()) / f"compliance-{model_key(vm, model, materials)}.npy"
    if path.exists():
        return np.load(path), True
    C = surface_compliance(model)
    tmp = path.with_suffix(".tmp.npy")
    np.save(tmp, C)
    tmp.replace(path)
    return C, False
