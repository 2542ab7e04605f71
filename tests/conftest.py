import os
from pathlib import Path

import numpy as np
import pytest

FIXTURES = Path(__file__).parent / "fixtures"


def _has_gmsh():
    try:
        import gmsh  # noqa: F401
        return True
    except Exception:  # pragma: no cover - missing system libraries
        return False


HAS_GMSH = _has_gmsh()
needs_gmsh = pytest.mark.skipif(not HAS_GMSH, reason="gmsh not importable")


@pytest.fixture(scope="session")
def bracket_fixture():
    from geometry.mesh import SurfaceMesh
    d = np.load(FIXTURES / "bracket_round_coarse.npz")
    return SurfaceMesh(d["points"], d["triangles"], d["part"])


@pytest.fixture(scope="session")
def assembly_fixture():
    from geometry.mesh import VolumeMesh
    d = np.load(FIXTURES / "assembly_round_coarse.npz")
    surfaces = {k[5:]: d[k] for k in d.files if k.startswith("surf_")}
    names = {0: "stud_0", 1: "stud_1", 2: "stud_2", 3: "sole", 4: "foot"}
    return VolumeMesh(d["points"], d["tets"], d["region"], names, surfaces)


def pytest_configure(config):
    # FEM surface compliances are cached on disk: keep the tests' cache out of the user's
    if "STUDSIM_CACHE" not in os.environ:
        import tempfile
        os.environ["STUDSIM_CACHE"] = tempfile.mkdtemp(prefix="studsim-test-cache-")


def run_summary(cfg, out, **kw):
    """:func:`studsim.run` on a resolved config into ``out``: the summary (None when stopped
    early by ``stop_after_steps``)."""
    from studsim.runner import run
    r = run(cfg, out=out, **kw)
    return None if r is None else r.summary


def series_array(path):
    """The numeric columns of a CSV (all but timeseries.csv's text column phase_name) as an array."""
    head = open(path).readline().strip().split(",")
    cols = [k for k, name in enumerate(head) if name != "phase_name"]
    return np.loadtxt(path, delimiter=",", skiprows=1, usecols=cols, ndmin=2)
