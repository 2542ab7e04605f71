"""The staggered DEM-FEM loop: deformable studs on a sole plate and foot proxy in infill.

The DEM wall of the studs is the FEM mesh's stud surface (the same triangles; its
vertices are FEM nodes), so forces and displacements pass without interpolation.
The large rigid motion (lowering, rotation, push) is the wall's exact rigid pose; the
FEM solves only the elastic part, in the body frame (floating frame of reference).

One coupling step of ``n_sub`` DEM steps:
  1. the DEM advances with the wall vertices at R (X + u) + t and velocities including
     the elastic rate R du (``dem.scene``);
  2. the barycentric vertex forces, accumulated per step in the body frame and averaged
     over the sub-steps (force and moment conserved exactly: ``dem.engine.phase_walls``);
  3. the FEM gives the elastic displacement of the surface vertices.  The stiffness is
     condensed once onto these vertices: the surface compliance C = S K^-1 P (S picks
     vertex displacements, P the consistent load transfer, ``fem.model``), computed with
     the factorized stiffness and cached on disk, so a step is one dense mat-vec;
     full fields (stress, von Mises) are recovered by a full back-substitution only at
     the output interval;
  4. the new displacement, relaxed by ``coupling.relaxation``, goes back to the DEM.

Schemes (``coupling.scheme``):
  - ``explicit``: one pass per step.  On grains that do not move it is stable iff
    relaxation * lambda < 2 n_sub / (n_sub + 1), lambda the spectral radius of C dF/du (the
    infill contacts' stiffness against the wall's compliance); moving grains add a band of
    instability where the coupling step nears a contact's half period; a soft foot proxy
    raises lambda (``coupling.verification``, docs/validation/coupling-convergence.md).
    Divergence is detected (displacement above ``coupling.max_displacement_m``,
    non-finite, a change that grows while flipping sign for 4 steps, or a correction larger
    than the displacement itself, above 1 micrometre, 3 steps running) and reported
    with the step, never left to produce numbers.  With ``coupling.fallback =
    "implicit"`` (the default) the run then rewinds to the start of the coupling step
    where the trouble began (up to 5 steps back, within the phase: the DEM state, the
    wall's elastic offsets, the loop's records and the field frames are restored from
    in-memory snapshots taken at every explicit step), redoes
    those steps with the implicit scheme and goes on implicitly for
    ``coupling.fallback_steps`` steps before returning to the explicit one; each further
    fallback doubles that stretch.  Every fallback is logged and listed in summary.json
    (``coupling.fallbacks``), and coupling.csv marks the implicit steps.  With
    ``coupling.fallback = "none"`` the run stops with the error.
  - ``implicit``: repeat the step from the saved DEM state until the relative change
    of the displacement is below ``coupling.tolerance``, with Aitken's dynamic relaxation
    (Kuttler & Wall 2008, Comput. Mech. 43:61, eq. 44).
  - ``rigid``: the same assembly surface as a rigid wall (no FEM): the rigid limit.
"""
from __future__ import annotations

import collections
import time

import numpy as np

from dem.scene import Records, Scene
from geometry.mesh import SurfaceMesh

from .driver import KinematicDriver
from .settings import CouplingSettings


class CouplingDivergence(RuntimeError):
    """The coupled answer diverged (explicit scheme) or became non-finite (implicit).
    The message is one line naming the step, the time and what to change."""

    exit_code = 2


class StaggeredDriver(KinematicDriver):
    """The stud wall as the deformable assembly's stud surface, coupled to the FEM.

    ``settings``: the loop's (:class:`coupling.settings.CouplingSettings`); ``vm``: the
    assembly's tet mesh (regions ``stud_k``, ``sole``, ``foot``; surfaces ``stud_k``,
    ``foot_top``); ``materials``: region key -> :class:`fem.materials.ElasticMaterial`;
    ``fem_order`` and ``fem_backend`` as :class:`fem.model.ElasticModel` takes them;
    ``mesh_s``: the wall time the mesh took [s] (reported); ``log``: one-line messages
    (the fallbacks)."""

    checkpointable = True
    #: chunks are whole coupling steps: field frames fall on the first coupling step after their time
    free_chunks = False

    def __init__(self, settings: CouplingSettings, vm, materials: dict, fem_order: int = 2,
                 fem_backend: str = "auto", mesh_s: float = 0.0, log=print):
        c = settings
        self.settings = settings
        self.scheme = c.scheme
        self.n_sub = c.n_sub
        self.relax = c.relaxation
        self.tol = c.tolerance
        self.max_iter = c.max_iterations
        self.max_u = c.max_displacement_m
        self.field_interval_s = c.field_interval_s
        self.elastic_rate = c.elastic_rate
        self.fallback = c.fallback
        self.fallback_steps = c.fallback_steps
        self.log = log
        self.vm = vm
        vm.surfaces.setdefault("studs", np.vstack([vm.surfaces[f"stud_{k}"] for k in range(3)]))
        self.materials = materials
        self.fem_order = fem_order
        self.fem_backend = fem_backend
        self.mesh_s = mesh_s
        self.model = None
        self.C = None
        self.fem_setup_s = 0.0
        if self.scheme != "rigid":
            self._setup_fem()
        self.rows = []          # one dict per coupling step
        self.fields = []        # (time, tip deflection, peak von Mises) at the field interval
        self._next_field_t = 0.0
        #: scene time [s] when the driven motion began (the first DEM step this driver ran): the
        #: clock of coupling.csv and fem_fields.csv, as timeseries.csv's time starts there
        self.motion_t0 = None
        self.u = None
        self.u_prev = None
        self._grow = 0
        self._over = 0
        self._last_change = None
        self.step_index = 0
        self.solve_s = 0.0
        self.dem_s = 0.0
        self.iterations_total = 0
        self.not_converged = 0
        self.snapshot_s = 0.0      # wall time of the fallback's snapshots [s]
        self.fallbacks = []        # one dict per fallback of the explicit scheme to the implicit one
        self._implicit_left = 0    # coupling steps left in the current implicit stretch
        self.loop_gains = []       # one dict per phase: the loop gain at its first coupling step
        self._gain_due = False
        self._ring = collections.deque(maxlen=self.REWIND_STEPS)  # (scene step, scene snapshot, driver state)

    # ----------------------------------------------------------------- set-up
    def _setup_fem(self):
        from fem.condensation import cached_surface_compliance
        from fem.model import ElasticModel
        t0 = time.perf_counter()
        self.model = ElasticModel(self.vm, self.materials, order=self.fem_order, load_surface="studs",
                                  backend=self.fem_backend)
        self.C, self.compliance_cached = cached_surface_compliance(self.vm, self.model, self.materials)
        self.fem_setup_s = time.perf_counter() - t0

    def add_walls(self, scene: Scene, material: int, tip_z_m: float) -> int:
        tri = self.vm.surfaces["studs"]
        nodes = np.unique(tri)
        local = np.searchsorted(nodes, tri)
        self.nodes = nodes
        mesh = SurfaceMesh(self.vm.points[nodes].copy(), local)
        w = scene.add_wall(mesh, material, name="studs", pivot=(0.0, 0.0, 0.0))
        scene.move_wall(w, (0.0, 0.0, tip_z_m))
        self.wall = w
        self.u = np.zeros((len(nodes), 3))
        self.u_prev = self.u.copy()
        return w

    def chunk(self, k: int) -> int:
        return k if k <= self.n_sub else (k // self.n_sub) * self.n_sub

    # ------------------------------------------------------------------ steps
    REWIND_STEPS = 5   # a fallback redoes at most this many coupling steps (the growth test needs 4)

    def _rewindable(self) -> bool:
        return self.scheme == "explicit" and self.fallback == "implicit" and self._implicit_left == 0

    _REWIND = ("u", "u_prev", "_grow", "_over", "_last_change", "step_index", "_next_field_t", "last_F",
               "iterations_total", "not_converged")

    def run(self, scene: Scene, wall: int, k: int) -> Records:
        """Advance k DEM steps in coupling steps of n_sub.  After a fallback that rewound
        into an earlier call, the scene still ends k steps after this call's start, the
        records cover the redone steps too, and ``dropped_steps`` says how many of the run
        loop's earlier records they replace (the loop trims them; ``rewound_to_s`` is the
        scene time from which its field frames are stale)."""
        call_start = scene.step_count
        end = call_start + k
        if self.motion_t0 is None:
            self.motion_t0 = float(scene.time_s)
        parts = []      # (scene step at the part's start, records)
        self.dropped_steps = 0
        self.rewound_to_s = None
        while scene.step_count < end:
            m = min(self.n_sub, end - scene.step_count)
            if self._rewindable():
                drv = {a: getattr(self, a, None) for a in self._REWIND}
                drv["n_rows"], drv["n_fields"] = len(self.rows), len(self.fields)
                t0 = time.perf_counter()
                self._ring.append((scene.step_count, scene.snapshot(), drv))
                self.snapshot_s += time.perf_counter() - t0
            first = scene.step_count
            try:
                parts.append((first, self._coupling_step(scene, m)))
            except CouplingDivergence as e:
                if not self._ring or not self._rewindable():
                    raise
                back_to = self._rewind(scene, str(e))
                parts = [p for p in parts if p[0] < back_to]
                self.dropped_steps = max(self.dropped_steps, call_start - back_to)
                self.rewound_to_s = scene.time_s if self.rewound_to_s is None else min(self.rewound_to_s, scene.time_s)
        recs = [p for _, p in parts]
        return Records(np.concatenate([p.time_s for p in recs]),
                       np.concatenate([p.wall_force_N for p in recs]),
                       np.concatenate([p.wall_torque_Nm for p in recs]),
                       np.concatenate([p.contacts for p in recs]))

    def phase_started(self, fresh: bool = True):
        """A new phase (other wall motion) starts: no rewind reaches back before it; on a
        ``fresh`` start (not a resume within it) the loop gain is measured at its first step."""
        self._ring.clear()
        self._gain_due = fresh and self.scheme != "rigid"

    LOOP_GAIN_ITERATIONS = 30

    def _measure_loop_gain(self, scene: Scene):
        """lambda = rho(C dF/du) with the grains as they are (power iteration, 30 DEM force
        evaluations on snapshots: the run's numbers do not change), recorded with the explicit
        scheme's frozen-bed limit; beyond it the run is stable only through the grains' motion
        and a bounded chatter would not be caught by the divergence checks: the log says so."""
        from .loop_gain import explicit_stable, loop_gain_estimate
        self._gain_due = False
        sl = scene.wall_vertex_slice(self.wall)
        lam = loop_gain_estimate(scene, self.wall, self.C, scene.u[sl].copy(), self.LOOP_GAIN_ITERATIONS)
        limit = 2.0 * self.n_sub / (self.n_sub + 1.0)
        ok = explicit_stable(lam, self.n_sub, self.relax)
        self.loop_gains.append({"time_s": float(scene.time_s), "loop_gain": lam,
                                "relaxation_x_loop_gain": self.relax * lam, "frozen_bed_limit": limit,
                                "frozen_bed_stable": bool(ok)})
        if self.scheme == "explicit" and not ok and lam > 0:
            self.log(f"coupling: loop gain {lam:.3g} at t = {scene.time_s:.4g} s: relaxation x gain "
                     f"{self.relax * lam:.3g} is beyond the explicit scheme's frozen-bed limit 2 n_sub / (n_sub + 1) = "
                     f"{limit:.3g}; it is stable here only through the grains' motion, and a bounded chatter would "
                     f"not be detected (docs/validation/coupling-convergence.md; coupling.scheme = \"implicit\" or "
                     f"coupling.relaxation below {limit / lam:.2g} are stable by that criterion)")

    def _rewind(self, scene, why: str):
        """Back to the start of the step where the explicit scheme's trouble began (at most
        ``REWIND_STEPS`` back, not before the phase or a resume) and on implicitly from
        there.  Returns the scene step rewound to."""
        failed_step, failed_t = self.step_index, scene.time_s
        back_to, snap, drv = self._ring[0]
        self._ring.clear()
        scene.restore(snap)
        del self.rows[drv.pop("n_rows"):]
        del self.fields[drv.pop("n_fields"):]
        for a, v in drv.items():
            setattr(self, a, v)
        self._grow, self._last_change, self._over = 0, None, 0
        stretch = self.fallback_steps * 2 ** len(self.fallbacks)
        self._implicit_left = stretch
        self.fallbacks.append({"diverged_at_step": failed_step, "diverged_at_s": float(failed_t),
                               "rewound_to_step": self.step_index, "rewound_to_s": float(scene.time_s),
                               "implicit_steps": stretch, "reason": why.split(": ", 1)[-1].split(";")[0]})
        self.log(f"coupling: the explicit scheme diverged at coupling step {failed_step} (t = {failed_t:.4g} s); "
                 f"rewound to step {self.step_index} (t = {scene.time_s:.4g} s), {stretch} steps implicit "
                 f"(coupling.fallback = \"implicit\")")
        return back_to

    def _dem(self, scene, m, u, du):
        """m DEM steps with the offsets starting at u and moving at du [m/s].  With
        ``coupling.elastic_rate = false`` the offsets jump to their end value at the step's
        start and do not move (no elastic velocity in the contact law): a diagnostic."""
        if not self.elastic_rate:
            u = u + du * (m * scene.dt)
            du = np.zeros_like(du)
        scene.set_wall_displacement(self.wall, u, du)
        self.u_applied = np.array(u, copy=True)
        self.du_applied = np.array(du, copy=True)
        self.dt_applied = m * scene.dt
        t0 = time.perf_counter()
        rec = scene.run(m, accumulate_vertex_forces=True)
        self.dem_s += time.perf_counter() - t0
        sl = scene.wall_vertex_slice(self.wall)
        F = scene.vertex_force_sum[sl] / m
        return rec, F

    def _fem(self, F):
        t0 = time.perf_counter()
        u = (self.C @ F.ravel()).reshape(-1, 3)
        self.solve_s += time.perf_counter() - t0
        return u

    def _coupling_step(self, scene: Scene, m: int) -> Records:
        """One coupling step.  The wall's elastic offsets move linearly over the step, from
        where they are (u_now) to the step's target, at the rate the DEM also uses for the
        vertex velocities, so positions and velocities agree (the engine integrates u)."""
        if self._gain_due:
            self._measure_loop_gain(scene)
        dtc = m * scene.dt
        sl = scene.wall_vertex_slice(self.wall)
        u_now = scene.u[sl].copy()
        it = 1
        resid = 0.0
        if self.scheme == "rigid":
            # the same DEM calls as the coupled schemes, with no elastic part: the rigid limit
            rec, F = self._dem(scene, m, u_now, np.zeros_like(u_now))
            self.step_index += 1
            return rec
        implicit_now = self.scheme == "implicit" or self._implicit_left > 0
        if not implicit_now:
            # move toward the last FEM answer (one step behind), then solve for the next
            target = self.u
            rec, F = self._dem(scene, m, u_now, (target - u_now) / dtc)
            u_fem = self._fem(F)
            u_new = target + self.relax * (u_fem - target)
            resid = float(np.linalg.norm(u_fem - target) / max(np.linalg.norm(u_fem), 1e-12))
            self._check_explicit(u_new, target, scene, resid, float(np.abs(u_fem - target).max()))
        else:  # implicit, Aitken
            snap = scene.snapshot()
            rate0 = (self.u - self.u_prev) / dtc if self.step_index else np.zeros_like(self.u)
            uk = u_now + rate0 * dtc  # predictor: extrapolate the last rate
            omega = self.relax
            r_old = None
            while True:
                rec, F = self._dem(scene, m, u_now, (uk - u_now) / dtc)
                u_fem = self._fem(F)
                r = u_fem - uk
                nr = float(np.linalg.norm(r))
                scale = max(float(np.linalg.norm(u_fem)), 1e-9)
                resid = nr / scale
                if not np.isfinite(nr):
                    raise CouplingDivergence(f"coupling.scheme = 'implicit': non-finite displacement at coupling "
                                             f"step {self.step_index} (t = {scene.time_s:.4g} s)")
                if resid <= self.tol or nr < 1e-12:
                    break
                if it >= self.max_iter:
                    # the DEM force is not a smooth function of the wall position below its
                    # noise level: keep the last iterate, count the step, report it
                    self.not_converged += 1
                    break
                if r_old is not None:
                    dr = (r - r_old).ravel()
                    den = float(dr @ dr)
                    if den > 0:
                        omega = -omega * float(r_old.ravel() @ dr) / den
                r_old = r
                uk = uk + omega * r
                scene.restore(snap)
                it += 1
            u_new = uk
            if self._implicit_left > 0:
                self._implicit_left -= 1   # the fallback's stretch; then explicit again
                if self._implicit_left == 0:
                    self._grow, self._last_change, self._over = 0, None, 0
        self.iterations_total += it
        self.u_prev = self.u
        self.u = u_new
        self.step_index += 1
        self.last_F = F
        self._record(scene, rec, F, resid, it, implicit_now)
        return rec

    OVER_STEPS = 3   # explicit: this many steps in a row whose correction exceeds the answer is divergence

    def _check_explicit(self, u_new, u0, scene, resid=0.0, correction_m=0.0):
        umax = float(np.abs(u_new).max()) if u_new.size else 0.0
        change = u_new - u0
        where = f"coupling step {self.step_index} (t = {scene.time_s:.4g} s)"
        hint = "use coupling.scheme = \"implicit\" or a smaller coupling.relaxation"
        if not np.isfinite(umax):
            raise CouplingDivergence(f"coupling.scheme = 'explicit' diverged at {where}: non-finite displacement; {hint}")
        if umax > self.max_u:
            raise CouplingDivergence(f"coupling.scheme = 'explicit' diverged at {where}: elastic displacement "
                                     f"{umax * 1e3:.3g} mm exceeds coupling.max_displacement_m = {self.max_u}; {hint}")
        if self._last_change is not None:
            a = float(np.linalg.norm(change))
            b = float(np.linalg.norm(self._last_change))
            flips = float(change.ravel() @ self._last_change.ravel()) < 0
            self._grow = self._grow + 1 if (flips and a > 1.5 * b and a > 1e-7) else 0
            if self._grow >= 4:
                raise CouplingDivergence(f"coupling.scheme = 'explicit' diverged at {where}: the displacement "
                                         f"change grows and flips sign every step; {hint}")
        self._last_change = change
        # a stable explicit step corrects the last FEM answer by a fraction of itself: a
        # correction above the answer (relative residual > 1, and above 1 micrometre) three
        # steps running is an iteration that does not converge (the stable coupled-rotation
        # runs, n_sub 25-400, never have more than two such steps in a row)
        self._over = self._over + 1 if (resid > 1.0 and correction_m > 1e-6) else 0
        if self._over >= self.OVER_STEPS:
            raise CouplingDivergence(f"coupling.scheme = 'explicit' diverged at {where}: the correction exceeded the "
                                     f"displacement itself {self._over} steps running (residual {resid:.3g}); {hint}")

    def _record(self, scene, rec, F, resid, it, implicit=False):
        R = scene.wall_R[self.wall]
        X = self.vm.points[self.nodes]
        force_body = F.sum(axis=0)
        # the DEM applied F on the wall as it was, X + u: that moment equals the DEM torque
        moment_body = np.cross(X + self.u_applied + 0.5 * self.du_applied * self.dt_applied, F).sum(axis=0)
        # the last DEM step exactly: its barycentric vertex forces at the vertices where they
        # acted, about the pivot where it was (it moved by v dt after the step)
        sl = scene.wall_vertex_slice(self.wall)
        fv = scene.vertex_forces()[sl]
        # (Scene.run placed xv for the next step: undo one step of translation and elastic rate;
        # exact while the wall does not turn, which is when the test uses it)
        p_old = scene.wall_p[self.wall] - scene.wall_v[self.wall] * scene.dt
        x_old = scene.xv[sl] - scene.wall_v[self.wall] * scene.dt - (scene.du[sl] @ R.T) * scene.dt
        step_check = (fv.sum(axis=0), np.cross(x_old - p_old, fv).sum(axis=0),
                      rec.wall_force_N[-1, self.wall].copy(), rec.wall_torque_Nm[-1, self.wall].copy())
        # the FEM (small strain) balances F about the reference geometry: the foot top's
        # reaction moment about its centre (body frame); the difference is O(u F)
        top = self.vm.points[np.unique(self.vm.surfaces["foot_top"])].mean(axis=0)
        moment_top = np.cross(X - top, F).sum(axis=0)
        tips = self.tip_deflection()
        self.rows.append({
            "time_s": float(scene.time_s), "iterations": it, "implicit": bool(implicit), "wall_R": R.copy(), "step_check": step_check, "coupling_residual": resid,
            "dem_force_N": rec.wall_force_N[:, self.wall].mean(axis=0),
            "dem_torque_Nm": rec.wall_torque_Nm[:, self.wall].mean(axis=0),
            "fem_force_N": R @ force_body, "fem_moment_Nm": R @ moment_body,
            "tip_m": tips, "max_u_m": float(np.abs(self.u).max()),
            # the foot proxy's top carries what the infill puts on the studs (quasi-static
            # equilibrium, checked in tests/test_fem.py): reaction = -(applied), body frame
            "foot_force_N": -force_body, "foot_moment_Nm": -moment_top,
        })
        if scene.time_s + 1e-12 >= self._next_field_t:
            self.fields.append(self.full_fields(F, scene.time_s))
            self._next_field_t = scene.time_s + self.field_interval_s

    _STATE = ("u", "u_prev", "rows", "fields", "_next_field_t", "motion_t0", "_grow", "_over", "_last_change", "step_index", "solve_s",
              "dem_s", "iterations_total", "not_converged", "last_F", "fallbacks", "_implicit_left", "snapshot_s",
              "loop_gains", "_gain_due")

    def state(self):
        return {k: getattr(self, k, None) for k in self._STATE}

    def load_state(self, state):
        for k, v in state.items():
            setattr(self, k, v)

    def tip_deflection(self, u: np.ndarray | None = None) -> np.ndarray:
        """Mean displacement (3 studs, 3) [m] of each stud's tip-face vertices
        (:meth:`fem.model.ElasticModel.tip_nodes`) in the surface displacement ``u`` (one row per
        coupled node; default: the driver's current one)."""
        if not hasattr(self, "_tip_local"):
            self._tip_local = [np.searchsorted(self.nodes, self.model.tip_nodes(k)) for k in range(3)]
        u = self.u if u is None else u
        return np.array([u[t].mean(axis=0) for t in self._tip_local])

    def full_fields(self, F, t):
        """Full FEM solve for the fields at an output time: peak von Mises per region."""
        t0 = time.perf_counter()
        u = self.model.solve(F)
        fl = self.model.fields(u)
        self.solve_s += time.perf_counter() - t0
        return {"time_s": float(t), "peak_von_mises_Pa": fl["peak_von_mises_Pa"], "u": u}

    # ---------------------------------------------------------------- outputs
    def finish(self, summary: dict) -> dict:
        """The coupling's keys in ``summary['coupling']``; outputs coupling.csv (per coupling
        step), fem_fields.csv (peak von Mises per region at the field interval) and
        fem_displacement.npz (the nodal displacement fields)."""
        summary["coupling"] = {"scheme": self.scheme, "n_sub": self.n_sub, "relaxation": self.relax,
                               "mesh_s": self.mesh_s}
        if self.scheme == "rigid" or not self.rows:
            return {}
        rows = self.rows
        t0 = self.motion_t0 or 0.0  # the motion's clock, as timeseries.csv's
        cols = {"time_s": np.array([r["time_s"] for r in rows]) - t0,
                "iterations": np.array([r["iterations"] for r in rows]),
                "coupling_residual": np.array([r["coupling_residual"] for r in rows]),
                "implicit": np.array([int(r.get("implicit", self.scheme == "implicit")) for r in rows]),
                "max_elastic_displacement_mm": np.array([r["max_u_m"] for r in rows]) * 1e3}
        tips = np.array([r["tip_m"] for r in rows])  # (n, 3, 3)
        for k in range(3):
            for c, ax in enumerate("xyz"):
                cols[f"tip_{k}_{ax}_mm"] = tips[:, k, c] * 1e3
        ff = np.array([r["foot_force_N"] for r in rows])
        fm = np.array([r["foot_moment_Nm"] for r in rows])
        for c, ax in enumerate("xyz"):
            cols[f"foot_force_{ax}_N"] = ff[:, c]
        for c, ax in enumerate("xyz"):
            cols[f"foot_moment_{ax}_Nmm"] = fm[:, c] * 1e3
        regions = sorted(self.fields[0]["peak_von_mises_Pa"]) if self.fields else []
        fc = {"time_s": np.array([f["time_s"] for f in self.fields]) - t0}
        for r in regions:
            fc[f"peak_von_mises_{r}_MPa"] = np.array([f["peak_von_mises_Pa"][r] for f in self.fields]) * 1e-6
        files = {"coupling.csv": cols, "fem_fields.csv": fc}
        if self.fields:
            files["fem_displacement.npz"] = {"time_s": fc["time_s"], "u": np.array([f["u"] for f in self.fields])}
        tipmag = np.linalg.norm(tips, axis=2)
        peak = {r: float(fc[f"peak_von_mises_{r}_MPa"].max()) for r in regions}
        summary["coupling"].update({
            "coupling_steps": len(rows), "iterations_mean": float(cols["iterations"].mean()),
            "residual_max": float(cols["coupling_residual"].max()),
            "steps_not_converged": self.not_converged,
            "fallbacks": self.fallbacks, "implicit_steps": int(cols["implicit"].sum()),
            "loop_gain": [{**g, "time_s": g["time_s"] - t0} for g in self.loop_gains],
            "max_tip_deflection_mm": float(tipmag.max() * 1e3),
            "average_tip_deflection_mm": float(tipmag.mean() * 1e3),
            "peak_von_mises_MPa": peak,
            "max_foot_force_N": float(np.linalg.norm(ff, axis=1).max()),
            "max_foot_moment_z_Nmm": float(np.abs(fm[:, 2]).max() * 1e3),
            "fem": self.model.summary() if self.model else None,
            "compliance_cached": getattr(self, "compliance_cached", None),
            "fem_setup_s": self.fem_setup_s, "fem_solve_s": self.solve_s, "dem_s": self.dem_s,
            "snapshot_s": self.snapshot_s,
        })
        return files
