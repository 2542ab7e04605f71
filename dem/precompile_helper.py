"""The compile-ahead helper process (``python -m dem.precompile_helper``, started by
:func:`dem.precompile.start`): builds a tiny scene of a run's argument types and compiles its
share of :data:`dem.precompile.SPLIT` into Numba's cache.  A module of its own, so that the
scene (which asks :mod:`dem.precompile` whether a helper runs) and the helper (which builds a
scene) do not import each other."""
from __future__ import annotations

import sys

from .precompile import SPLIT


def tiny_scene(fibres: bool = False):
    """Two spheres over a floor of two triangles, and with ``fibres`` a tuft: the argument
    types of every scene of that kind (array kinds and dtypes do not depend on the sizes)."""
    import numpy as np
    from geometry.mesh import SurfaceMesh
    from .fibres import FibreSet, FibreSpec
    from .materials import FrictMat
    from .scene import Scene
    sc = Scene(gravity_m_s2=(0.0, 0.0, -9.81), damping=0.2)
    grain = sc.add_material(FrictMat(young_Pa=3e6, poisson=0.48, density_kg_m3=1000.0, friction_deg=38.0))
    steel = sc.add_material(FrictMat(young_Pa=200e9, poisson=0.3, density_kg_m3=8050.0, friction_deg=28.6))
    sc.add_spheres(np.array([[0.0, 0.0, 0.004], [0.0075, 0.0, 0.004]]), np.full(2, 0.004), grain)
    pts = np.array([[-0.05, -0.05, 0.0], [0.05, -0.05, 0.0], [0.05, 0.05, 0.0], [-0.05, 0.05, 0.0]])
    sc.add_wall(SurfaceMesh(pts, np.array([[0, 1, 2], [0, 2, 3]]), np.zeros(2, np.int64)), steel, name="floor")
    if fibres:
        pe = sc.add_material(FrictMat(young_Pa=1e9, poisson=0.3, density_kg_m3=920.0, friction_deg=33.0))
        sc.add_fibres(FibreSet([[0.02, 0.02, 0.0]], FibreSpec(segments=4), pe, damping=0.2, mass_scaling=100.0))
    sc.set_time_step(1e-5)
    return sc


def main(argv=None) -> int:
    fibres = "--fibres" in (sys.argv[1:] if argv is None else argv)
    tiny_scene(fibres).compile_phase_kernels(SPLIT[fibres][0])
    return 0


if __name__ == "__main__":
    sys.exit(main())
