"""The DEM scene: spheres, triangle-mesh walls, materials; the Python side of the engine.

Python holds the arrays and decides when to rebuild the neighbour lists; the compiled
:func:`dem.engine.advance` runs the steps in between (many per call).  No formulas here.

Wall kinds (one mechanism): every wall has a rigid pose (rotation R, translation t,
pivot p, linear velocity v, angular velocity w about p) and per-vertex elastic
displacements u (in the wall's body frame) with rates du; vertex positions are
R (X_ref + u) + t.  A kinematic wall (Yade's TranslationEngine / RotationEngine) sets
v and w; a deformable wall (the coupling) also sets u and du between calls.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from . import engine, neighbors, precompile
from .fibres import FWALL_LEN, empty_tuft_pairs, empty_wall_slots
from .contact_physics import WALL_RADIUS_FACTOR, material_table
from .materials import FrictMat, contact_stiffness, critical_time_step, rayleigh_time_step


@dataclass
class Records:
    """Per-step records of one :meth:`Scene.run`: time [s], force and torque on each wall
    (force [N], torque about the wall's pivot [N m], shape (steps, walls, 3)) and contact counts."""

    time_s: np.ndarray
    wall_force_N: np.ndarray
    wall_torque_Nm: np.ndarray
    contacts: np.ndarray


class EngineViews(NamedTuple):
    """The arguments of :func:`dem.engine.advance` but the step count and the records."""

    ctl: engine.Controls
    spheres: engine.Spheres
    mprop: np.ndarray
    walls: engine.Walls
    pairs: engine.Pairs
    slots: engine.WallSlots
    fibres: engine.FibreState


class TimeStepError(ValueError):
    """dt is above a contact's critical step."""


class StateError(ValueError):
    """A state (:meth:`Scene.from_state`) that does not fit this scene or this version."""


#: version of :meth:`Scene.to_state`'s layout; raised whenever a key changes meaning
STATE_FORMAT = 2
_STATE_SPHERES = ("pos", "vel", "angvel", "radius", "mat", "blocked", "lost")
_STATE_WALLS = ("wall_R", "wall_t", "wall_p", "wall_v", "wall_w", "u", "du")
_STATE_PAIRS = ("i", "j", "start", "c", "mr", "on")
_STATE_SLOTS = ("start", "tri", "fs", "mr", "n", "on")
_STATE_FSLOTS = ("seg", "sph", "fs", "mr", "n", "on")
#: the fibre slots in the order :func:`dem.fibres.fibre_step` takes them
_FIBRE_SLOT_FIELDS = ("seg", "sph", "fs", "mr", "n", "on", "valid", "f", "t", "tuft_start", "sph_start", "sph_slot",
                      "x_build", "extra", "extra_ids")


#: the contact-history arrays a list rebuild carries over: (trailing shape, dtype) of each
_PAIR_HISTORY = (((8,), np.float64), ((3,), np.float64), ((), np.uint8))  # c, mr, on
_SLOT_HISTORY = (((3,), np.float64), ((3,), np.float64), ((3,), np.float64), ((), np.uint8))  # fs, mr, n, on


class _SpareHistory:
    """A second set of contact-history arrays per list kind, used in turn with the set the
    current lists hold: a rebuild carries the history from the current set into the spare one,
    and the current set becomes the spare.  So a rebuild of lists that keep about their size
    allocates nothing: fresh arrays are paged in by the OS on first touch (a minor fault per
    4 kB page), which was two thirds of the pair history carry on a falling 100k-sphere bed
    (``benchmarks/bench_rebuild.py``).  The spare rows hold stale values: the carry writes
    every row it hands out."""

    def __init__(self):
        self._sets = {}

    def take(self, kind: str, rows: int, layout) -> tuple:
        """Views of the first ``rows`` rows of the spare set of ``kind`` (``layout``: the
        arrays' trailing shapes and dtypes), grown by a quarter when short."""
        bufs = self._sets.pop(kind, None)
        if bufs is None or bufs[0].shape[0] < rows or any(
                b.shape[1:] != shp or b.dtype != dt for b, (shp, dt) in zip(bufs, layout)):
            cap = rows + rows // 4 + 64
            bufs = tuple(np.empty((cap,) + shp, dtype=dt) for shp, dt in layout)
        return tuple(b[:rows] for b in bufs)

    def give(self, kind: str, arrays):
        """The arrays the lists no longer use: the next :meth:`take` of ``kind`` writes into
        them (or into the whole buffer they are a leading view of)."""
        bufs = tuple(a.base if a.base is not None and a.base.ndim == a.ndim and a.base.flags.c_contiguous
                     and a.base.dtype == a.dtype else a for a in arrays)
        if all(b.flags.c_contiguous and b.shape[0] == bufs[0].shape[0] for b in bufs):
            self._sets[kind] = bufs


class Scene:
    """Spheres and walls.  SI units throughout.

    ``gravity_m_s2``: gravity vector; ``damping``: Cundall's non-viscous damping
    coefficient (Yade NewtonIntegrator.damping, 0.2 in the thesis); ``skin_fraction``:
    Verlet skin as a fraction of the spheres' mean radius.
    """

    def __init__(self, gravity_m_s2=(0.0, 0.0, -9.81), damping: float = 0.2, skin_fraction: float = 0.3):
        self.gravity = np.asarray(gravity_m_s2, dtype=np.float64)
        if not 0.0 <= damping < 1.0:
            raise ValueError(f"damping must lie in [0, 1), got {damping}")
        self.damping = float(damping)
        self.skin_fraction = float(skin_fraction)
        self.materials: list[FrictMat] = []
        self.pair_friction_deg: dict[tuple[int, int], float] = {}  # (m1, m2) -> angle [deg] (set_pair_friction)
        self.time_s = 0.0
        self.step_count = 0
        self.dt: float | None = None
        self.n_rebuilds = 0
        #: fibre nodes beyond their lists' reach within a step (:class:`dem.engine.FibreState`
        #: ``escapes``): node sub-steps that scanned every wall triangle, steps with any, node
        #: sub-steps beyond the sphere-segment lists' reach, sphere contact sub-steps found outside
        #: those lists and acted on, such contacts left out
        self.fibre_escapes = np.zeros(5, np.int64)
        #: wall time spent building neighbour lists [s] (benchmarks report it apart)
        self.rebuild_time_s = 0.0
        # spheres
        self.pos = np.zeros((0, 3))
        self.vel = np.zeros((0, 3))
        self.angvel = np.zeros((0, 3))
        self.radius = np.zeros(0)
        self.mat = np.zeros(0, dtype=np.int64)
        self.blocked = np.zeros(0, dtype=np.int64)
        #: each sphere's density factor (1: its material's density): mass and rotational
        #: inertia together, as density scaling does (:meth:`scale_density`)
        self.mass_scale = np.zeros(0)
        # walls
        self.wall_names: list[str] = []
        self._wall_meshes = []
        self.wall_mat = np.zeros(0, dtype=np.int64)
        self.wall_R = np.zeros((0, 3, 3))
        self.wall_t = np.zeros((0, 3))
        self.wall_p = np.zeros((0, 3))
        self.wall_v = np.zeros((0, 3))
        self.wall_w = np.zeros((0, 3))
        self._walls_dirty = True
        self._lists_ok = False
        self._spare = _SpareHistory()
        #: optional (lo, hi) box [m]: a sphere found outside it is frozen and counted lost
        self.domain = None
        #: grass (dem.fibres.FibreSet) or None; fibre sub-steps per DEM step (set with dt)
        self.fibres = None
        self.fibre_substeps = 1
        self.max_fibre_substeps = 2000
        self.lost = np.zeros(0, dtype=bool)

    # ---------------------------------------------------------------- building
    def add_material(self, m: FrictMat) -> int:
        self.materials.append(m)
        return len(self.materials) - 1

    def set_pair_friction(self, m1: int, m2: int, friction_deg: float):
        """The friction angle [deg] of contacts between materials m1 and m2, in place of the
        smaller of their own (:func:`dem.contact_physics.mixed_friction`)."""
        if not (0 <= m1 < len(self.materials) and 0 <= m2 < len(self.materials)):
            raise ValueError(f"unknown material id {m1} or {m2}")
        if not 0.0 <= friction_deg < 90.0:
            raise ValueError(f"pair friction angle {friction_deg} deg: must be in [0, 90)")
        self.pair_friction_deg[(min(m1, m2), max(m1, m2))] = float(friction_deg)

    def add_spheres(self, pos, radius, material: int = 0, vel=None, blocked: int = 0) -> np.ndarray:
        """Add spheres; returns their ids.  ``blocked``: Yade-style DOF mask (see dem.engine.BLOCK_*)."""
        pos = np.atleast_2d(np.asarray(pos, dtype=np.float64))
        n = len(pos)
        radius = np.broadcast_to(np.asarray(radius, dtype=np.float64), (n,)).copy()
        if np.any(radius <= 0):
            raise ValueError("sphere radius must be > 0")
        if not 0 <= material < len(self.materials):
            raise ValueError(f"unknown material id {material}")
        ids = np.arange(len(self.pos), len(self.pos) + n)
        scale = self._mass_scale_or_ones()  # the spheres there so far (before the arrays grow)
        self.pos = np.vstack([self.pos, pos])
        v = np.zeros((n, 3)) if vel is None else np.broadcast_to(np.asarray(vel, float), (n, 3))
        self.vel = np.vstack([self.vel, v])
        self.angvel = np.vstack([self.angvel, np.zeros((n, 3))])
        self.radius = np.concatenate([self.radius, radius])
        self.mat = np.concatenate([self.mat, np.full(n, material, dtype=np.int64)])
        self.blocked = np.concatenate([self.blocked, np.full(n, blocked, dtype=np.int64)])
        self.lost = np.concatenate([self.lost, np.zeros(n, dtype=bool)])
        self.mass_scale = np.concatenate([scale, np.ones(n)])
        self._lists_ok = False
        return ids

    def _mass_scale_or_ones(self) -> np.ndarray:
        ms = getattr(self, "mass_scale", None)
        return ms if ms is not None and len(ms) == len(self.radius) else np.ones(len(self.radius))

    def scale_density(self, factors) -> None:
        """Multiply each sphere's density by ``factors`` (one per sphere, > 0): its mass and
        rotational inertia together, its contact stiffness unchanged, so its Rayleigh and
        critical time steps grow as sqrt(factor) (fines mass scaling: the time step then
        follows the larger grains; a physics approximation that an ensemble study must show
        harmless).  Gravity acts on the scaled mass, as with any density."""
        f = np.broadcast_to(np.asarray(factors, dtype=np.float64), (self.n_spheres,))
        if np.any(~np.isfinite(f)) or np.any(f <= 0):
            raise ValueError("density factors must be finite and > 0")
        self.mass_scale = self._mass_scale_or_ones() * f

    def remove_spheres(self, mask):
        """Remove the spheres where ``mask`` is True.  The contacts among the spheres kept and
        with the walls keep their history (shear force, rolling moment), renumbered, so that a
        resting packing stays at rest: only the removed spheres' contacts end."""
        keep = ~np.asarray(mask, dtype=bool)
        n_old = len(self.radius)
        new_id = np.cumsum(keep) - 1
        n_new = int(keep.sum())
        old = getattr(self, "_pairs", None)
        if old is not None and old["start"].shape[0] == n_old + 1:
            # pairs both of whose spheres stay, in their order: rows (by i) and j within a row stay
            # sorted, since the renumbering keeps the order of the ids
            pk = keep[old["i"]] & keep[old["j"]]
            i2 = new_id[old["i"][pk]]
            self._pairs = dict(i=i2, j=new_id[old["j"][pk]], start=_csr_start(i2, n_new), c=old["c"][pk],
                               mr=old["mr"][pk], on=old["on"][pk])
        else:
            self._pairs = None
        oldw = getattr(self, "_slots", None)
        if oldw is not None and oldw["start"].shape[0] == n_old + 1:
            owner = np.repeat(np.arange(n_old), np.diff(oldw["start"]))
            sk = keep[owner]
            self._slots = dict(start=_csr_start(new_id[owner[sk]], n_new), tri=oldw["tri"][sk], fs=oldw["fs"][sk],
                               mr=oldw["mr"][sk], n=oldw["n"][sk], on=oldw["on"][sk])
        else:
            self._slots = None
        self.mass_scale = self._mass_scale_or_ones()
        for a in ("pos", "vel", "angvel", "radius", "mat", "blocked", "lost", "mass_scale"):
            setattr(self, a, np.ascontiguousarray(getattr(self, a)[keep]))
        self._lists_ok = False
        if self._pairs is not None and self._slots is not None:
            # complete lists at once (the contact queries read them before the next step), the
            # histories kept above carried over
            self._rebuild()

    @property
    def n_spheres(self) -> int:
        return len(self.radius)

    @property
    def mass(self) -> np.ndarray:
        rho = np.array([m.density_kg_m3 for m in self.materials])[self.mat]
        # x 1.0 is exact: an unscaled scene's masses are the bits they always were
        return 4.0 / 3.0 * math.pi * self.radius**3 * rho * self._mass_scale_or_ones()

    @property
    def inertia(self) -> np.ndarray:
        return 0.4 * self.mass * self.radius**2

    def add_wall(self, mesh, material: int, name: str = "", pivot=(0.0, 0.0, 0.0)) -> int:
        """Add a triangle-mesh wall (``geometry.mesh.SurfaceMesh``, points in m); returns its id.
        ``pivot``: the point its angular velocity turns about and its torque is taken about."""
        if not 0 <= material < len(self.materials):
            raise ValueError(f"unknown material id {material}")
        self._wall_meshes.append((np.array(mesh.points, dtype=np.float64), np.array(mesh.triangles, dtype=np.int64)))
        self.wall_names.append(name or f"wall_{len(self.wall_names)}")
        self.wall_mat = np.append(self.wall_mat, material)
        self.wall_R = np.concatenate([self.wall_R, np.eye(3)[None]])
        self.wall_t = np.vstack([self.wall_t, np.zeros(3)])
        self.wall_p = np.vstack([self.wall_p, np.asarray(pivot, dtype=np.float64)])
        self.wall_v = np.vstack([self.wall_v, np.zeros(3)])
        self.wall_w = np.vstack([self.wall_w, np.zeros(3)])
        self._walls_dirty = True
        self._lists_ok = False
        return len(self.wall_names) - 1

    def add_fibres(self, fibres, max_substeps: int = 2000):
        """Add the grass (a :class:`dem.fibres.FibreSet` whose ``material`` is a material id of
        this scene).  ``max_substeps``: the most fibre sub-steps per DEM step accepted."""
        if not 0 <= fibres.material < len(self.materials):
            raise ValueError(f"unknown fibre material id {fibres.material}")
        if self.fibres is not None:
            raise ValueError("the scene has fibres already (one FibreSet per scene)")
        self.fibres = fibres
        self.max_fibre_substeps = int(max_substeps)
        self._lists_ok = False

    def fibre_contact_stiffness(self) -> float:
        """Contact stiffness a fibre node may carry [N/m]: the stiffest node-wall contact
        (radius r_fibre on both sides) plus two of the stiffest sphere-fibre contacts."""
        f = self.fibres
        mf = self.materials[f.material]
        best = 0.0
        rf = f.spec.radius_m
        kw = 0.0
        for w in np.unique(self.wall_mat):
            mw = self.materials[w]
            kn, _ = contact_stiffness(mf.young_Pa, rf, mf.poisson, mw.young_Pa, rf, mw.poisson)
            kw = max(kw, kn)
        for k in np.unique(self.mat):
            mk = self.materials[k]
            r = float(self.radius[self.mat == k].max())
            kn, _ = contact_stiffness(mk.young_Pa, r, mk.poisson, mf.young_Pa, rf, mf.poisson)
            best = max(best, kn)
        return kw + 2.0 * best

    def set_wall_motion(self, wall: int, velocity_m_s=(0.0, 0.0, 0.0), angular_velocity_rad_s=(0.0, 0.0, 0.0)):
        """Prescribed rigid motion from now on: pivot velocity and angular velocity about the pivot."""
        self.wall_v[wall] = velocity_m_s
        self.wall_w[wall] = angular_velocity_rad_s

    def wall_pose(self, wall: int):
        """(R, t, pivot) of a wall: vertex = R X_ref + t."""
        return self.wall_R[wall].copy(), self.wall_t[wall].copy(), self.wall_p[wall].copy()

    def move_wall(self, wall: int, shift_m):
        """Translate a wall (and its pivot) instantly by ``shift_m`` (set-up, not dynamics)."""
        self.wall_t[wall] += shift_m
        self.wall_p[wall] += shift_m
        self._lists_ok = False

    def _build_walls(self):
        pts, tris, vw, tw = [], [], [], []
        off = 0
        for w, (p, t) in enumerate(self._wall_meshes):
            pts.append(p)
            tris.append(t + off)
            vw.append(np.full(len(p), w))
            tw.append(np.full(len(t), w))
            off += len(p)
        if pts:
            self.Xref = np.ascontiguousarray(np.vstack(pts))
            self.tris = np.ascontiguousarray(np.vstack(tris))
            self.vwall = np.concatenate(vw).astype(np.int64)
            self.twall = np.concatenate(tw).astype(np.int64)
        else:
            self.Xref = np.zeros((0, 3))
            self.tris = np.zeros((0, 3), dtype=np.int64)
            self.vwall = np.zeros(0, dtype=np.int64)
            self.twall = np.zeros(0, dtype=np.int64)
        nv = len(self.Xref)
        self.u = np.zeros((nv, 3))
        self.du = np.zeros((nv, 3))
        self.xv = np.zeros((nv, 3))
        self.vv = np.zeros((nv, 3))
        self.place_wall_vertices()
        self._walls_dirty = False

    def wall_vertex_slice(self, wall: int) -> slice:
        """Rows of the global vertex arrays (``xv``, ``u``) that belong to ``wall``."""
        if self._walls_dirty:
            self._build_walls()
        idx = np.nonzero(self.vwall == wall)[0]
        return slice(int(idx[0]), int(idx[-1]) + 1)

    def set_wall_displacement(self, wall: int, u_m, du_m_s=None):
        """Elastic vertex displacement of a wall in its body frame (and its rate)."""
        sl = self.wall_vertex_slice(wall)
        self.u[sl] = u_m
        self.du[sl] = 0.0 if du_m_s is None else du_m_s

    def place_wall_vertices(self):
        """Place every wall vertex (``xv``) and its velocity (``vv``) at the walls' current pose."""
        X = self.Xref + self.u
        for w in range(len(self.wall_names)):
            m = self.vwall == w
            self.xv[m] = X[m] @ self.wall_R[w].T + self.wall_t[w]
            r = self.xv[m] - self.wall_p[w]
            self.vv[m] = self.wall_v[w] + np.cross(self.wall_w[w], r) + self.du[m] @ self.wall_R[w].T

    def wall_triangles(self, wall: int) -> np.ndarray:
        """Triangles of a wall (indices into its own vertices, :meth:`wall_vertices`)."""
        return self._wall_meshes[wall][1].copy()

    def wall_reference_points(self, wall: int) -> np.ndarray:
        """A wall's vertices in its body frame [m] (vertex = R (X_ref + u) + t, :meth:`wall_pose`)."""
        return self._wall_meshes[wall][0].copy()

    def wall_elastic_offsets(self, wall: int) -> tuple[np.ndarray, np.ndarray]:
        """A wall's elastic vertex displacements [m] and their rates [m/s], body frame."""
        sl = self.wall_vertex_slice(wall)
        return self.u[sl].copy(), self.du[sl].copy()

    def wall_vertices(self, wall: int) -> np.ndarray:
        """Current vertex positions of a wall [m]."""
        if self._walls_dirty:
            self._build_walls()
        self.place_wall_vertices()
        return self.xv[self.wall_vertex_slice(wall)].copy()

    # ---------------------------------------------------------------- time step
    def material_table(self) -> np.ndarray:
        """The materials as the kernels take them (:func:`dem.contact_physics.material_table`)."""
        return material_table(self.materials, self.pair_friction_deg)

    def engine_views(self, accumulate_vertex_forces: bool = False) -> EngineViews:
        """The scene's arrays as the compiled kernels take them (:mod:`dem.engine`'s
        structures; views, not copies: a kernel called on them advances this scene), with
        the neighbour lists built.  For benchmarks and tests that call a phase alone;
        :meth:`run` is the way to advance a scene."""
        if self.dt is None:
            raise ValueError("set the time step first (Scene.set_time_step)")
        if self._walls_dirty:
            self._build_walls()
            self._lists_ok = False
        if not self._lists_ok:
            self._rebuild()
        self._ensure_force_arrays()
        ctl = engine.Controls(float(self.dt), self.gravity, float(self.damping), float(self.skin),
                              bool(accumulate_vertex_forces))
        return self._views(ctl, self.mass, self.inertia, self.material_table(), *self._fibre_args())

    def _views(self, ctl, mass, inertia, mprop, fib, fib_par) -> EngineViews:
        return EngineViews(
            ctl, engine.Spheres(self.pos, self.vel, self.angvel, self.radius, mass, inertia, self.mat, self.blocked,
                                self.pos_build, self.sphere_force, self.sphere_torque),
            mprop,
            engine.Walls(self.Xref, self.u, self.du, self.vwall, self.xv, self.vv, self.xv_build, self.tris,
                         self.twall, self.wall_mat, self.wall_R, self.wall_t, self.wall_p, self.wall_v, self.wall_w),
            engine.Pairs(*(self._pairs[f] for f in engine.Pairs._fields)),
            engine.WallSlots(*(self._slots[f] for f in engine.WallSlots._fields)),
            engine.FibreState(fib, fib_par, tuple(self._fslots[f] for f in _FIBRE_SLOT_FIELDS), self._fwall,
                              self._ftuft, self.fibre_escapes))

    def _ensure_force_arrays(self):
        if getattr(self, "vertex_force_sum", None) is None or len(self.vertex_force_sum) != len(self.xv):
            self.vertex_force_sum = np.zeros_like(self.xv)
        self.sphere_force = getattr(self, "sphere_force", None)
        if self.sphere_force is None or len(self.sphere_force) != self.n_spheres:
            self.sphere_force = np.zeros((self.n_spheres, 3))
            self.sphere_torque = np.zeros((self.n_spheres, 3))

    def rayleigh_time_step(self) -> float:
        """Yade's RayleighWaveTimeStep over the spheres [s] (a sphere's density with its
        :attr:`mass_scale`)."""
        rho = np.array([m.density_kg_m3 for m in self.materials])[self.mat] * self._mass_scale_or_ones()
        E = np.array([m.young_Pa for m in self.materials])[self.mat]
        nu = np.array([m.poisson for m in self.materials])[self.mat]
        return rayleigh_time_step(self.radius, rho, E, nu)

    def critical_time_step(self):
        """(dt_crit [s], description) of the stiffest single contact present: for each sphere
        material and size extreme, against spheres and each wall material."""
        best = (math.inf, "")
        m = self.mass
        inertia = self.inertia
        for k in np.unique(self.mat):
            sel = np.nonzero(self.mat == k)[0]
            i = sel[np.argmin(m[sel])]
            mk = self.materials[k]
            r = self.radius[i]
            # sphere-sphere against itself (reduced mass m/2)
            kn, ks = contact_stiffness(mk.young_Pa, r, mk.poisson, mk.young_Pa, r, mk.poisson)
            dt = critical_time_step(m[i] / 2.0, inertia[i] / 2.0, r, kn, ks)
            if self.n_spheres > 1 and dt < best[0]:
                best = (dt, f"sphere {i} (radius {r:.4g} m, material {mk.name or k}) against a sphere")
            if self.fibres is not None:
                f = self.fibres
                mf = self.materials[f.material]
                kn, ks = contact_stiffness(mk.young_Pa, r, mk.poisson, mf.young_Pa, f.spec.radius_m, mf.poisson)
                dt = critical_time_step(m[i], inertia[i], r, kn, ks)
                if dt < best[0]:
                    best = (dt, f"sphere {i} (radius {r:.4g} m, material {mk.name or k}) against a fibre")
            for w in range(len(self.wall_names)):
                mw = self.materials[self.wall_mat[w]]
                kn, ks = contact_stiffness(mk.young_Pa, r, mk.poisson, mw.young_Pa, WALL_RADIUS_FACTOR * r, mw.poisson)
                dt = critical_time_step(m[i], inertia[i], r, kn, ks)
                if dt < best[0]:
                    best = (dt, f"sphere {i} (radius {r:.4g} m, material {mk.name or k}) against wall "
                                f"'{self.wall_names[w]}'")
        return best

    def set_time_step(self, dt: float):
        """Set dt [s]; refuses a dt above the critical step of a contact present."""
        crit, who = self.critical_time_step()
        if dt > crit:
            raise TimeStepError(f"time step {dt:.4g} s is above the critical step {crit:.4g} s of {who}; "
                                f"largest safe dt is {crit:.4g} s")
        if self.fibres is not None:
            from .fibres import substeps_needed
            h = self.fibres.critical_substep(self.fibre_contact_stiffness())
            n = substeps_needed(dt, h)
            if n > self.max_fibre_substeps:
                raise TimeStepError(
                    f"the fibres need {n} sub-steps per DEM step of {dt:.4g} s (critical fibre step "
                    f"{h:.4g} s), above the limit of {self.max_fibre_substeps}: raise the fibre density or "
                    f"the segment length, stiffen less, or raise the sub-step limit")
            self.fibre_substeps = n
        self.dt = float(dt)

    # ---------------------------------------------------------------- lists
    @property
    def skin(self) -> float:
        if not self.n_spheres:  # bare fibres: the fibre radius sets the scale
            return self.skin_fraction * (self.fibres.spec.radius_m if self.fibres is not None else 1e-3)
        # of the mean radius, not the smallest: with a sieve curve's grains (0.5-3.5 mm) a skin
        # of 0.3 r_min had the lists rebuilt every 15 steps, a quarter of the run's time; a skin
        # near 0.3 of the mean (0.45 mm there) made them last 3x longer for ~5 % more pair work,
        # with the same time series to the last printed digit (docs/performance.md)
        return self.skin_fraction * float(self.radius.mean())

    def _freeze_escaped(self):
        """Spheres that left :attr:`domain` are frozen (all DOFs blocked, at rest) and counted in
        :attr:`lost`; they can no longer trigger list rebuilds or stretch the grid."""
        if self.domain is None:
            return
        lo, hi = self.domain
        out = np.any((self.pos < lo) | (self.pos > hi), axis=1) & ~self.lost
        if out.any():
            self.lost |= out
            self.blocked[out] = engine.BLOCK_ALL
            self.vel[out] = 0.0
            self.angvel[out] = 0.0

    @property
    def n_lost(self) -> int:
        return int(self.lost.sum())

    def invalidate_lists(self):
        """The neighbour lists no longer hold (e.g. radii changed in place): :meth:`run`
        rebuilds them before its first step."""
        self._lists_ok = False

    def rebuild_lists(self):
        """Rebuild the neighbour lists now (the contact history carries over); :meth:`run`
        does it by itself whenever the Verlet criterion asks."""
        self._rebuild()

    def _rebuild(self):
        t_start = time.perf_counter()
        self._freeze_escaped()
        if self._walls_dirty:
            self._build_walls()
        self.place_wall_vertices()
        n = self.n_spheres
        skin = self.skin
        if n == 0:  # bare fibres: a one-cell grid over nothing
            lo, cell, dims = np.zeros(3), 1.0, np.ones(3, dtype=np.int64)
        else:
            lo, cell, dims = neighbors.grid_for(self.pos, self.radius, skin)
        pi, pj, pstart = neighbors.build_pairs(self.pos, self.radius, skin, lo, cell, dims)
        old = getattr(self, "_pairs", None)
        rolling = any(m.rolling_friction > 0 for m in self.materials)
        if old is not None and old["start"].shape[0] == n + 1:
            pc, mr, on = self._spare.take("pairs", len(pj), _PAIR_HISTORY)
            neighbors.carry_pair_history(n, pstart, pj, old["start"], old["j"], old["c"], old["mr"], old["on"],
                                         pc, mr, on, rolling)
            self._spare.give("pairs", (old["c"], old["mr"], old["on"]))
        else:
            m = len(pi)
            pc, mr, on = np.zeros((m, 8)), np.zeros((m, 3)), np.zeros(m, np.uint8)
        tr_start, tr_pair = neighbors.build_transpose(n, pj)
        # c: per pair (shear force (3), normal (3), normal force, overlap), see
        # engine._pair_force; pair_forces() gives the forces
        self._pairs = dict(i=pi, j=pj, start=pstart, c=pc, mr=mr, on=on, tr_start=tr_start, tr_pair=tr_pair)
        if len(self.tris) and n:
            reach = float(self.radius.max()) + skin
            ws_start, ws_tri = neighbors.build_wall_slots(self.pos, self.radius, skin, self.xv, self.tris,
                                                          lo, cell, dims, reach)
        else:
            ws_start, ws_tri = np.zeros(n + 1, dtype=np.int64), np.zeros(0, dtype=np.int64)
        oldw = getattr(self, "_slots", None)
        if oldw is not None and oldw["start"].shape[0] == n + 1:
            wfs, wmr, wn, won = self._spare.take("slots", len(ws_tri), _SLOT_HISTORY)
            neighbors.carry_history(n, ws_start, ws_tri, oldw["start"], oldw["tri"], oldw["fs"], oldw["mr"],
                                    oldw["n"], oldw["on"], wfs, wmr, wn, won, rolling)
            self._spare.give("slots", (oldw["fs"], oldw["mr"], oldw["n"], oldw["on"]))
        else:
            s = len(ws_tri)
            wfs, wmr, wn, won = np.zeros((s, 3)), np.zeros((s, 3)), np.zeros((s, 3)), np.zeros(s, np.uint8)
        s = len(ws_tri)
        self._slots = dict(start=ws_start, tri=ws_tri, fs=wfs, mr=wmr, n=wn, on=won,
                           q=np.zeros((s, 6)), d=np.zeros(s), feat=np.zeros(s, np.int64),
                           k=np.zeros((s, 2), np.int64), valid=np.zeros(s, np.uint8), f=np.zeros((s, 3)))
        self._rebuild_fibre_slots(skin)
        self.pos_build = self.pos.copy()
        self.xv_build = self.xv.copy()
        self._lists_ok = True
        self.n_rebuilds += 1
        self.rebuild_time_s += time.perf_counter() - t_start

    def _rebuild_fibre_slots(self, skin):
        from . import fibres as fb
        f = self.fibres
        n = self.n_spheres
        if f is None:
            self._fslots = _empty_fibre_slots(n)
            self._fwall = fb.empty_wall_slots(0, len(self.wall_names))
            self._ftuft = fb.empty_tuft_pairs()
            return
        rf = f.spec.radius_m
        reach = (float(self.radius.max()) if n else 0.0) + rf + skin
        lo, cell, dims, cstart, citems = fb.bin_segments(f.x, f.seg_a, f.seg_b, reach)
        seg, sph, tstart = fb.build_fibre_slots(self.pos, self.radius, skin, f.x, f.seg_a, f.seg_b, rf, f.seg_tuft,
                                                f.n_tufts, lo, cell, dims, cstart, citems)
        m = len(seg)
        fs, mr, nn, on = np.zeros((m, 3)), np.zeros((m, 3)), np.zeros((m, 3)), np.zeros(m, np.uint8)
        old = getattr(self, "_fslots", None)
        if old is not None and len(old["seg"]) and m:
            key_old = old["sph"] * f.n_segments + old["seg"]
            key_new = sph * f.n_segments + seg
            order = np.argsort(key_old)
            pos_ = np.searchsorted(key_old[order], key_new)
            pos_ = np.minimum(pos_, len(order) - 1)
            hit = key_old[order][pos_] == key_new
            src = order[pos_[hit]]
            keep = old["on"][src].astype(bool)
            dst = np.nonzero(hit)[0][keep]
            src = src[keep]
            fs[dst], mr[dst], nn[dst], on[dst] = old["fs"][src], old["mr"][src], old["n"][src], 1
        order = np.argsort(sph, kind="stable")
        sph_start = np.concatenate([[0], np.cumsum(np.bincount(sph, minlength=n))]).astype(np.int64)
        self._fslots = dict(seg=seg, sph=sph, fs=fs, mr=mr, n=nn, on=on, valid=np.zeros(m, np.int64),
                            f=np.zeros((m, 3)), t=np.zeros((m, 3)), tuft_start=tstart, sph_start=sph_start,
                            sph_slot=order.astype(np.int64), x_build=f.x.copy(), **_unlisted_rows(n, f.n_tufts))
        # node-wall candidates (the fibre nodes as spheres of radius rf), node CSR
        nn_ = len(f.x)
        nwall = len(self.wall_names)
        old_fw = getattr(self, "_fwall", None)
        seg_walls = f.wall_contact == "segments" and not f.rigid
        if len(self.tris) and not f.rigid:
            # with segment contacts the nodes' candidates reach half a segment further (0.55 of the
            # longest segment: room for its stretch), so that they hold every triangle within
            # rf + skin of a point between two nodes
            half = 0.55 * float(np.max(np.linalg.norm(f.x[f.seg_b] - f.x[f.seg_a], axis=1))) if seg_walls else 0.0
            rfa = np.full(nn_, rf + half)
            glo, gcell, gdims = neighbors.grid_for(f.x, rfa, skin)
            nstart, ntri = neighbors.build_wall_slots(f.x, rfa, skin, self.xv, self.tris, glo, gcell, gdims,
                                                      rf + half + skin)
        else:
            nstart, ntri = np.zeros(nn_ + 1, np.int64), np.zeros(0, np.int64)
        fw = fb.empty_wall_slots(nn_, nwall, f.n_segments if seg_walls else 0)
        if old_fw is not None and all(a.shape == b.shape for a, b in zip(old_fw[2:], fw[2:])):
            for k in range(2, fb.FWALL_LEN):  # per (node, wall) and (segment, wall) history carries over
                fw[k][...] = old_fw[k]
        self._fwall = (nstart, ntri) + fw[2:]
        # tuft-tuft pairs
        if f.tuft_contact and not f.rigid:
            self._ftuft = fb.build_tuft_pairs(f, skin, getattr(self, "_ftuft", None))
        else:
            self._ftuft = fb.empty_tuft_pairs(f.n_tufts)

    # ---------------------------------------------------------------- running
    def run(self, n_steps: int, accumulate_vertex_forces: bool = False, progress=None,
            chunk_steps: int = 5000) -> Records:
        """Advance ``n_steps`` steps of ``self.dt``; returns the per-step :class:`Records`.

        ``progress(steps_done)`` is called between compiled chunks.  With
        ``accumulate_vertex_forces``, :attr:`vertex_force_sum` holds the sum over these
        steps of the force on each wall vertex [N] in its wall's body frame (R^T f; divide
        by n_steps for the mean).
        """
        if self.dt is None:
            raise ValueError("set the time step first (Scene.set_time_step)")
        if self.n_spheres == 0 and self.fibres is None:
            raise ValueError("the scene has no spheres (and no fibres)")
        if self._walls_dirty:
            self._build_walls()
            self._lists_ok = False
        nw = len(self.wall_names)
        rec_f = np.zeros((n_steps, max(nw, 1), 3))
        rec_t = np.zeros((n_steps, max(nw, 1), 3))
        rec_c = np.zeros((n_steps, 2), dtype=np.int64)
        self.vertex_force_sum = np.zeros_like(self.xv)
        self._ensure_force_arrays()
        mass, inertia = self.mass, self.inertia
        mprop = self.material_table()
        ctl = engine.Controls(float(self.dt), self.gravity, float(self.damping), float(self.skin),
                              bool(accumulate_vertex_forces))
        fib, fib_par = self._fibre_args()
        t0 = self.time_s
        done = 0
        while done < n_steps:
            if not self._lists_ok:
                self._rebuild()
            v = self._views(ctl, mass, inertia, mprop, fib, fib_par)
            if precompile.helper_running():
                # a first run: a helper process compiles some of the phase kernels; compile the
                # others here meanwhile, then wait for it, so that advance finds them cached
                precompile.compile_while_helping(self._phase_signatures(v, rec_f, rec_t, rec_c),
                                                 self.fibres is not None)
            # no tufts: None, so that the kernel compiled for this scene has no fibre step
            k, stale = engine.advance(min(n_steps - done, chunk_steps), v.ctl, v.spheres, v.mprop, v.walls, v.pairs,
                                      v.slots, engine.StepRecords(rec_f[done:], rec_t[done:], rec_c[done:],
                                                                  self.vertex_force_sum), v.fibres.slots,
                                      v.fibres if self.fibres is not None else None, engine.pair_law(v.mprop))
            done += k
            self.step_count += k
            # the kernel stops when the lists are stale (it says so), or at a chunk's end
            if stale:
                self._lists_ok = False
            if progress is not None:
                progress(done)
        if len(self.xv):
            self.place_wall_vertices()  # the walls' vertices at the pose reached
        self.time_s = t0 + n_steps * self.dt
        time = t0 + self.dt * np.arange(1, n_steps + 1)
        return Records(time, rec_f[:, :nw], rec_t[:, :nw], rec_c)

    def _phase_signatures(self, v, rec_f, rec_t, rec_c) -> dict:
        """The Numba argument types with which :func:`dem.engine.advance`, called with the views
        ``v`` and these records, calls its phase kernels: {kernel name: tuple of types}."""
        from numba import typeof
        b, i = typeof(True), typeof(0)
        rec = engine.StepRecords(rec_f, rec_t, rec_c, self.vertex_force_sum)
        disp2 = np.zeros(len(self.pos))
        return {"phase_pairs": (typeof(v.ctl.dt), typeof(v.spheres), typeof(v.mprop),
                                typeof(engine.pair_law(v.mprop)), typeof(v.pairs),
                                typeof(v.walls)),
                "phase_spheres": (typeof(v.ctl), typeof(v.spheres), typeof(v.mprop), typeof(v.walls),
                                  typeof(v.pairs), typeof(v.slots), b, b, typeof(disp2), typeof(v.fibres.slots), b),
                "phase_walls": (i, typeof(v.walls), typeof(v.slots), typeof(rec), b),
                "lists_stale": (typeof(0.0), typeof(disp2), typeof(v.walls.xv), typeof(v.walls.xv_build),
                                typeof(v.walls.vv), typeof(v.ctl.dt), typeof(v.ctl.skin)),
                "update_wall_poses": (typeof(v.ctl.dt), typeof(v.walls.R), typeof(v.walls.t), typeof(v.walls.p),
                                      typeof(v.walls.v), typeof(v.walls.w)),
                "_fibre_substeps": (typeof(v.ctl.dt), typeof(v.ctl.gravity), typeof(v.fibres),
                                    *(typeof(getattr(v.spheres, f)) for f in ("pos", "vel", "angvel", "radius",
                                                                              "mass", "mat")),
                                    typeof(v.mprop), *(typeof(getattr(v.walls, f)) for f in ("xv", "vv", "tris",
                                                                                             "twall", "mat", "w")),
                                    typeof(v.ctl.skin), typeof(v.ctl.skin))}

    def phase_signatures(self) -> dict:
        """{kernel name: Numba argument types} of the phase kernels that :meth:`run` calls
        (through :func:`dem.engine.advance`) on this scene.  Lists not built yet are stood in
        for by empty ones of the same kinds, built without a kernel (so that the compile-ahead
        helper compiles no list builder: the run does that meanwhile); the scene is left as
        it was."""
        if self._walls_dirty:
            self._build_walls()
            self._lists_ok = False
        saved = {k: getattr(self, k, None) for k in ("_pairs", "_slots", "_fslots", "_fwall", "_ftuft", "pos_build",
                                                       "xv_build")}
        if not self._lists_ok:
            self._stand_in_lists()
        self._ensure_force_arrays()
        self.vertex_force_sum = np.zeros_like(self.xv)
        nw = max(len(self.wall_names), 1)
        ctl = engine.Controls(float(self.dt), self.gravity, float(self.damping), float(self.skin), False)
        try:
            v = self._views(ctl, self.mass, self.inertia, self.material_table(), *self._fibre_args())
            return self._phase_signatures(v, np.zeros((1, nw, 3)), np.zeros((1, nw, 3)),
                                          np.zeros((1, 2), np.int64))
        finally:
            for k, x in saved.items():
                setattr(self, k, x)

    def _stand_in_lists(self):
        """Empty contact lists of the kinds :meth:`_rebuild` makes (for the argument types only)."""
        from . import fibres as fb
        n = self.n_spheres
        z = np.zeros(0, np.int64)
        self._pairs = dict(i=z, j=z.copy(), start=np.zeros(n + 1, np.int64), c=np.zeros((0, 8)),
                           mr=np.zeros((0, 3)), on=np.zeros(0, np.uint8), tr_start=np.zeros(n + 1, np.int64),
                           tr_pair=z.copy())
        self._slots = dict(start=np.zeros(n + 1, np.int64), tri=z.copy(), fs=np.zeros((0, 3)), mr=np.zeros((0, 3)),
                           n=np.zeros((0, 3)), on=np.zeros(0, np.uint8), q=np.zeros((0, 6)), d=np.zeros(0),
                           feat=z.copy(), k=np.zeros((0, 2), np.int64), valid=np.zeros(0, np.uint8),
                           f=np.zeros((0, 3)))
        self._fslots = _empty_fibre_slots(n)
        self.pos_build, self.xv_build = self.pos.copy(), self.xv.copy()
        f = self.fibres
        nwall = len(self.wall_names)
        if f is None:
            self._fwall, self._ftuft = fb.empty_wall_slots(0, nwall), fb.empty_tuft_pairs()
        else:
            seg_walls = f.wall_contact == "segments" and not f.rigid
            self._fwall = fb.empty_wall_slots(len(f.x), nwall, f.n_segments if seg_walls else 0)
            self._ftuft = fb.empty_tuft_pairs(f.n_tufts)

    def compile_phase_kernels(self, names) -> None:
        """Compile the named phase kernels of :mod:`dem.engine` for this scene's argument types
        without running a step (from the Numba cache when it has them): what the compile-ahead
        helper (:mod:`dem.precompile`) does for a first run."""
        sigs = self.phase_signatures()
        for name in names:
            getattr(engine, name).compile(sigs[name])

    def _fibre_args(self):
        f = self.fibres
        if f is None:
            from .fibres import empty_arrays
            return empty_arrays(), np.array([0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0])
        return f.arrays(), np.array([float(f.material), f.spec.radius_m, float(self.fibre_substeps), f.damping,
                                     self.skin, 1.0 / f.mass_scaling, float(f.tuft_contact and not f.rigid)])

    # ---------------------------------------------------------------- snapshots
    _SNAP = ("pos", "vel", "angvel", "wall_R", "wall_t", "wall_p", "wall_v", "wall_w", "u", "du", "lost",
             "sphere_force", "sphere_torque", "pos_build", "xv_build", "xv", "vv", "fibre_escapes")

    def snapshot(self) -> dict:
        """In-memory copy of the dynamic state (spheres, walls, contact histories, lists),
        for :meth:`restore` (the implicit coupling repeats a step from it)."""
        if getattr(self, "_pairs", None) is None:  # nothing has run yet: build the lists first
            if self._walls_dirty:
                self._build_walls()
            self._rebuild()
        snap = {k: getattr(self, k).copy() for k in self._SNAP if getattr(self, k, None) is not None}
        snap["_pairs"] = {k: v.copy() for k, v in self._pairs.items()}
        snap["_slots"] = {k: v.copy() for k, v in self._slots.items()}
        snap["_scalars"] = (self.time_s, self.step_count, self.n_rebuilds, self._lists_ok)
        if self.fibres is not None:
            snap["_fib"] = (self.fibres.x.copy(), self.fibres.v.copy())
            snap["_fslots"] = {k: v.copy() for k, v in self._fslots.items()}
            snap["_fwall"] = tuple(a.copy() for a in self._fwall)
            snap["_ftuft"] = tuple(a.copy() for a in self._ftuft)
        return snap

    def restore(self, snap: dict):
        """Return to a :meth:`snapshot` (bitwise: a repeated run gives the same numbers)."""
        for k in self._SNAP:
            if k in snap:
                setattr(self, k, snap[k].copy())
        self._pairs = {k: v.copy() for k, v in snap["_pairs"].items()}
        self._slots = {k: v.copy() for k, v in snap["_slots"].items()}
        self.time_s, self.step_count, self.n_rebuilds, self._lists_ok = snap["_scalars"]
        if "_fib" in snap:  # in place: the compiled step holds these arrays
            self.fibres.x[:] = snap["_fib"][0]
            self.fibres.v[:] = snap["_fib"][1]
            self._fslots = {k: v.copy() for k, v in snap["_fslots"].items()}
            self._fwall = tuple(a.copy() for a in snap["_fwall"])
            self._ftuft = tuple(a.copy() for a in snap["_ftuft"])

    # ---------------------------------------------------------------- state
    def to_state(self) -> dict:
        """The dynamic state as a flat dict of arrays, for a checkpoint on disk: spheres,
        wall poses and elastic offsets, time, the contact histories (sphere pairs, sphere-wall
        slots, fibre slots) and the fibres.  Static parts (materials, wall meshes, the fibre
        layout) are not in it: :meth:`from_state` is called on a scene built the same way.
        ``format`` is :data:`STATE_FORMAT`."""
        if getattr(self, "_pairs", None) is None:
            self._rebuild()
        st = {"format": np.array(STATE_FORMAT), "time_s": np.array(self.time_s),
              "step_count": np.array(self.step_count), "dt": np.array(self.dt or 0.0)}
        for k in _STATE_SPHERES + _STATE_WALLS:
            st[k] = getattr(self, k)
        ms = self._mass_scale_or_ones()
        if np.any(ms != 1.0):  # only a density-scaled scene carries it (other states stay as they were)
            st["mass_scale"] = ms
        for k in _STATE_PAIRS:
            st[f"pairs_{k}"] = self._pairs[k]
        for k in _STATE_SLOTS:
            st[f"slots_{k}"] = self._slots[k]
        if self.fibres is not None:
            st["fibre_x"], st["fibre_v"] = self.fibres.x, self.fibres.v
            st["fibre_substeps"] = np.array(self.fibre_substeps)
            for k in _STATE_FSLOTS:
                st[f"fslots_{k}"] = self._fslots[k]
            for k, a in enumerate(self._fwall):
                st[f"fwall_{k}"] = a
            for k, a in enumerate(self._ftuft):
                st[f"ftuft_{k}"] = a
        return st

    def from_state(self, state) -> "Scene":
        """Continue from a :meth:`to_state` dict (or an opened ``.npz``), on a scene whose
        static parts (materials, walls, fibres) were built as those of the scene that wrote
        it.  The neighbour lists are rebuilt and the saved contact history carried over, so
        the run goes on as it would have.  Raises :class:`StateError` on another format or a
        state that does not fit (wall vertices, fibres)."""
        keys = set(state.keys()) if hasattr(state, "keys") else set(state.files)
        fmt = int(state["format"]) if "format" in keys else None
        if fmt != STATE_FORMAT:
            raise StateError(f"scene state format {fmt if fmt is not None else 'unknown'}; this version reads "
                             f"format {STATE_FORMAT}")
        if self._walls_dirty:
            self._build_walls()
        if state["u"].shape != self.u.shape or state["wall_R"].shape != self.wall_R.shape:
            raise StateError(f"the state's walls ({len(state['wall_R'])} walls, {len(state['u'])} vertices) "
                             f"do not fit this scene's ({len(self.wall_R)}, {len(self.u)})")
        if (self.fibres is not None) != ("fibre_x" in keys):
            raise StateError("the state has fibres and the scene none, or the other way round")
        for k in _STATE_SPHERES + _STATE_WALLS:
            setattr(self, k, np.ascontiguousarray(state[k]))
        self.lost = np.asarray(self.lost, dtype=bool)
        self.mass_scale = (np.ascontiguousarray(state["mass_scale"], dtype=np.float64) if "mass_scale" in keys
                           else np.ones(len(self.radius)))
        self._pairs = {k: np.array(state[f"pairs_{k}"]) for k in _STATE_PAIRS}
        self._slots = {k: np.array(state[f"slots_{k}"]) for k in _STATE_SLOTS}
        if self.fibres is not None:
            if state["fibre_x"].shape != self.fibres.x.shape:
                raise StateError(f"the state's fibres ({len(state['fibre_x'])} nodes) do not fit this scene's "
                                 f"({len(self.fibres.x)})")
            self.fibres.x[:] = state["fibre_x"]  # in place: the fibre set's other arrays index it
            self.fibres.v[:] = state["fibre_v"]
            self.fibre_substeps = int(state["fibre_substeps"])
            self._fslots = {k: np.array(state[f"fslots_{k}"]) for k in _STATE_FSLOTS}
            fw = [np.array(state[f"fwall_{k}"]) for k in range(FWALL_LEN) if f"fwall_{k}" in keys]
            if len(fw) < FWALL_LEN:  # a state saved before segment-wall contacts: those start afresh
                fw = fw[:9] + list(empty_wall_slots(len(self.fibres.x), len(self.wall_names))[9:])
            self._fwall = tuple(fw)
            # the tuft-tuft pairs' history (none in a state saved before those contacts)
            self._ftuft = (tuple(np.array(state[f"ftuft_{k}"]) for k in range(8)) if "ftuft_7" in keys
                           else empty_tuft_pairs(self.fibres.n_tufts))
        self.time_s, self.step_count = float(state["time_s"]), int(state["step_count"])
        self.dt = float(state["dt"]) or None
        self._lists_ok = False
        self._rebuild()  # fresh lists, the saved contact history carried over
        return self

    def wall_touches_spheres(self, wall: int) -> bool:
        """Does any sphere overlap ``wall`` now?  (Candidate search with zero skin.)"""
        if self._walls_dirty:
            self._build_walls()
        self.place_wall_vertices()
        if self.n_spheres == 0:
            return False
        sel = self.twall == wall
        lo, cell, dims = neighbors.grid_for(self.pos, self.radius, 0.0)
        _, tri = neighbors.build_wall_slots(self.pos, self.radius, 0.0, self.xv, self.tris[sel],
                                            lo, cell, dims, float(self.radius.max()))
        return len(tri) > 0

    def contact_lists(self) -> dict:
        """Read access to the neighbour lists and their contact state, as of the last step:
        ``pairs`` (i, j, start, c (shear force, normal, normal force, overlap), mr, on, ...),
        ``wall_slots`` (start, tri, q, d, valid, f, ...), ``fibre_slots`` (seg, sph, valid,
        f, ...) and ``fibre_wall`` (the node-wall tuple of :func:`dem.fibres.fibre_step`).
        The arrays are the scene's own: do not write to them, and copy what must outlive the
        next list rebuild (the contact histories' memory is reused in turn)."""
        return {"pairs": self._pairs, "wall_slots": self._slots, "fibre_slots": getattr(self, "_fslots", None),
                "fibre_wall": getattr(self, "_fwall", None)}

    def sphere_contact_counts(self) -> np.ndarray:
        """Contacts of each sphere at the last step (sphere-sphere and sphere-wall), (n,)."""
        c = np.zeros(self.n_spheres, dtype=np.int64)
        i, j = self.pair_forces()[:2]
        np.add.at(c, i, 1)
        np.add.at(c, j, 1)
        np.add.at(c, self.wall_contact_forces()[0], 1)
        return c

    def fibre_contact_counts(self) -> tuple[int, int]:
        """(sphere-fibre segment, fibre-wall: node and segment) contacts at the last step."""
        Q, fw = getattr(self, "_fslots", None), getattr(self, "_fwall", None)
        if self.fibres is None or Q is None:
            return 0, 0
        return int((Q["valid"] > 0).sum()), int((fw[4] > 0).sum()) + int((fw[11] > 0).sum())

    def tuft_contact_counts(self) -> tuple[int, int]:
        """(tuft-tuft segment pairs touching at the last step, pairs in the lists): the lists
        hold each pair twice, once from each tuft."""
        T = getattr(self, "_ftuft", None)
        if self.fibres is None or T is None or len(T[5]) == 0:
            return 0, 0
        return int((T[5] > 0).sum()) // 2, len(T[5]) // 2

    # ---------------------------------------------------------------- queries
    def kinetic_energy(self) -> float:
        """Translational + rotational kinetic energy [J] (leapfrog mid-step velocities)."""
        return float(0.5 * (self.mass * (self.vel**2).sum(1)).sum() + 0.5 * (self.inertia * (self.angvel**2).sum(1)).sum())

    def wall_contact_forces(self):
        """Last step's sphere-wall contacts: (sphere ids, triangle ids, point on wall (k, 3),
        force on wall (k, 3))."""
        S = getattr(self, "_slots", None)
        if S is None:  # nothing has run yet
            return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3))
        v = S["valid"].astype(bool)
        sph = np.repeat(np.arange(self.n_spheres), np.diff(S["start"]))
        return sph[v], S["tri"][v], S["q"][v, :3].copy(), S["f"][v].copy()

    def triangle_forces(self) -> np.ndarray:
        """Force on each wall triangle at the last step [N], shape (T, 3)."""
        _, tri, _, f = self.wall_contact_forces()
        out = np.zeros((len(self.tris), 3))
        np.add.at(out, tri, f)
        fw = getattr(self, "_fwall", None)
        if self.fibres is not None and fw is not None and fw[7].size:  # fibre nodes on walls (step average)
            on = fw[7] >= 0
            np.add.at(out, fw[7][on], fw[5][on])
            on = fw[14] >= 0  # fibre segments on walls
            np.add.at(out, fw[14][on], fw[12][on])
        return out

    def vertex_forces(self) -> np.ndarray:
        """Force on each wall vertex at the last step [N], split by barycentric weights."""
        S = self._slots
        v = S["valid"].astype(bool)
        out = np.zeros((len(self.xv), 3))
        for c in range(3):
            np.add.at(out, self.tris[S["tri"][v], c], S["q"][v, 3 + c][:, None] * S["f"][v])
        return out

    @property
    def fibre_force(self) -> np.ndarray:
        """Force on each sphere from the fibres in the last step [N] (sub-step average), (n, 3)."""
        out = np.zeros((self.n_spheres, 3))
        Q = getattr(self, "_fslots", None)
        if self.fibres is not None and Q is not None and len(Q["sph"]):
            np.add.at(out, Q["sph"], Q["f"])
        return out

    def pair_forces(self):
        """Last step's sphere-sphere contacts: (i ids, j ids, force on j [N] (k, 3), normal
        force [N] (k,), shear force [N] (k, 3), unit normal from i to j (k, 3))."""
        P = getattr(self, "_pairs", None)
        if P is None:
            z = np.zeros((0, 3))
            return np.zeros(0, np.int64), np.zeros(0, np.int64), z, np.zeros(0), z.copy(), z.copy()
        on = P["on"].astype(bool)
        c = P["c"][on]
        fs, nrm, fn = c[:, 0:3], c[:, 3:6], c[:, 6]
        return P["i"][on], P["j"][on], fn[:, None] * nrm + fs, fn, fs.copy(), nrm.copy()

    def n_contacts(self):
        """(sphere-sphere, sphere-wall) contacts at the last step."""
        return int(self._pairs["on"].sum()), int(self._slots["valid"].sum())


def _empty_fibre_slots(n_spheres):
    """Sphere-fibre contact slots holding no contact, for a scene of ``n_spheres`` spheres: the
    lists of a scene without fibres, and the stand-ins whose types the compile-ahead helper needs."""
    z, z3 = np.zeros(0, np.int64), np.zeros((0, 3))
    return dict(seg=z, sph=z.copy(), fs=z3, mr=z3.copy(), n=z3.copy(), on=np.zeros(0, np.uint8), valid=z.copy(),
                f=z3.copy(), t=z3.copy(), tuft_start=np.zeros(1, np.int64), sph_start=np.zeros(n_spheres + 1, np.int64),
                sph_slot=z.copy(), x_build=z3.copy(), **_unlisted_rows(n_spheres, 0))


def _unlisted_rows(n_spheres, n_tufts):
    """The per-sphere force and torque of fibre contacts found outside the lists within a step,
    and the rows written (:func:`dem.fibres.fibre_step`): at most UNLISTED_PER_CLUSTER per
    tuft a step."""
    from .fibres import UNLISTED_PER_CLUSTER
    return dict(extra=np.zeros((n_spheres, 6)), extra_ids=np.zeros(1 + UNLISTED_PER_CLUSTER * n_tufts, np.int64))


def _csr_start(row, n):
    """CSR row starts (n + 1,) of the sorted row indices ``row``."""
    return np.concatenate([[0], np.cumsum(np.bincount(row, minlength=n))]).astype(np.int64)
