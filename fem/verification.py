"""Verification scenes and studies of the FEM (used by tests/test_fem.py and benchmarks/).

- ``box_volume_mesh``: a structured tetrahedral box as a ``VolumeMesh`` with faces named
  ``x0, x1, y0, y1, z0, z1`` and ``boundary`` (all of them), region ``block``.
- ``timoshenko_tip_deflection``: cantilever tip deflection with shear (Timoshenko),
  Cowper's shear coefficient for a rectangle k = 10 (1 + nu) / (12 + 11 nu)
  (G. R. Cowper 1966, J. Appl. Mech. 33:335).
- ``uniform_traction_forces``: vertex forces of a uniform traction (P1-consistent).
- ``tip_convergence``: a uniform lateral load on one stud tip of the assembly, tip
  deflection against mesh size (``validation/fem_tip_convergence.py`` writes the table).
"""
from __future__ import annotations

import numpy as np

from geometry.mesh import VolumeMesh, boundary_triangles, tet_volumes, triangle_areas


def box_volume_mesh(lengths_m=(1.0, 1.0, 1.0), cells=(4, 4, 4), jitter: float = 0.0, seed: int = 0) -> VolumeMesh:
    """Structured tet mesh of [0,Lx]x[0,Ly]x[0,Lz]; ``jitter`` moves interior nodes
    randomly by that fraction of a cell (for patch tests on irregular meshes)."""
    from skfem import MeshTet
    axes = [np.linspace(0.0, L, n + 1) for L, n in zip(lengths_m, cells)]
    m = MeshTet.init_tensor(*axes)
    p = m.p.T.copy()
    t = m.t.T.copy()
    if jitter:
        rng = np.random.default_rng(seed)
        h = np.array([L / n for L, n in zip(lengths_m, cells)])
        inner = np.all((p > 1e-12) & (p < np.array(lengths_m) - 1e-12), axis=1)
        p[inner] += jitter * h * rng.uniform(-1, 1, size=(inner.sum(), 3))
    neg = tet_volumes(p, t) < 0
    t[neg] = t[neg][:, [0, 2, 1, 3]]
    bt = boundary_triangles(t)
    surfaces = {"boundary": bt}
    for ax, name in enumerate("xyz"):
        surfaces[f"{name}0"] = bt[np.all(np.isclose(p[bt][:, :, ax], 0.0), axis=1)]
        L = lengths_m[ax]
        surfaces[f"{name}1"] = bt[np.all(np.isclose(p[bt][:, :, ax], L), axis=1)]
    return VolumeMesh(p, t, np.zeros(len(t), dtype=np.int64), {0: "block"}, surfaces)


def timoshenko_tip_deflection(P_N, L_m, b_m, h_m, E_Pa, nu):
    """Tip deflection [m] of a cantilever (rectangle b x h, load P along h)."""
    I = b_m * h_m ** 3 / 12.0
    A = b_m * h_m
    G = E_Pa / (2 * (1 + nu))
    k = 10 * (1 + nu) / (12 + 11 * nu)
    return P_N * L_m ** 3 / (3 * E_Pa * I) + P_N * L_m / (k * G * A)


def uniform_traction_forces(points, triangles, nodes, total_force_N):
    """Vertex forces (len(nodes), 3) of a uniform traction on ``triangles`` summing to
    ``total_force_N``: each triangle's share, split equally to its vertices (this is the
    P1-consistent load of a constant traction)."""
    tri = np.asarray(triangles)
    A = triangle_areas(points, tri)
    w = np.zeros(len(nodes))
    loc = np.searchsorted(nodes, tri)
    if not np.all(np.asarray(nodes)[loc] == tri):
        raise ValueError("triangle vertices not all among the load nodes")
    for j in range(3):
        np.add.at(w, loc[:, j], A / 3.0)
    return np.outer(w / A.sum(), np.asarray(total_force_N, dtype=float))


def tip_convergence(tip_mesh_sizes_m=(3e-3, 2e-3, 1.5e-3, 1e-3), mesh_size_m: float = 6e-3, curvature_points: int = 32,
                    force_N=(10.0, 0.0, 0.0), stud: int = 0, shape: str = "round", order: int = 2,
                    progress=None):
    """Tip deflection of stud ``stud`` under a uniform lateral traction on its tip face,
    for a sequence of tip mesh sizes.  Returns a list of dict rows."""
    import time
    from geometry.builders import AssemblySpec, assembly_volume
    from .model import ElasticModel
    rows = []
    for h in tip_mesh_sizes_m:
        t0 = time.perf_counter()
        vm = assembly_volume(AssemblySpec(shape=shape, mesh_size_m=mesh_size_m, tip_mesh_size_m=h,
                                         curvature_points=curvature_points))
        model = ElasticModel(vm, order=order)
        tip = model.tip_nodes(stud)
        tip_set = set(tip.tolist())
        tri = vm.surfaces["contact"]
        on_tip = np.array([all(v in tip_set for v in t) for t in tri.tolist()])
        F = np.zeros((len(model.load_nodes), 3))
        loc = np.searchsorted(model.load_nodes, tip)
        F[loc] = uniform_traction_forces(vm.points, tri[on_tip], tip, force_N)
        u = model.solve(F)
        d = model.tip_deflection(u)[stud]
        rows.append({"tip_mesh_size_mm": h * 1e3, "mesh_size_mm": mesh_size_m * 1e3,
                     "unknowns": int(len(model.free)), "tetrahedra": int(model.mesh.nelements),
                     "tip_deflection_x_mm": d[0] * 1e3, "tip_deflection_y_mm": d[1] * 1e3,
                     "tip_deflection_z_mm": d[2] * 1e3, "wall_s": time.perf_counter() - t0})
        if progress:
            progress(rows[-1])
    return rows
