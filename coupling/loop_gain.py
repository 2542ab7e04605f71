"""The coupling's loop gain: the infill contacts' stiffness on the wall against the wall's
compliance, lambda = rho(C dF/du), and the explicit scheme's stability on grains that do not
move (derivation in :mod:`coupling.verification`; checked there against runs).

``C`` is the condensed surface compliance [m/N] (``fem.condensation``), F(u) the DEM's vertex
forces on the wall [N] with its elastic displacement set to u [m] at the current pose, from one
DEM step on a snapshot that is then restored: the scene is left as it was, to the bit.
"""
from __future__ import annotations

import numpy as np

from dem.scene import Scene


def wall_force_function(scene: Scene, wall: int):
    """F(u): the DEM's vertex forces on ``wall`` [N] (body frame, (n, 3)) with its elastic
    displacement set to u [m] at the current rigid pose and spheres (module docstring)."""
    sl = scene.wall_vertex_slice(wall)

    def force(u):
        snap = scene.snapshot()   # holds the wall's motion too: restore puts it back
        scene.set_wall_displacement(wall, u, None)
        scene.set_wall_motion(wall, (0.0, 0.0, 0.0))
        scene.place_wall_vertices()
        scene.run(1, accumulate_vertex_forces=True)
        F = scene.vertex_force_sum[sl].copy()
        scene.restore(snap)
        return F

    return force


def jacobian(force, u, F, h_m: float = 1e-10):
    """dF/du on the dofs of the loaded vertices (finite differences of ``force``):
    (dofs, (3 n, len(dofs)))."""
    n = len(u)
    active = np.nonzero(np.abs(F).sum(axis=1) > 0)[0]
    dofs = (3 * active[:, None] + np.arange(3)).ravel()
    dF = np.zeros((3 * n, len(dofs)))
    for j, q in enumerate(dofs):
        up = u.copy().ravel()
        up[q] += h_m
        dF[:, j] = (force(up.reshape(-1, 3)).ravel() - F.ravel()) / h_m
    return dofs, dF


def loop_gain(scene: Scene, wall: int, C: np.ndarray, u: np.ndarray) -> float:
    """lambda = spectral radius of C dF/du at u, exactly (the Jacobian on every loaded dof:
    3 DEM steps per loaded vertex; for benchmarks)."""
    force = wall_force_function(scene, wall)
    F = force(u)
    if not F.any():
        return 0.0
    dofs, dF = jacobian(force, u, F)
    # C dF/du has non-zero columns on the loaded dofs only: its non-zero spectrum is that of
    # its block on those dofs
    return float(np.abs(np.linalg.eigvals((C @ dF)[dofs])).max())


def loop_gain_estimate(scene: Scene, wall: int, C: np.ndarray, u: np.ndarray, iterations: int = 30,
                       h_m: float = 1e-9) -> float:
    """lambda by power iteration on C dF/du (``iterations`` DEM force evaluations, whatever the
    number of contacts; a frictionless contact's stiffness is symmetric and C is symmetric
    positive definite, so the eigenvalues are real; friction makes it slightly non-symmetric).
    The ratio is taken in the max-norm: on the case's bed 3.52 against the exact 3.47.
    Deterministic: the start vector is the wall's current force direction."""
    force = wall_force_function(scene, wall)
    F0 = force(u)
    if not F0.any():
        return 0.0
    v = (C @ F0.ravel()).reshape(-1, 3)
    lam = 0.0
    for _ in range(iterations):
        nv = float(np.abs(v).max())
        if nv == 0.0:
            return 0.0
        v = v / nv
        w = (C @ ((force(u + h_m * v) - F0) / h_m).ravel()).reshape(-1, 3)
        lam = float(np.abs(w).max())
        v = w
    return lam


def explicit_stable(gain: float, n_sub: int, relaxation: float = 1.0) -> bool:
    """Whether the explicit scheme is stable on a frozen bed of loop gain ``gain``:
    omega lambda < 2 m / (m + 1), m = n_sub, and omega < 2."""
    return relaxation * gain < 2.0 * n_sub / (n_sub + 1.0) and relaxation < 2.0


def explicit_rate(gain: float, n_sub: int, relaxation: float = 1.0) -> float:
    """The explicit scheme's error contraction per coupling step on a frozen bed: the spectral
    radius of its recurrence (above 1: unstable)."""
    theta = (n_sub - 1.0) / (2.0 * n_sub)
    w = relaxation
    roots = np.roots([1.0, -(1.0 - w - w * gain * theta), w * gain * (1.0 - theta)])
    return float(np.abs(roots).max())


def explicit_min_n_sub(gain: float, relaxation: float = 1.0) -> float:
    """The smallest n_sub at which the explicit scheme is stable on a frozen bed (inf where
    none is: omega lambda >= 2)."""
    g = relaxation * gain
    return float("inf") if g >= 2.0 else max(1.0, g / (2.0 - g))
