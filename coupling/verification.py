"""Deterministic benchmarks of the staggered DEM-FEM loop, with references it must meet.

A coupled run in a bed is chaotic: a change of ``n_sub`` perturbs the wall at round-off and
the run's pinch events go their own way, so no order can be read from it.  These scenes
have no chaos, and their coupled answer has a reference computed from the same models:

- :func:`static_press` (benchmark a, quasi-static): the deformable assembly (:class:`coupling.
  staggered.StaggeredDriver`) lowered at a constant speed onto spheres held fixed under its
  three tips, then held.  The spheres do not move and the FEM has no inertia, so the exact
  coupled answer at every pose is the root of ``u = C F(u)`` (C the condensed surface
  compliance, F the DEM's own vertex forces of the wall at elastic displacement u):
  :func:`monolithic_static` solves it by Newton's method, with the Jacobian of F taken by
  finite differences of the DEM's force evaluation, to round-off.  The staggered loop's
  error at the end of the ramp is its lag (first order in the coupling step); after the
  hold the explicit scheme must reach the monolithic answer to round-off and the implicit
  one to its tolerance.  :func:`loop_gain` gives the spectral radius lambda of C dF/du, which
  sets the explicit scheme's stability on a frozen bed: over a step of m DEM steps the wall
  moves linearly toward the last FEM answer and the DEM evaluates its force at the start of
  each DEM step, so the FEM sees the wall at the weight theta = (m - 1) / (2 m) of the new
  target, and an error obeys e_{n+1} = (1 - omega) e_n - omega lambda (theta e_n + (1 - theta)
  e_{n-1}).  By the Schur-Cohn conditions it decays iff omega lambda (1 - theta) < 1, i.e.
  omega lambda < 2 m / (m + 1) (:func:`explicit_stable`): a coupling step of one DEM step
  needs omega lambda < 1, a long one omega lambda < 2.
- :func:`impact` (benchmark b, dynamic): one free sphere striking a stud tip (no gravity,
  no damping, no friction).  The reference, :func:`monolithic_impact`, integrates the same
  sphere with the same DEM steps while solving ``u = C F(u)`` at every step (the
  quasi-static foot proxy and the contact solved together).  The staggered schemes' errors
  in impulse, peak force and peak tip deflection against ``n_sub``, and where the explicit
  scheme becomes unstable.

Units: SI (m, N, s).  The driver is built by the caller (``studsim.studies.coupling_benchmarks``
builds it from a case); these functions take it with an empty :class:`dem.scene.Scene`'s
materials.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from dem.engine import BLOCK_ALL
from dem.materials import FrictMat
from dem.scene import Scene
from geometry.mesh import triangle_areas

from .loop_gain import (explicit_min_n_sub, explicit_rate, explicit_stable, jacobian, loop_gain,  # noqa: F401
                        wall_force_function)
from .staggered import CouplingDivergence, StaggeredDriver


def tip_triangles(driver: StaggeredDriver, stud: int) -> tuple[np.ndarray, np.ndarray]:
    """(centroids [m], inradii [m]) of the triangles of stud ``stud``'s flat tip face (the
    assembly's reference frame, tips at z = 0), largest inradius first.  A sphere below a
    centroid, pressed by less than inradius^2 / (2 r), touches that triangle only."""
    tri = driver.vm.surfaces["studs"]
    P = driver.vm.points
    tip = driver.model.tip_nodes(stud)
    tt = tri[np.all(np.isin(tri, tip), axis=1)]
    half_perimeter = sum(np.linalg.norm(P[tt[:, i]] - P[tt[:, (i + 1) % 3]], axis=1) for i in range(3)) / 2
    inradius = triangle_areas(P, tt) / half_perimeter
    order = np.argsort(-inradius, kind="stable")
    return P[tt[order]].mean(axis=1), inradius[order]


def _scene(infill: FrictMat, steel: FrictMat, damping: float) -> Scene:
    sc = Scene(gravity_m_s2=(0.0, 0.0, 0.0), damping=damping)
    sc.add_material(infill)
    sc.add_material(steel)
    return sc


def fixed_spheres_under_tips(driver: StaggeredDriver, infill: FrictMat, steel: FrictMat, radius_m: float = 1e-3,
                             per_tip: int = 3, dt_fraction: float = 0.2) -> tuple[Scene, int]:
    """The static benchmark's scene: ``per_tip`` spheres of ``radius_m`` held fixed
    (``BLOCK_ALL``) below the centroids of the largest tip triangles of each stud, touching
    the tips (z = 0) at zero overlap; the time step ``dt_fraction`` of Rayleigh's."""
    if steel.friction_deg != 0.0:
        raise ValueError("the static benchmark is frictionless (steel.friction_deg = 0): the shear history of a "
                         "sliding contact would make the coupled answer path-dependent")
    sc = _scene(infill, steel, damping=0.0)
    w = driver.add_walls(sc, 1, 0.0)
    centres = []
    for k in range(3):
        c, _ = tip_triangles(driver, k)
        centres.append(c[:per_tip])
    centres = np.vstack(centres) - np.array([0.0, 0.0, radius_m])
    sc.add_spheres(centres, radius_m, 0, blocked=BLOCK_ALL)
    sc.set_time_step(dt_fraction * sc.rayleigh_time_step())
    return sc, w






def monolithic_static(scene: Scene, wall: int, C: np.ndarray, u0: np.ndarray | None = None, tol: float = 1e-13,
                      max_iter: int = 30) -> tuple[np.ndarray, np.ndarray, int]:
    """(u [m], F [N], Newton iterations): the root of u = C F(u) at the scene's current state
    (spheres and rigid pose frozen), the DEM contact stiffness and the FEM condensation solved
    together (:func:`solve_monolithic`, a fresh Jacobian every iteration)."""
    n = C.shape[0] // 3
    u = np.zeros((n, 3)) if u0 is None else np.array(u0, dtype=float)
    return solve_monolithic(wall_force_function(scene, wall), C, u, tol, max_iter)


def solve_monolithic(force, C: np.ndarray, u: np.ndarray, tol: float, max_iter: int, keep: dict | None = None):
    """Newton on G(u) = u - C F(u) = 0, ``force`` the DEM's wall force evaluation u -> F
    (:func:`coupling.loop_gain.wall_force_function`), its Jacobian by finite differences
    (:func:`coupling.loop_gain.jacobian`).  Stops when |G| <= tol |u| (or u = 0 with no
    force: the root when nothing touches); returns (u, F, iterations), raises after
    ``max_iter``.  ``keep`` (a dict, kept between calls): the factorised Jacobian is reused
    while the set of loaded vertices stays the same (a modified Newton; without it, a fresh
    Jacobian every iteration: quadratic convergence)."""
    n = C.shape[0] // 3
    for it in range(max_iter):
        F = force(u)
        if not F.any():
            if not u.any():
                return u, F, it
            u = np.zeros_like(u)  # the Newton step from a force-free u (G = u, J = I)
            continue
        G = u.ravel() - C @ F.ravel()
        if np.linalg.norm(G) <= tol * max(float(np.linalg.norm(u)), 1e-300):
            return u, F, it
        active = tuple(np.nonzero(np.abs(F).sum(axis=1) > 0)[0])
        if keep is not None and keep.get("active") == active:
            lu = keep["lu"]
        else:
            dofs, dF = jacobian(force, u, F)
            J = np.eye(3 * n)
            J[:, dofs] -= C @ dF
            lu = sla.lu_factor(J)
            if keep is not None:
                keep.update(active=active, lu=lu)
        u = u - sla.lu_solve(lu, G).reshape(-1, 3)
    raise RuntimeError(f"solve_monolithic: Newton did not converge in {max_iter} iterations")


def measured_rate(error, floor: float = 0.0) -> float:
    """The per-step contraction factor of an error sequence (geometric decay or growth, possibly
    oscillating): the slope of log(max |e|) over windows of four steps, over the part above
    ``floor`` (below it round-off sets the error)."""
    e = np.abs(np.asarray(error, float))
    if e.size < 8 or not np.isfinite(e).all() or e.max() == 0:
        return float("nan")
    keep = np.nonzero(e > floor)[0]
    e = e[: keep[-1] + 1] if keep.size else e
    n = len(e) // 4
    if n < 2:
        return float("nan")
    win = e[: 4 * n].reshape(n, 4).max(axis=1)
    slope = np.polyfit(4.0 * np.arange(n), np.log(np.maximum(win, 1e-300)), 1)[0]
    return float(np.exp(slope))




@dataclass
class StaticResult:
    """One staggered run of :func:`static_press` against the monolithic answers.  Errors are
    max-norm errors of the wall's elastic displacement relative to the monolithic one's
    max-norm; force errors relative to the monolithic total normal force."""
    ramp_error: float            # at the end of the ramp (the scheme's lag)
    hold_error: float            # after the hold (the converged staggered answer)
    ramp_force_error: float
    hold_force_error: float
    force_N: float               # monolithic total force on the studs at the final pose [N]
    tip_deflection_m: float      # monolithic mean tip deflection (z, the three studs) [m]
    loop_gain: float
    coupling_steps: int
    iterations: int
    wall_s: float
    diverged: str = ""
    hold_rate: float = float("nan")   # measured contraction of the tip error per coupling step over the hold

    @property
    def stable(self) -> bool:
        """No divergence detected, and the error after the hold at round-off or decaying.  An
        unstable explicit run on fixed spheres saturates (the tips lift off the spheres and
        come back: a bounded chatter whose measured rate is 1), which the divergence
        detector of :class:`coupling.staggered.StaggeredDriver` does not see."""
        return bool(not self.diverged and (self.hold_error < 1e-10
                                           or (self.hold_rate < 0.999 and self.hold_error < 0.1)))


def static_press(driver: StaggeredDriver, scene: Scene, wall: int, depth_m: float = 5e-5, ramp_steps: int = 4000,
                 hold_steps: int = 4000) -> StaticResult:
    """Benchmark (a): lower the assembly rigidly by ``depth_m`` over ``ramp_steps`` DEM steps
    onto the fixed spheres of :func:`fixed_spheres_under_tips`, then hold it ``hold_steps``;
    the staggered answer against :func:`monolithic_static` at the ramp's end pose."""
    sl = scene.wall_vertex_slice(wall)
    # the reference first, at the ramp's end pose, on the scene as it is (then put back)
    snap = scene.snapshot()
    scene.move_wall(wall, (0.0, 0.0, -depth_m))
    um, Fm, _ = monolithic_static(scene, wall, driver.C)
    gain = loop_gain(scene, wall, driver.C, um)
    scene.restore(snap)
    scale = float(np.abs(um).max())
    fz = float(Fm[:, 2].sum())
    tips = float(np.mean(driver.tip_deflection(um)[:, 2]))

    v = depth_m / (ramp_steps * scene.dt)
    nan = float("nan")
    errors = [nan, nan, nan, nan]
    diverged = ""
    t0 = time.perf_counter()
    try:
        scene.set_wall_motion(wall, (0.0, 0.0, -v))
        rec = driver.run(scene, wall, ramp_steps)
        errors[0] = float(np.abs(scene.u[sl] - um).max() / scale)
        errors[2] = abs(float(rec.wall_force_N[-1, wall, 2]) - fz) / fz
        scene.set_wall_motion(wall, (0.0, 0.0, 0.0))
        first = len(driver.rows)
        rec = driver.run(scene, wall, hold_steps)
        errors[1] = float(np.abs(scene.u[sl] - um).max() / scale)
        errors[3] = abs(float(rec.wall_force_N[-1, wall, 2]) - fz) / fz
    except CouplingDivergence as e:
        diverged = str(e)
        first = 0
    # the tips' mean z deflection per coupling step of the hold against the monolithic one
    hold = np.array([r["tip_m"][:, 2].mean() for r in driver.rows[first:]]) - tips
    return StaticResult(*errors, fz, tips, gain, driver.step_index, driver.iterations_total,
                        time.perf_counter() - t0, diverged, measured_rate(hold, floor=1e-11 * abs(tips)))


def sphere_under_tip(driver: StaggeredDriver, infill: FrictMat, steel: FrictMat, radius_m: float = 1e-3,
                     speed_m_s: float = 0.5, dt_fraction: float = 0.02, gap_m: float = 1e-6,
                     push_m_s2: float = 0.0, damping: float = 0.0) -> tuple[Scene, int]:
    """The impact benchmark's scene: one free sphere of ``radius_m`` ``gap_m`` below the
    centroid of stud 0's largest tip triangle, moving up at ``speed_m_s``; no damping and no
    gravity; the time step ``dt_fraction`` of Rayleigh's (small, so that the contact lasts
    hundreds of steps and a coupling step of many DEM steps still resolves it).  With
    ``push_m_s2`` a body force pushes the sphere up against the tip (a gravity pointing up)
    and ``damping`` (Cundall's) lets it come to rest there: the sustained contact in which
    the explicit scheme's stability shows (:func:`pressed_sphere`)."""
    if steel.friction_deg != 0.0:
        raise ValueError("the impact benchmark is frictionless (steel.friction_deg = 0)")
    sc = _scene(infill, steel, damping=damping)
    sc.gravity = np.array([0.0, 0.0, float(push_m_s2)])
    w = driver.add_walls(sc, 1, 0.0)
    c, _ = tip_triangles(driver, 0)
    sc.add_spheres([c[0] - np.array([0.0, 0.0, radius_m + gap_m])], radius_m, 0, vel=[[0.0, 0.0, speed_m_s]])
    sc.set_time_step(dt_fraction * sc.rayleigh_time_step())
    return sc, w


@dataclass
class PressedResult:
    """A sphere pushed onto a tip by a body force (:func:`pressed_sphere`)."""
    stable: bool
    diverged: str                # the divergence detector's message ("" when none fired)
    force_error: float           # |wall force - m a| / (m a) over the last coupling step
    growth: float                # largest |du| of the last tenth of the run over that of the first tenth
    coupling_steps: int
    wall_s: float


def pressed_sphere(driver: StaggeredDriver, scene: Scene, wall: int, steps: int) -> PressedResult:
    """The explicit scheme's stability in a sustained contact: :func:`sphere_under_tip` with
    ``push_m_s2`` and damping, ``steps`` DEM steps.  Stable: no divergence detected, the
    wall force settled at the body force (within 1 %) and the step-to-step change of the
    tip's displacement decaying."""
    t0 = time.perf_counter()
    diverged = ""
    try:
        rec = driver.run(scene, wall, steps)
        f = float(rec.wall_force_N[-1, wall, 2])
    except CouplingDivergence as e:
        diverged = str(e)
        f = float("nan")
    load = float(scene.mass[0] * scene.gravity[2])
    tips = np.array([r["tip_m"][0, 2] for r in driver.rows])
    du = np.abs(np.diff(tips)) if len(tips) > 2 else np.zeros(2)
    tenth = max(1, len(du) // 10)
    growth = float(du[-tenth:].max() / max(du[:tenth].max(), 1e-300))
    err = abs(f - load) / load
    return PressedResult(bool(not diverged and err < 0.01 and growth < 1.0), diverged, err, growth,
                         driver.step_index, time.perf_counter() - t0)


@dataclass
class ImpactResult:
    """What a sphere striking a stud tip gives (:func:`impact`, :func:`monolithic_impact`)."""
    impulse_Ns: float            # integral of the wall's normal force over the run [N s]
    peak_force_N: float
    peak_tip_deflection_m: float  # largest mean z displacement of stud 0's tip [m]
    contact_steps: int           # DEM steps with a non-zero force
    rebound_speed_m_s: float     # the sphere's speed after the run [m/s]
    coupling_steps: int
    iterations: int
    wall_s: float
    force_N: np.ndarray          # per DEM step: the wall's normal force [N]
    tip_m: np.ndarray            # per coupling step (monolithic: per DEM step): stud 0's tip deflection [m]
    diverged: str = ""


def impact(driver: StaggeredDriver, scene: Scene, wall: int, steps: int) -> ImpactResult:
    """Benchmark (b): ``steps`` DEM steps of the staggered loop on :func:`sphere_under_tip`'s
    scene (the wall held, the tip free to deflect).  A divergence of the explicit scheme
    (``coupling.fallback = "none"``) is returned in ``diverged``, not raised."""
    t0 = time.perf_counter()
    diverged = ""
    try:
        rec = driver.run(scene, wall, steps)
        fz = rec.wall_force_N[:, wall, 2].copy()
    except CouplingDivergence as e:
        diverged = str(e)
        fz = np.full(steps, np.nan)
    wall_s = time.perf_counter() - t0
    tips = np.array([r["tip_m"][0, 2] for r in driver.rows]) if driver.rows else np.zeros(0)
    return ImpactResult(float(fz.sum() * scene.dt), float(np.max(fz)), float(tips.max()) if tips.size else np.nan,
                        int(np.count_nonzero(fz)), float(np.linalg.norm(scene.vel[0])), driver.step_index,
                        driver.iterations_total, wall_s, fz, tips, diverged)


def monolithic_impact(driver: StaggeredDriver, scene: Scene, wall: int, steps: int, tol: float = 1e-12) -> ImpactResult:
    """The reference of :func:`impact`: every DEM step with the wall's elastic displacement
    solved together with the contact, u = C F(u) at the step's sphere position (Newton with
    the Jacobian kept while the loaded vertices stay the same), then the step taken with the
    wall there (no elastic rate: the foot proxy is quasi-static and the contact frictionless,
    so the force depends on the position only)."""
    C = driver.C
    force = wall_force_function(scene, wall)
    u = np.zeros((C.shape[0] // 3, 3))
    fz = np.zeros(steps)
    tips = np.zeros(steps)
    keep = {}
    t0 = time.perf_counter()
    newton = 0
    for s in range(steps):
        u, _, it = solve_monolithic(force, C, u, tol, 50, keep)
        newton += it
        scene.set_wall_displacement(wall, u, None)
        scene.place_wall_vertices()
        rec = scene.run(1)
        fz[s] = rec.wall_force_N[0, wall, 2]
        tips[s] = driver.tip_deflection(u)[0, 2]
    wall_s = time.perf_counter() - t0
    return ImpactResult(float(fz.sum() * scene.dt), float(fz.max()), float(tips.max()), int(np.count_nonzero(fz)),
                        float(np.linalg.norm(scene.vel[0])), steps, newton, wall_s, fz, tips)
