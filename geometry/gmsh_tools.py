"""gmsh sessions and reading gmsh's mesh back as arrays: shared by the built-in stud and
bracket builders (:mod:`geometry.builders`) and the CAD stud reader
(:mod:`geometry.stud_files`), which import it and not each other's internals."""
from __future__ import annotations

import contextlib

import numpy as np


@contextlib.contextmanager
def gmsh_session(verbose: bool = False):
    """Initialise gmsh quietly (no signal handlers, so it works off the main thread too).

    gmsh's initialise resets the process's SIGINT, SIGTERM and SIGHUP actions to the default at
    the C level (Python's record of its handlers is left as it was), so a Ctrl-C, a SIGTERM or a
    closed terminal after the first mesh would kill the process without its handlers; the
    handlers are put back."""
    import signal
    import threading

    import gmsh
    if gmsh.isInitialized():
        gmsh.finalize()
    main = threading.current_thread() is threading.main_thread()
    caught = [getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, n)]
    saved = {s: signal.getsignal(s) for s in caught} if main else {}
    gmsh.initialize(interruptible=False)
    for sig, handler in saved.items():
        if handler is not None:
            signal.signal(sig, handler)
    try:
        gmsh.option.setNumber("General.Terminal", 1 if verbose else 0)
        gmsh.option.setNumber("General.Verbosity", 2)
        gmsh.option.setNumber("General.NumThreads", 1)
        gmsh.option.setNumber("Mesh.RandomSeed", 1)
        gmsh.model.add("studsim")
        yield gmsh
    finally:
        gmsh.finalize()


def node_table(gmsh):
    """(points (n, 3), tag -> row lookup) of the current gmsh model's mesh nodes."""
    tags, coords, _ = gmsh.model.mesh.getNodes()
    pts = coords.reshape(-1, 3)
    lut = np.full(int(tags.max()) + 1, -1, dtype=np.int64)
    lut[tags.astype(np.int64)] = np.arange(len(tags))
    return pts, lut


def surface_triangles(gmsh, surf_tags, lut) -> np.ndarray:
    """The linear triangles of gmsh surfaces ``surf_tags`` as rows of ``lut``'s node numbering."""
    out = []
    for s in surf_tags:
        types, _, nodes = gmsh.model.mesh.getElements(2, s)
        for t, nd in zip(types, nodes):
            if t != 2:
                raise RuntimeError(f"unexpected element type {t} on surface {s} (want linear triangles)")
            out.append(lut[nd.astype(np.int64)].reshape(-1, 3))
    return np.vstack(out) if out else np.zeros((0, 3), dtype=np.int64)
