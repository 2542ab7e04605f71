"""Flexible grass: elastic fibre tufts rooted in the backing, sub-cycled inside the DEM step.

The fibre model
---------------
Each tuft is a chain of nodes (translational DOF, lumped masses rho A l) joined by
cylindrical segments of radius ``radius_m``, clamped at the backing: the root node is
fixed and a fixed *ghost* node one segment length below it holds the root tangent.

* Stretching: a linear spring per segment, k_s = E A / l0, force k_s (|e| - l0) e/|e|.
* Bending: at every interior node (and at the root, through the ghost node) a turning-angle
  spring with energy V = k_b (1 - cos theta), cos theta = e1.e2 / (|e1| |e2|), k_b = E I / l,
  l the node's Voronoi length (l0 inside, l0 / 2 at the root).  For small theta, V = (E I / l) theta^2 / 2, the
  discrete bending energy of a naturally straight isotropic rod (Bergou et al. 2008,
  "Discrete elastic rods", ACM TOG 27:63, eq. 3 with the curvature 2 tan(theta/2) replaced
  by 2 sin(theta/2); the two agree to O(theta^3) per node, and the difference vanishes as
  the chain is refined).  Forces are the exact gradient of V, so the model conserves
  energy under a symplectic integrator.
* Twisting: for a naturally straight rod of circular section, twist decouples from the
  centreline (Bergou et al. 2008, sec. 4.2: the twist is then uniform and quasistatic and
  exerts no force on the centreline).  The torsional stiffness G J is therefore computed
  and reported but has no DOF to act on; the consequence is that a contact's friction
  moment about the fibre axis is not resisted by the fibre (it acts on the sphere only).
* Sphere-fibre contacts: capsule geometry (closest point on the segment axis, overlap
  r_sphere + r_fibre - distance), the same Cundall-Strack law as sphere-wall contacts,
  with Ip2_FrictMat_FrictMat_FrictPhys stiffness from the sphere and fibre radii (as Yade
  does for Ig2_Sphere_GridConnection, Effeindzourou et al. 2016, Geotextiles and
  Geomembranes 44:143).  Where two segments meet at a node, one contact: the contact at a
  shared node belongs to the lower segment, kept only if the upper segment's closest point
  is that node too.  The force on the fibre is split onto the segment's two nodes by the
  linear weights of the closest point (force conserved; the moment too, since the point
  lies on the segment).
* Fibre-wall contacts: each free node is a sphere of radius rf against the mesh, and between
  two nodes the capsule meets the mesh's edges and corners (a stud edge pressed into the
  fibre's side, which node spheres 2.2 mm apart would let through).
* Tuft-tuft contacts: tufts stand 9 mm apart (x) and 19 mm (y) and meet only when a stud
  bends them together; then their segments touch as capsules (closest points of the two
  axes, Ericson 2005 sec. 5.1.9), with the fibre's own friction.  Segments of one tuft do
  not touch each other (a tuft would have to fold back on itself).

Stability (the thesis's failure, section 5.2 and App. J)
---------------------------------------------------------
An explicit fibre at the sphere time step is unstable: its critical step is
2 / omega_max with omega_max^2 <= max_node (sum_j |K_ij|) / m_i (Gershgorin), orders of
magnitude below the sphere step for E ~ 1 GPa (and worse at the thesis's 10 kg/m3).  Each
DEM step therefore advances the fibres in ``n_sub`` sub-steps of dt / n_sub (leapfrog),
with their sphere contacts evaluated at every sub-step against the spheres moving at their
current velocity; each sphere then receives the sub-step average of its fibre forces in
the DEM step.  :func:`substeps_needed` picks n_sub from the critical step (contact stiffness
included) with a safety factor, and :class:`FibreSet` refuses a setting that needs more
than ``max_substeps``.

Units: SI.  Layout per thesis section 3.3 and Appendix J (see :func:`tuft_layout`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .contact_geometry import closest_point_triangle, closest_segment_triangle, closest_segments, \
    segment_beyond_triangle
from .contact_law import frict_law
from .contact_physics import contact_properties, dashpot
from .jit import inline, kernel, prange
from .wall_loads import add_wall_load

#: polyethylene monofilament, the usual artificial-grass yarn.  J. E. Mark (ed.), "Physical
#: Properties of Polymers Handbook", 2nd ed., Springer 2007, ch. on polyethylene: Young's
#: modulus 0.6-1.4 GPa for HDPE, 0.2-0.5 GPa for LLDPE, densities 0.91-0.93 g/cm3 (LDPE,
#: LLDPE) to 0.94-0.97 g/cm3 (HDPE).  Defaults: E = 1 GPa (HDPE-like)
#: and rho = 920 kg/m3 (LLDPE-like), G = E / (2 (1 + 0.4)); soften E for LLDPE yarns.
PE_YOUNG_PA = 1.0e9
PE_DENSITY_KG_M3 = 920.0
#: the thesis's frozen-grass script values (App. J): E = 3 GPa, density 10 kg/m3
THESIS_YOUNG_PA = 3.0e9
THESIS_DENSITY_KG_M3 = 10.0


@dataclass
class FibreSpec:
    """One tuft's mechanics.  ``radius_m``: segment (capsule) radius; the thesis text
    gives a lumped tuft diameter of 2.3812 mm (radius 1.1906 mm), its script a radius of
    0.6 mm; the default follows the script (one fibre bundle of 1.2 mm)."""

    young_Pa: float = PE_YOUNG_PA
    density_kg_m3: float = PE_DENSITY_KG_M3
    radius_m: float = 0.6e-3
    poisson_continuum: float = 0.4
    height_m: float = 22e-3
    segments: int = 10

    @property
    def area_m2(self):
        return math.pi * self.radius_m ** 2

    @property
    def second_moment_m4(self):
        return math.pi * self.radius_m ** 4 / 4.0

    @property
    def shear_modulus_Pa(self):
        return self.young_Pa / (2.0 * (1.0 + self.poisson_continuum))

    @property
    def torsion_stiffness_Nm2(self):
        """G J, J = pi r^4 / 2 (reported; twist decouples, see the module docstring)."""
        return self.shear_modulus_Pa * math.pi * self.radius_m ** 4 / 2.0


def lean_directions(n: int, lean_deg: float, seed: int) -> np.ndarray:
    """Rest directions (n, 3) of tufts leaning ``lean_deg`` from vertical towards random
    azimuths (seeded).  Real tufts are never plumb; a perfectly straight vertical column under
    a flat stud face would carry its axial stiffness (50 kN/m per tuft) instead of buckling
    at its Euler load (0.5 N for the default polyethylene tuft)."""
    rng = np.random.default_rng(seed)
    phi = rng.uniform(0.0, 2.0 * math.pi, n)
    a = math.radians(lean_deg)
    return np.column_stack([math.sin(a) * np.cos(phi), math.sin(a) * np.sin(phi), np.full(n, math.cos(a))])


def tuft_layout(box_inside_m: float, dx_m: float = 9e-3, dy_m: float = 19.05e-3):
    """Root positions (x, y) of the tufts: rows ``dx_m`` apart along x and ``dy_m`` along y,
    centred in the box (thesis section 3.3, App. J: 9 mm and 19.05 mm)."""
    half = box_inside_m / 2.0
    nx = int(math.floor((box_inside_m - 1e-9) / dx_m))
    ny = int(math.floor((box_inside_m - 1e-9) / dy_m))
    xs = (np.arange(nx + 1) - nx / 2.0) * dx_m
    ys = (np.arange(ny + 1) - ny / 2.0) * dy_m
    xs = xs[np.abs(xs) < half - 1e-9]
    ys = ys[np.abs(ys) < half - 1e-9]
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    return np.column_stack([X.ravel(), Y.ravel()])


class FibreSet:
    """Tufts as arrays for the compiled step.

    ``direction``: the tufts' straight rest direction, one for all or one per tuft (n, 3).
    Per tuft q: nodes ``node_start[q] .. node_start[q+1]`` (ghost, root, free nodes to the
    tip), segments ``seg_start[q] ..`` (root to tip; ``seg_a``, ``seg_b`` node ids), bends
    ``bend_start[q] ..`` (node triples).  ``free``: 1 where the node moves (0: ghost, root,
    and every node in rigid mode).
    """

    def __init__(self, roots, spec: FibreSpec, material: int, direction=(0.0, 0.0, 1.0), rigid: bool = False,
                 damping: float = 0.0, mass_scaling: float = 1.0, wall_contact: str = "segments",
                 tuft_contact: bool = False):
        roots = np.atleast_2d(np.asarray(roots, dtype=np.float64))
        if roots.shape[1] == 2:
            roots = np.column_stack([roots, np.zeros(len(roots))])
        if spec.segments < 1 or (spec.segments < 2 and not rigid):
            raise ValueError(f"a tuft needs at least {1 if rigid else 2} segments, got {spec.segments}")
        for name in ("young_Pa", "density_kg_m3", "radius_m", "height_m"):
            if not getattr(spec, name) > 0:
                raise ValueError(f"fibre {name} must be > 0, got {getattr(spec, name)}")
        if not mass_scaling >= 1.0:
            raise ValueError(f"fibre mass scaling must be >= 1, got {mass_scaling}")
        if wall_contact not in ("segments", "nodes"):
            raise ValueError(f"fibre wall_contact must be 'segments' or 'nodes', got {wall_contact!r}")
        self.spec = spec
        #: "segments": node spheres plus capsule-edge contacts between nodes; "nodes": node spheres only
        self.wall_contact = wall_contact
        #: tufts touch one another (capsule-capsule contacts between segments of different tufts)
        self.tuft_contact = bool(tuft_contact)
        self.mass_scaling = float(mass_scaling)
        self.material = int(material)
        self.rigid = bool(rigid)
        self.damping = float(damping)
        nq = len(roots)
        d = np.broadcast_to(np.asarray(direction, dtype=np.float64), (nq, 3))
        d = d / np.linalg.norm(d, axis=1)[:, None]
        n = spec.segments
        l0 = spec.height_m / n
        npt = n + 2  # ghost, root, n free
        s = np.arange(-1, n + 1) * l0
        X = (roots[:, None, :] + s[None, :, None] * d[:, None, :]).reshape(-1, 3)
        self.x = np.ascontiguousarray(X)
        self.x0 = self.x.copy()
        self.v = np.zeros_like(self.x)
        self.node_start = np.arange(nq + 1, dtype=np.int64) * npt
        free = np.zeros((nq, npt), dtype=np.uint8)
        if not rigid:
            free[:, 2:] = 1
        self.free = free.ravel()
        A = spec.area_m2
        m = np.zeros((nq, npt))
        m[:, 2:-1] = spec.density_kg_m3 * A * l0
        m[:, -1] = spec.density_kg_m3 * A * l0 / 2.0
        m[:, :2] = spec.density_kg_m3 * A * l0  # fixed nodes: any positive mass
        #: inertial node masses [kg] (x mass_scaling); the weight stays the physical one
        self.mass = m.ravel() * self.mass_scaling
        base = self.node_start[:-1, None]
        k = np.arange(n)
        self.seg_a = (base + 1 + k[None, :]).ravel().astype(np.int64)
        self.seg_b = self.seg_a + 1
        self.seg_start = np.arange(nq + 1, dtype=np.int64) * n
        self.seg_tuft = np.repeat(np.arange(nq), n).astype(np.int64)
        self.seg_l0 = np.full(nq * n, l0)
        self.seg_ks = np.full(nq * n, spec.young_Pa * A / l0)
        prev = np.tile(np.arange(n) - 1, nq) + np.repeat(self.seg_start[:-1], n)
        nxt = np.tile(np.arange(n) + 1, nq) + np.repeat(self.seg_start[:-1], n)
        first = np.tile(np.arange(n) == 0, nq)
        last = np.tile(np.arange(n) == n - 1, nq)
        self.seg_prev = np.where(first, -1, prev).astype(np.int64)
        self.seg_next = np.where(last, -1, nxt).astype(np.int64)
        j = np.arange(n)  # bends centred on the root (j = 0) .. the last interior node
        self.bend = np.column_stack([(base + j[None, :]).ravel(), (base + 1 + j[None, :]).ravel(),
                                     (base + 2 + j[None, :]).ravel()]).astype(np.int64)
        self.bend_start = np.arange(nq + 1, dtype=np.int64) * n
        # k_b = E I / l_j, l_j the node's Voronoi length: l0 inside, l0 / 2 at the root (the ghost
        # segment is not fibre): the discrete tip deflection is then the trapezoid rule of the
        # beam's, O(1/n^2) (with l0 at the root it would be O(1/n))
        kb = np.full((nq, n), spec.young_Pa * spec.second_moment_m4 / l0)
        kb[:, 0] *= 2.0
        self.bend_kb = kb.ravel()
        self.ext = np.zeros_like(self.x)  # external force on nodes (tests: tip loads) [N]
        self.x_build = self.x.copy()

    @property
    def n_tufts(self) -> int:
        return len(self.node_start) - 1

    @property
    def n_segments(self) -> int:
        return len(self.seg_a)

    def tip_nodes(self) -> np.ndarray:
        return self.node_start[1:] - 1

    def energy(self, gravity=(0.0, 0.0, 0.0)) -> dict:
        """Kinetic, stretching, bending and gravitational energy [J] (free nodes' kinetic)."""
        return fibre_energy(self.x, self.v, self.mass, self.free, self.seg_a, self.seg_b, self.seg_l0, self.seg_ks,
                            self.bend, self.bend_kb, np.asarray(gravity, float))

    def critical_substep(self, contact_kn: float = 0.0) -> float:
        """2 / omega_max [s] of the free fibre nodes: omega_max^2 <= max_i (sum_j |K_ij| +
        contact_kn) / m_i, the Gershgorin bound of the stretching and bending stiffness plus
        the contact stiffness a node may carry (``contact_kn``, N/m)."""
        if self.rigid:
            return math.inf
        row = np.zeros(len(self.x))
        np.add.at(row, self.seg_a, 2.0 * self.seg_ks)
        np.add.at(row, self.seg_b, 2.0 * self.seg_ks)
        kb = self.bend_kb / self.seg_l0[0] ** 2
        np.add.at(row, self.bend[:, 0], 4.0 * kb)
        np.add.at(row, self.bend[:, 1], 8.0 * kb)
        np.add.at(row, self.bend[:, 2], 4.0 * kb)
        row += contact_kn
        f = self.free.astype(bool)
        w2 = (row[f] / self.mass[f]).max()
        return 2.0 / math.sqrt(w2)

    def arrays(self):
        """The tuple the compiled step takes (see :func:`fibre_step`)."""
        return (self.x, self.v, self.mass, self.free, self.node_start, self.seg_a, self.seg_b, self.seg_l0,
                self.seg_ks, self.seg_prev, self.seg_next, self.seg_start, self.bend, self.bend_kb, self.bend_start,
                self.ext)


def substeps_needed(dt: float, h_crit: float, safety: float = 0.8) -> int:
    """Sub-steps per DEM step so that each is at most ``safety`` x the critical fibre step
    (the Gershgorin bound already over-estimates omega_max)."""
    if not math.isfinite(h_crit):
        return 1
    return max(1, int(math.ceil(dt / (safety * h_crit))))


# ---------------------------------------------------------------------------- kernels
@inline
def _closest_on_segment(px, py, pz, ax, ay, az, bx, by, bz):
    """Parameter t in [0, 1] of the point of segment ab closest to p, and that point."""
    ex, ey, ez = bx - ax, by - ay, bz - az
    ee = ex * ex + ey * ey + ez * ez
    t = ((px - ax) * ex + (py - ay) * ey + (pz - az) * ez) / ee
    if t < 0.0:
        t = 0.0
    elif t > 1.0:
        t = 1.0
    return t, ax + t * ex, ay + t * ey, az + t * ez


@inline
def segment_contact_owned(p, x, seg_a, seg_b, seg_prev, seg_next, s):
    """(valid, t, qx, qy, qz) of the contact of the sphere centred at p with segment s:
    one contact where two segments meet (see the module docstring)."""
    a, b = seg_a[s], seg_b[s]
    t, qx, qy, qz = _closest_on_segment(p[0], p[1], p[2], x[a, 0], x[a, 1], x[a, 2], x[b, 0], x[b, 1], x[b, 2])
    ok = True
    if t <= 0.0 and seg_prev[s] >= 0:
        ok = False  # the node is the lower segment's (or that segment is closer)
    elif t >= 1.0 and seg_next[s] >= 0:
        n = seg_next[s]
        a2, b2 = seg_a[n], seg_b[n]
        t2, _, _, _ = _closest_on_segment(p[0], p[1], p[2], x[a2, 0], x[a2, 1], x[a2, 2], x[b2, 0], x[b2, 1],
                                          x[b2, 2])
        ok = t2 <= 0.0
    return ok, t, qx, qy, qz


@inline
def _spread_to_nodes(F, ka, kb, t, fx, fy, fz):
    """Add the force (fx, fy, fz) [N] at the point ``t`` along a segment to the segment's
    nodes ``ka`` and ``kb`` (rows of ``F``), in proportion (1 - t, t): the lever rule."""
    wa, wb = 1.0 - t, t
    F[ka, 0] += wa * fx
    F[ka, 1] += wa * fy
    F[ka, 2] += wa * fz
    F[kb, 0] += wb * fx
    F[kb, 1] += wb * fy
    F[kb, 2] += wb * fz


@kernel
def _sphere_segment_law(i, r, s, p, t, dx, dy, dz, dist, un, h, vel, angvel, mass, mat, mprop, fmat, rf, v, m, seg_a,
                        seg_b, on, fs0, fs1, fs2, mr0, mr1, mr2, n0, n1, n2):
    """The contact of sphere i (radius r, centre at p, ``(dx, dy, dz)`` = p less its closest point on
    segment s, at parameter t, ``dist`` apart, overlapping by ``un``) with the segment over a
    sub-step h, from the history ``on``, shear ``fs*``, rolling moment ``mr*`` and last normal
    ``n*``: the law of :func:`dem.contact_law.frict_law` with the sphere's and the fibre's
    materials.  Returns the force on the fibre (f1), the new shear and rolling moment, the
    normal and the sphere's lever arm a2 = r - un / 2."""
    inv = 1.0 / dist
    nx, ny, nz = dx * inv, dy * inv, dz * inv
    kn, ks, tan_phi, e, mur = contact_properties(mprop, mat[i], r, fmat, rf)
    w2x, w2y, w2z = angvel[i, 0], angvel[i, 1], angvel[i, 2]
    twist = 0.5 * h * (nx * w2x + ny * w2y + nz * w2z)
    a2 = r - 0.5 * un
    cx, cy, cz = p[0] - a2 * nx, p[1] - a2 * ny, p[2] - a2 * nz
    a, b = seg_a[s], seg_b[s]
    vfx = (1.0 - t) * v[a, 0] + t * v[b, 0]
    vfy = (1.0 - t) * v[a, 1] + t * v[b, 1]
    vfz = (1.0 - t) * v[a, 2] + t * v[b, 2]
    rcx, rcy, rcz = cx - p[0], cy - p[1], cz - p[2]
    vx = vel[i, 0] + (w2y * rcz - w2z * rcy) - vfx
    vy = vel[i, 1] + (w2z * rcx - w2x * rcz) - vfy
    vz = vel[i, 2] + (w2x * rcy - w2y * rcx) - vfz
    cn = 0.0
    if e < 1.0:
        cn = dashpot(e, kn, m[b] * mass[i] / (m[b] + mass[i]))
    f1x, f1y, f1z, fsx, fsy, fsz, mrx, mry, mrz = frict_law(
        on, fs0, fs1, fs2, mr0, mr1, mr2, n0, n1, n2, nx, ny, nz, twist, un, kn, ks, tan_phi, cn,
        vx * nx + vy * ny + vz * nz, mur, r, vx, vy, vz, -w2x, -w2y, -w2z, h)
    return f1x, f1y, f1z, fsx, fsy, fsz, mrx, mry, mrz, nx, ny, nz, a2


@kernel(parallel=True)
def fibre_step(dt, n_sub, gravity, damping, fib, fmat, rf, pos, vel, angvel, radius, mass, mat, mprop,
               fs_seg, fs_sph, fs_fs, fs_mr, fs_n, fs_on, fs_valid, fs_f, fs_t, fs_tuft_start, fs_extra, fs_extra_ids,
               xv, vv, tris, twall, wall_mat, wall_w, fwall, ftuft, x_build, budget_w, budget_s):
    """Advance every tuft over one DEM step dt in ``n_sub`` leapfrog sub-steps, parallel
    over tufts (each writes only its own nodes and contact slots).  Returns four counts:
    node sub-steps taken beyond the node's wall-candidate list, node sub-steps beyond the
    sphere-segment lists' reach, the sphere contacts (contact sub-steps) found outside the
    lists and acted on, and those left out (below).

    Contact slots are ordered by tuft (``fs_tuft_start``); at each sub-step a slot's sphere
    is at pos + vel tau (tau the time into the step).  ``fs_f``/``fs_t`` receive the
    sub-step average force and torque *on the sphere*; ``fs_valid`` the number of sub-steps
    the contact was active.  ``fib``: :meth:`FibreSet.arrays`; ``fmat``, ``rf``: the
    fibres' material id and radius [m].

    Node-wall contacts (studs, box): each free node is a sphere of radius rf against the
    walls' triangles (vertices at xv + vv tau); per node and wall one contact, at the
    closest point of that wall's candidate triangles (``fwall``: node CSR of candidate
    triangles, and per node and wall the shear history, the sub-step average force *on
    the wall* and the last contact point, triangle and barycentric weights).  Segment-wall
    contacts (``fwall`` entries 9-16, per segment and wall, empty when they are off): where a
    wall's closest point to a segment lies between its nodes (a stud edge or corner pressing
    into the fibre's side, which the node spheres miss), see :func:`_segment_walls`.
    Tuft-tuft contacts (``ftuft``, :func:`build_tuft_pairs`: directed pairs of a tuft's segment
    and another tuft's, by tuft, and the clusters of tufts the pairs join): capsule against
    capsule (:func:`_tuft_contact`).  The parallel loop runs over clusters, and the tufts of a
    cluster take each sub-step together, so a contact between two tufts sees both where they
    are (a tuft seeing the other at its step-start position would be an explicit coupling at
    the DEM step, unstable: the contact's period, 1e-5 s for polyethylene, is shorter than
    the step).  Tufts that touch no other tuft are clusters of one.
    ``damping``: Cundall's non-viscous damping on the fibre nodes.

    List validity within the step: the candidate lists hold every triangle (sphere) a node
    can reach while the node has moved less than ``budget_w`` (``budget_s``) [m] from
    ``x_build``, its position at the lists' build; the engine checks that only after the step,
    and a tuft that snaps free of a stud edge moves its nodes by more than the skin within one
    step (up to 1.8 mm against a 0.18 mm skin in a bare-fibre run,
    ``validation/grass_fibre_inertia.py``).  A node beyond ``budget_w`` at a sub-step
    therefore tests every wall triangle (the same closest point as its list where the list
    still holds, so nothing changes where no node escapes); the sphere-segment slots carry
    their contact histories and cannot be rebuilt here, so a node beyond ``budget_s`` is
    counted (the second count), and the lists are rebuilt after the step.  The budget is a
    bound, not a miss: the segments of such a node are tested against every sphere, and a
    sphere that overlaps one with no slot for the pair is a contact outside the lists.  It
    acts at once with the law of the listed contacts, without history (as every new contact
    starts; it gets its slot, and its history, at the rebuild after the step): the force on
    the nodes here, the sub-step average on the sphere through ``fs_extra`` (per sphere,
    force and torque, filled after the parallel loop in the clusters' order, so the same in
    any thread count; ``fs_extra_ids`` the rows written, zeroed at the next call).  Each
    cluster holds up to :data:`UNLISTED_PER_CLUSTER` such spheres a step; one more is left
    out and counted (the fourth count), never half applied.
    """
    x, v, m, free, node_start, seg_a, seg_b, seg_l0, seg_ks, seg_prev, seg_next, seg_start, bend, bend_kb, \
        bend_start, ext = fib
    nw_start, nw_tri, fw_fs, fw_n, fw_on, fw_f, fw_q, fw_tri, fw_wt, sw_fs, sw_n, sw_on, sw_f, sw_q, sw_tri, sw_wt, \
        sw_s = fwall
    n_walls = fw_on.shape[1]
    seg_walls = sw_on.shape[0] > 0
    tp_start, tp_seg, tp_oth, tp_fs, tp_n, tp_on, cl_start, cl_tuft = ftuft
    ncl = cl_start.shape[0] - 1
    h = dt / n_sub
    bw2 = budget_w * budget_w if budget_w > 0.0 else -1.0
    bs2 = budget_s * budget_s if budget_s > 0.0 else -1.0
    with_spheres = pos.shape[0] > 0
    esc_w = np.zeros(max(ncl, 1), np.int64)
    esc_s = np.zeros(max(ncl, 1), np.int64)
    got_s = np.zeros(max(ncl, 1), np.int64)
    miss_s = np.zeros(max(ncl, 1), np.int64)
    # the contacts outside the lists, per cluster: their spheres and the sub-step average of the force and
    # torque on each (rows written before they are read: no fill needed)
    ex_n = np.zeros(max(ncl, 1), np.int64)
    ex_sph = np.empty((max(ncl, 1), UNLISTED_PER_CLUSTER), np.int64)
    ex_f = np.empty((max(ncl, 1), UNLISTED_PER_CLUSTER, 6))
    for a in range(fs_extra_ids[0]):  # the last call's rows, which the spheres have taken since
        for d in range(6):
            fs_extra[fs_extra_ids[1 + a], d] = 0.0
    fs_extra_ids[0] = 0
    for k in prange(ncl):
        k0, k1 = cl_start[k], cl_start[k + 1]
        rows = 0
        for i in range(k0, k1):
            rows += node_start[cl_tuft[i] + 1] - node_start[cl_tuft[i]]
        F = np.zeros((rows, 3))
        E = np.zeros(rows, np.bool_)  # the node is beyond its wall-candidate list this sub-step
        ES = np.zeros(rows, np.bool_)  # the node is beyond the sphere-segment lists' reach this sub-step
        p = np.empty(3)
        for i in range(k0, k1):
            q = cl_tuft[i]
            n0, n1 = node_start[q], node_start[q + 1]
            c0, c1 = fs_tuft_start[q], fs_tuft_start[q + 1]
            for c in range(c0, c1):
                for d in range(3):
                    fs_f[c, d] = 0.0
                    fs_t[c, d] = 0.0
                fs_valid[c] = 0
            for g in range(n0, n1):
                for w in range(n_walls):
                    fw_f[g, w, 0] = 0.0
                    fw_f[g, w, 1] = 0.0
                    fw_f[g, w, 2] = 0.0
            if seg_walls:
                for s in range(seg_start[q], seg_start[q + 1]):
                    for w in range(n_walls):
                        sw_f[s, w, 0] = 0.0
                        sw_f[s, w, 1] = 0.0
                        sw_f[s, w, 2] = 0.0
        for sub in range(n_sub):
            tau = sub * h
            off = 0
            for i in range(k0, k1):
                q = cl_tuft[i]
                n0, n1 = node_start[q], node_start[q + 1]
                c0, c1 = fs_tuft_start[q], fs_tuft_start[q + 1]
                base = n0 - off  # F's row of node g is g - base
                for a in range(n1 - n0):
                    F[off + a, 0] = ext[n0 + a, 0] + m[n0 + a] * gravity[0]
                    F[off + a, 1] = ext[n0 + a, 1] + m[n0 + a] * gravity[1]
                    F[off + a, 2] = ext[n0 + a, 2] + m[n0 + a] * gravity[2]
                for s in range(seg_start[q], seg_start[q + 1]):
                    a, b = seg_a[s], seg_b[s]
                    ex, ey, ez = x[b, 0] - x[a, 0], x[b, 1] - x[a, 1], x[b, 2] - x[a, 2]
                    L = math.sqrt(ex * ex + ey * ey + ez * ez)
                    f = seg_ks[s] * (L - seg_l0[s]) / L
                    F[a - base, 0] += f * ex
                    F[a - base, 1] += f * ey
                    F[a - base, 2] += f * ez
                    F[b - base, 0] -= f * ex
                    F[b - base, 1] -= f * ey
                    F[b - base, 2] -= f * ez
                for bb in range(bend_start[q], bend_start[q + 1]):
                    _bend_local(F, x, base, bend[bb, 0], bend[bb, 1], bend[bb, 2], bend_kb[bb])
                # sphere contacts at this sub-step
                for c in range(c0, c1):
                    i = fs_sph[c]
                    s = fs_seg[c]
                    r = radius[i]
                    for d in range(3):
                        p[d] = pos[i, d] + vel[i, d] * tau
                    ok, t, qx, qy, qz = segment_contact_owned(p, x, seg_a, seg_b, seg_prev, seg_next, s)
                    dx, dy, dz = p[0] - qx, p[1] - qy, p[2] - qz
                    dist = math.sqrt(dx * dx + dy * dy + dz * dz)
                    un = r + rf - dist
                    if not ok or un <= 0.0 or dist <= 1e-12 * r:
                        if fs_on[c]:
                            fs_on[c] = 0
                            for d in range(3):
                                fs_fs[c, d] = 0.0
                                fs_mr[c, d] = 0.0
                        continue
                    f1x, f1y, f1z, fsx, fsy, fsz, mrx, mry, mrz, nx, ny, nz, a2 = _sphere_segment_law(
                        i, r, s, p, t, dx, dy, dz, dist, un, h, vel, angvel, mass, mat, mprop, fmat, rf, v, m, seg_a,
                        seg_b, fs_on[c], fs_fs[c, 0], fs_fs[c, 1], fs_fs[c, 2], fs_mr[c, 0], fs_mr[c, 1],
                        fs_mr[c, 2], fs_n[c, 0], fs_n[c, 1], fs_n[c, 2])
                    a, b = seg_a[s], seg_b[s]
                    fs_fs[c, 0], fs_fs[c, 1], fs_fs[c, 2] = fsx, fsy, fsz
                    fs_mr[c, 0], fs_mr[c, 1], fs_mr[c, 2] = mrx, mry, mrz
                    fs_n[c, 0], fs_n[c, 1], fs_n[c, 2] = nx, ny, nz
                    fs_on[c] = 1
                    fs_valid[c] += 1
                    _spread_to_nodes(F, a - base, b - base, t, f1x, f1y, f1z)
                    inv_n = 1.0 / n_sub
                    fs_f[c, 0] -= f1x * inv_n
                    fs_f[c, 1] -= f1y * inv_n
                    fs_f[c, 2] -= f1z * inv_n
                    fs_t[c, 0] += (a2 * (ny * f1z - nz * f1y) - mrx) * inv_n
                    fs_t[c, 1] += (a2 * (nz * f1x - nx * f1z) - mry) * inv_n
                    fs_t[c, 2] += (a2 * (nx * f1y - ny * f1x) - mrz) * inv_n
                # where each node stands against its lists' reach
                for g in range(n0, n1):
                    d2 = (x[g, 0] - x_build[g, 0]) ** 2 + (x[g, 1] - x_build[g, 1]) ** 2 \
                        + (x[g, 2] - x_build[g, 2]) ** 2
                    beyond = free[g] and d2 >= bw2
                    E[g - base] = beyond
                    if beyond and n_walls > 0:
                        esc_w[k] += 1
                    ES[g - base] = with_spheres and free[g] and d2 >= bs2
                    if ES[g - base]:
                        esc_s[k] += 1
                # a segment with a node beyond the lists' reach: every sphere, once a segment
                for s in range(seg_start[q], seg_start[q + 1]):
                    if ES[seg_a[s] - base] or ES[seg_b[s] - base]:
                        got, lost = _unlisted_spheres(s, k, base, F, tau, h, n_sub, pos, vel, angvel, radius, mass,
                                                      mat, mprop, fmat, rf, x, v, m, seg_a, seg_b, seg_prev, seg_next,
                                                      fs_seg, fs_sph, c0, c1, ex_n, ex_sph, ex_f)
                        got_s[k] += got
                        miss_s[k] += lost
                # node-wall contacts at this sub-step
                if n_walls > 0:
                    s0, ns = seg_start[q], seg_start[q + 1] - seg_start[q]
                    if seg_walls:
                        for s in range(s0, s0 + ns):
                            esc_seg = E[seg_a[s] - base] | E[seg_b[s] - base]
                            _segment_walls(s, base, F, tau, h, n_sub, x, v, seg_a, seg_b, seg_prev, fmat, rf, mprop,
                                           xv, vv, tris, twall, wall_mat, wall_w, nw_start, nw_tri, sw_fs, sw_n, sw_on,
                                           sw_f, sw_q, (sw_tri, sw_wt, sw_s), esc_seg)
                    for g in range(n0, n1):
                        esc_node = E[g - base]
                        if free[g] and (esc_node or nw_start[g + 1] > nw_start[g]):
                            # the tuft's layout (ghost, root, free nodes): node n0 + j ends segment s0 + j - 2 and
                            # starts segment s0 + j - 1
                            j = g - n0
                            lo_s = s0 + j - 2 if seg_walls and 0 <= j - 2 < ns else -1
                            up_s = s0 + j - 1 if seg_walls and 0 <= j - 1 < ns else -1
                            _node_walls(g, g - base, F, tau, h, n_sub, x, v, fmat, rf, mprop, xv, vv, tris, twall,
                                        wall_mat, wall_w, nw_start, nw_tri, fw_fs, fw_n, fw_on, fw_f, fw_q, fw_tri,
                                        fw_wt, lo_s, up_s, (sw_on, sw_q), esc_node)
                off += n1 - n0
            # tuft-tuft contacts: every tuft of the cluster at this sub-step (positions before any moves)
            if k1 - k0 > 1:
                off = 0
                for i in range(k0, k1):
                    q = cl_tuft[i]
                    n0, n1 = node_start[q], node_start[q + 1]
                    base = n0 - off
                    for c in range(tp_start[q], tp_start[q + 1]):
                        _tuft_contact(c, base, F, h, x, v, seg_a, seg_b, seg_prev, seg_next, fmat, rf, mprop,
                                      tp_seg, tp_oth, tp_fs, tp_n, tp_on)
                    off += n1 - n0
            off = 0
            for i in range(k0, k1):
                q = cl_tuft[i]
                n0, n1 = node_start[q], node_start[q + 1]
                # leapfrog with Cundall damping on the free nodes
                for a in range(n1 - n0):
                    g = n0 + a
                    if free[g]:
                        im = 1.0 / m[g]
                        for d in range(3):
                            acc = F[off + a, d] * im
                            if damping > 0.0:
                                vh = v[g, d] + 0.5 * h * acc
                                sg = 1.0 if acc * vh > 0.0 else (-1.0 if acc * vh < 0.0 else 0.0)
                                acc *= 1.0 - damping * sg
                            v[g, d] += h * acc
                            x[g, d] += h * v[g, d]
                off += n1 - n0
    # serial, in the clusters' order: a sphere's rows from several clusters add up the same way every time
    for k in range(ncl):
        for j in range(ex_n[k]):
            i = ex_sph[k, j]
            for d in range(6):
                fs_extra[i, d] += ex_f[k, j, d]
            if fs_extra_ids[0] < fs_extra_ids.shape[0] - 1:
                fs_extra_ids[1 + fs_extra_ids[0]] = i
                fs_extra_ids[0] += 1
    return esc_w.sum(), esc_s.sum(), got_s.sum(), miss_s.sum()


#: spheres a cluster of tufts may touch outside its lists within one step (each acts on the
#: nodes and the sphere; one more is left out and counted, :func:`fibre_step`)
UNLISTED_PER_CLUSTER = 16


@kernel
def _unlisted_spheres(s, k, base, F, tau, h, n_sub, pos, vel, angvel, radius, mass, mat, mprop, fmat, rf, x, v, m,
                      seg_a, seg_b, seg_prev, seg_next, fs_seg, fs_sph, c0, c1, ex_n, ex_sph, ex_f):
    """The spheres (at pos + vel tau) that overlap segment s, owned by it, with no slot of the
    tuft's lists (``c0:c1``) for the pair: each acts with the listed contacts' law and no
    history, on the nodes (``F``, rows from ``base``) and, through cluster ``k``'s rows of
    ``ex_*``, on the sphere.  Every sphere is tested: this runs only for a segment with a node
    beyond the lists' reach, which is rare.  Returns (contacts acted on, contacts left out for
    want of a row)."""
    p = np.empty(3)
    got = 0
    lost = 0
    inv_n = 1.0 / n_sub
    for i in range(pos.shape[0]):
        r = radius[i]
        for d in range(3):
            p[d] = pos[i, d] + vel[i, d] * tau
        ok, t, qx, qy, qz = segment_contact_owned(p, x, seg_a, seg_b, seg_prev, seg_next, s)
        if not ok:
            continue
        dx, dy, dz = p[0] - qx, p[1] - qy, p[2] - qz
        dist = math.sqrt(dx * dx + dy * dy + dz * dz)
        un = r + rf - dist
        if un <= 0.0 or dist <= 1e-12 * r:
            continue
        listed = False
        for c in range(c0, c1):
            if fs_seg[c] == s and fs_sph[c] == i:
                listed = True
                break
        if listed:
            continue
        row = -1
        for j in range(ex_n[k]):
            if ex_sph[k, j] == i:
                row = j
                break
        if row < 0:
            if ex_n[k] >= ex_sph.shape[1]:
                lost += 1
                continue
            row = ex_n[k]
            ex_n[k] += 1
            ex_sph[k, row] = i
            for d in range(6):
                ex_f[k, row, d] = 0.0
        inv = 1.0 / dist
        f1x, f1y, f1z, _, _, _, mrx, mry, mrz, nx, ny, nz, a2 = _sphere_segment_law(
            i, r, s, p, t, dx, dy, dz, dist, un, h, vel, angvel, mass, mat, mprop, fmat, rf, v, m, seg_a, seg_b,
            np.uint8(0), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, dx * inv, dy * inv, dz * inv)  # no history: the normal is its own last
        a, b = seg_a[s], seg_b[s]
        _spread_to_nodes(F, a - base, b - base, t, f1x, f1y, f1z)
        ex_f[k, row, 0] -= f1x * inv_n
        ex_f[k, row, 1] -= f1y * inv_n
        ex_f[k, row, 2] -= f1z * inv_n
        ex_f[k, row, 3] += (a2 * (ny * f1z - nz * f1y) - mrx) * inv_n
        ex_f[k, row, 4] += (a2 * (nz * f1x - nx * f1z) - mry) * inv_n
        ex_f[k, row, 5] += (a2 * (nx * f1y - ny * f1x) - mrz) * inv_n
        got += 1
    return got, lost


@inline
def _release_wall_contact(on, fs, i, w):
    """Contact (i, w) of a fibre node or segment with wall w is open: its shear history goes."""
    if on[i, w]:
        on[i, w] = 0
        for dd in range(3):
            fs[i, w, dd] = 0.0


@inline
def _fibre_wall_law(on, fs, nrm, i, w, px, py, pz, qx, qy, qz, d, un, vx, vy, vz, fmat, rf, mprop, wall_mat,
                    wall_w, h):
    """The Cundall-Strack law of contact (i, w) between a fibre point p (a node, or a point of a
    segment) and its closest wall point q at distance d [m], overlap un = rf - d [m], relative
    velocity v of the fibre point against the wall's [m/s]: the fibre-wall Ip2 stiffness and
    friction (:func:`contact_properties`, fibre radius rf on both sides), no dashpot or rolling.
    Updates the contact's history (on, shear force fs, normal nrm) and returns the force on the
    wall (body 1) [N]; the fibre takes its opposite.  Shared by node and segment contacts, so
    the two laws cannot drift apart."""
    inv = 1.0 / d
    nx, ny, nz = (px - qx) * inv, (py - qy) * inv, (pz - qz) * inv
    kn, ks, tan_phi, _, _ = contact_properties(mprop, fmat, rf, wall_mat[w], rf)
    w1x, w1y, w1z = wall_w[w, 0], wall_w[w, 1], wall_w[w, 2]
    twist = 0.5 * h * (nx * w1x + ny * w1y + nz * w1z)
    f1x, f1y, f1z, fsx, fsy, fsz, _, _, _ = frict_law(
        on[i, w], fs[i, w, 0], fs[i, w, 1], fs[i, w, 2], 0.0, 0.0, 0.0,
        nrm[i, w, 0], nrm[i, w, 1], nrm[i, w, 2], nx, ny, nz, twist, un, kn, ks, tan_phi, 0.0, 0.0,
        0.0, rf, vx, vy, vz, w1x, w1y, w1z, h)
    fs[i, w, 0], fs[i, w, 1], fs[i, w, 2] = fsx, fsy, fsz
    nrm[i, w, 0], nrm[i, w, 1], nrm[i, w, 2] = nx, ny, nz
    on[i, w] = 1
    return f1x, f1y, f1z


@inline
def _node_walls(g, a, F, tau, h, n_sub, x, v, fmat, rf, mprop, xv, vv, tris, twall, wall_mat, wall_w,
                nw_start, nw_tri, fw_fs, fw_n, fw_on, fw_f, fw_q, fw_tri, fw_wt, lo_s, up_s, sw_seen, esc):
    """Contacts of fibre node g (row a of the tuft's F) with each wall: the closest point
    of the wall's candidate triangles (every triangle when ``esc``: the node has left its
    list's reach), a sphere of radius rf there (wall = body 1).  Where
    one of the node's two segments (``lo_s``, ``up_s``; -1: none) touches the same wall at a
    point between its nodes within rf of this node's wall point, that is the same contact
    (an edge next to the node, seen from the node's sphere and from the segment): the
    segment's, deeper, acts alone.  ``sw_seen``: the segment contacts' (on, wall point)."""
    sw_on, sw_q = sw_seen
    px, py, pz = x[g, 0], x[g, 1], x[g, 2]
    # the candidates ascend in triangle index and the triangles come wall by wall, so each
    # wall's candidates are one run of the list: one pass over it serves every wall
    k, k_hi = (0, tris.shape[0]) if esc else (nw_start[g], nw_start[g + 1])
    for w in range(fw_on.shape[1]):
        best = 1e300
        bt = -1
        bqx = bqy = bqz = 0.0
        bwa = bwb = bwc = 0.0
        while k < k_hi:
            t = k if esc else nw_tri[k]
            if twall[t] != w:
                break
            k += 1
            ia, ib, ic = tris[t, 0], tris[t, 1], tris[t, 2]
            tax, tay, taz = xv[ia, 0] + tau * vv[ia, 0], xv[ia, 1] + tau * vv[ia, 1], xv[ia, 2] + tau * vv[ia, 2]
            tbx, tby, tbz = xv[ib, 0] + tau * vv[ib, 0], xv[ib, 1] + tau * vv[ib, 1], xv[ib, 2] + tau * vv[ib, 2]
            tcx, tcy, tcz = xv[ic, 0] + tau * vv[ic, 0], xv[ic, 1] + tau * vv[ic, 1], xv[ic, 2] + tau * vv[ic, 2]
            # a triangle beyond the contact's range cannot be the contact's (the closest one then
            # is beyond it too, and no contact results): skip the exact test
            if segment_beyond_triangle(px, py, pz, px, py, pz, tax, tay, taz, tbx, tby, tbz, tcx, tcy, tcz, rf):
                continue
            qx, qy, qz, f, wa, wb, wc = closest_point_triangle(px, py, pz, tax, tay, taz, tbx, tby, tbz,
                                                               tcx, tcy, tcz)
            d2 = (px - qx) ** 2 + (py - qy) ** 2 + (pz - qz) ** 2
            # at a tie (an edge shared by two triangles) the lower triangle: the same contact
            # whichever order the triangles were tested in (a list or every triangle)
            if d2 < best or (d2 == best and t < bt):
                best = d2
                bt = t
                bqx, bqy, bqz = qx, qy, qz
                bwa, bwb, bwc = wa, wb, wc
        d = math.sqrt(best) if bt >= 0 else 1e300
        un = rf - d
        same = False
        for ss in (lo_s, up_s):
            if ss >= 0 and sw_on[ss, w] and ((sw_q[ss, w, 0] - bqx) ** 2 + (sw_q[ss, w, 1] - bqy) ** 2
                                             + (sw_q[ss, w, 2] - bqz) ** 2) < rf * rf:
                same = True
        if bt < 0 or un <= 0.0 or d <= 1e-12 * rf or same:
            _release_wall_contact(fw_on, fw_fs, g, w)
            continue
        ia, ib, ic = tris[bt, 0], tris[bt, 1], tris[bt, 2]
        vx = v[g, 0] - (bwa * vv[ia, 0] + bwb * vv[ib, 0] + bwc * vv[ic, 0])
        vy = v[g, 1] - (bwa * vv[ia, 1] + bwb * vv[ib, 1] + bwc * vv[ic, 1])
        vz = v[g, 2] - (bwa * vv[ia, 2] + bwb * vv[ib, 2] + bwc * vv[ic, 2])
        f1x, f1y, f1z = _fibre_wall_law(fw_on, fw_fs, fw_n, g, w, px, py, pz, bqx, bqy, bqz, d, un, vx, vy, vz,
                                        fmat, rf, mprop, wall_mat, wall_w, h)
        F[a, 0] -= f1x
        F[a, 1] -= f1y
        F[a, 2] -= f1z
        fw_f[g, w, 0] += f1x / n_sub
        fw_f[g, w, 1] += f1y / n_sub
        fw_f[g, w, 2] += f1z / n_sub
        fw_q[g, w, 0], fw_q[g, w, 1], fw_q[g, w, 2] = bqx, bqy, bqz
        fw_tri[g, w] = bt
        fw_wt[g, w, 0], fw_wt[g, w, 1], fw_wt[g, w, 2] = bwa, bwb, bwc


@inline
def _segment_walls(s, n0, F, tau, h, n_sub, x, v, seg_a, seg_b, seg_prev, fmat, rf, mprop, xv, vv, tris, twall,
                   wall_mat, wall_w, nw_start, nw_tri, sw_fs, sw_n, sw_on, sw_f, sw_q, sw_at, esc):
    """Contacts of segment s (a capsule of radius rf) with each wall where the wall's closest
    point to the segment lies strictly between its two nodes: an edge or a corner of the mesh
    across the fibre, which the node spheres of :func:`_node_walls` miss when it presses
    between them.  Where the closest point is a node (a face, or an edge at a node) the
    node's contact has it, so no contact is counted twice.  The candidates are the two
    nodes' (built with a reach of half a segment more; a triangle in both lists is tested
    once; every triangle once when ``esc``: a node has left its list's reach); the force on the
    fibre is split onto
    the nodes by the linear weights of the point (force and moment conserved).  An edge next
    to a node, inside the bend, is closest to both segments there: the segments are taken
    in order and the lower one's contact (this sub-step, the same wall, its wall point within
    rf of this one's) acts alone.  ``sw_at``: where each contact is (triangle, its weights, the
    segment's parameter)."""
    sw_tri, sw_wt, sw_s = sw_at
    a, b = seg_a[s], seg_b[s]
    ax_, ay_, az_ = x[a, 0], x[a, 1], x[a, 2]
    bx_, by_, bz_ = x[b, 0], x[b, 1], x[b, 2]
    # each wall's candidates are one run of each list (as for the nodes): a running position
    # in each list, and in node a's for the merge walk, serves every wall in one pass
    k0, k0_hi = (0, tris.shape[0]) if esc else (nw_start[a], nw_start[a + 1])
    k1, k1_hi = nw_start[b], nw_start[b + 1]
    pa = nw_start[a]  # node b's triangles that node a's list holds were tested already
    for w in range(sw_on.shape[1]):
        best = 1e300
        bt = -1
        bs = 0.0
        bqx = bqy = bqz = 0.0
        bwa = bwb = bwc = 0.0
        for side in range(1 if esc else 2):
            while (k0 < k0_hi) if side == 0 else (k1 < k1_hi):
                if side == 0:
                    t = k0 if esc else nw_tri[k0]
                else:
                    t = nw_tri[k1]
                if twall[t] != w:
                    break
                if side == 0:
                    k0 += 1
                else:
                    k1 += 1
                    # both lists are in increasing triangle order: one merge walk
                    while pa < nw_start[a + 1] and nw_tri[pa] < t:
                        pa += 1
                    if pa < nw_start[a + 1] and nw_tri[pa] == t:
                        continue
                ia, ib, ic = tris[t, 0], tris[t, 1], tris[t, 2]
                tax, tay, taz = xv[ia, 0] + tau * vv[ia, 0], xv[ia, 1] + tau * vv[ia, 1], xv[ia, 2] + tau * vv[ia, 2]
                tbx, tby, tbz = xv[ib, 0] + tau * vv[ib, 0], xv[ib, 1] + tau * vv[ib, 1], xv[ib, 2] + tau * vv[ib, 2]
                tcx, tcy, tcz = xv[ic, 0] + tau * vv[ic, 0], xv[ic, 1] + tau * vv[ic, 1], xv[ic, 2] + tau * vv[ic, 2]
                # as for the nodes: a triangle beyond the capsule's radius cannot hold its contact
                if segment_beyond_triangle(ax_, ay_, az_, bx_, by_, bz_, tax, tay, taz, tbx, tby, tbz,
                                           tcx, tcy, tcz, rf):
                    continue
                ss, qx, qy, qz, wa, wb, wc, d2 = closest_segment_triangle(
                    ax_, ay_, az_, bx_, by_, bz_, tax, tay, taz, tbx, tby, tbz, tcx, tcy, tcz)
                if d2 < best or (d2 == best and t < bt):  # a tie: the lower triangle, as for nodes
                    best = d2
                    bt = t
                    bs = ss
                    bqx, bqy, bqz = qx, qy, qz
                    bwa, bwb, bwc = wa, wb, wc
        d = math.sqrt(best) if bt >= 0 else 1e300
        un = rf - d
        lower = seg_prev[s]
        same = lower >= 0 and sw_on[lower, w] == 1 and ((sw_q[lower, w, 0] - bqx) ** 2 + (sw_q[lower, w, 1] - bqy) ** 2
                                                      + (sw_q[lower, w, 2] - bqz) ** 2) < rf * rf
        # a piercing segment (d = 0) has no normal: its nodes' contacts push it back
        if bt < 0 or un <= 0.0 or d <= 1e-12 * rf or bs <= 0.0 or bs >= 1.0 or same:
            _release_wall_contact(sw_on, sw_fs, s, w)
            continue
        px = ax_ + bs * (bx_ - ax_)
        py = ay_ + bs * (by_ - ay_)
        pz = az_ + bs * (bz_ - az_)
        ia, ib, ic = tris[bt, 0], tris[bt, 1], tris[bt, 2]
        wa_, wb_ = 1.0 - bs, bs
        vx = wa_ * v[a, 0] + wb_ * v[b, 0] - (bwa * vv[ia, 0] + bwb * vv[ib, 0] + bwc * vv[ic, 0])
        vy = wa_ * v[a, 1] + wb_ * v[b, 1] - (bwa * vv[ia, 1] + bwb * vv[ib, 1] + bwc * vv[ic, 1])
        vz = wa_ * v[a, 2] + wb_ * v[b, 2] - (bwa * vv[ia, 2] + bwb * vv[ib, 2] + bwc * vv[ic, 2])
        f1x, f1y, f1z = _fibre_wall_law(sw_on, sw_fs, sw_n, s, w, px, py, pz, bqx, bqy, bqz, d, un, vx, vy, vz,
                                        fmat, rf, mprop, wall_mat, wall_w, h)
        F[a - n0, 0] -= wa_ * f1x
        F[a - n0, 1] -= wa_ * f1y
        F[a - n0, 2] -= wa_ * f1z
        F[b - n0, 0] -= wb_ * f1x
        F[b - n0, 1] -= wb_ * f1y
        F[b - n0, 2] -= wb_ * f1z
        sw_f[s, w, 0] += f1x / n_sub
        sw_f[s, w, 1] += f1y / n_sub
        sw_f[s, w, 2] += f1z / n_sub
        sw_q[s, w, 0], sw_q[s, w, 1], sw_q[s, w, 2] = bqx, bqy, bqz
        sw_tri[s, w] = bt
        sw_wt[s, w, 0], sw_wt[s, w, 1], sw_wt[s, w, 2] = bwa, bwb, bwc
        sw_s[s, w] = bs


@inline
def _tuft_contact(c, base, F, h, x, v, seg_a, seg_b, seg_prev, seg_next, fmat, rf, mprop, tp_seg, tp_oth, tp_fs,
                  tp_n, tp_on):
    """Contact c of a tuft's segment with another tuft's (both where they stand at this
    sub-step: the two tufts are in one cluster and step together): two capsules of radius rf,
    overlap 2 rf - distance of the axes, the Cundall-Strack law with the fibre's own friction;
    the force on this tuft's segment goes to its nodes by the point's weights (F's row of node
    g is g - base).  The other tuft's copy of the pair computes the same contact from the same
    positions, so action and reaction are equal and opposite.  Where the closest point is a
    node shared by two segments (of either tuft), the contact belongs to one of them: the lower
    segment's, kept only if the upper one's closest point is that node too (the sphere-segment
    rule), so a contact is never counted twice."""
    s, o = tp_seg[c], tp_oth[c]
    a, b = seg_a[s], seg_b[s]
    oa, ob = seg_a[o], seg_b[o]
    p1x, p1y, p1z, q1x, q1y, q1z = x[a, 0], x[a, 1], x[a, 2], x[b, 0], x[b, 1], x[b, 2]
    p2x, p2y, p2z, q2x, q2y, q2z = x[oa, 0], x[oa, 1], x[oa, 2], x[ob, 0], x[ob, 1], x[ob, 2]
    ss, tt, d2 = closest_segments(p1x, p1y, p1z, q1x, q1y, q1z, p2x, p2y, p2z, q2x, q2y, q2z)
    ok = d2 < 4.0 * rf * rf
    if ok and ss <= 0.0 and seg_prev[s] >= 0:
        ok = False
    if ok and ss >= 1.0 and seg_next[s] >= 0:
        nb = seg_b[seg_next[s]]
        s2, _, _ = closest_segments(q1x, q1y, q1z, x[nb, 0], x[nb, 1], x[nb, 2], p2x, p2y, p2z, q2x, q2y, q2z)
        ok = s2 <= 0.0
    if ok and tt <= 0.0 and seg_prev[o] >= 0:
        ok = False
    if ok and tt >= 1.0 and seg_next[o] >= 0:
        nb = seg_b[seg_next[o]]
        _, t2, _ = closest_segments(p1x, p1y, p1z, q1x, q1y, q1z, q2x, q2y, q2z, x[nb, 0], x[nb, 1], x[nb, 2])
        ok = t2 <= 0.0
    d = math.sqrt(d2)
    if not ok or d <= 1e-12 * rf:
        if tp_on[c]:
            tp_on[c] = 0
            for dd in range(3):
                tp_fs[c, dd] = 0.0
        return
    un = 2.0 * rf - d
    # the other tuft's point is body 1, this one's body 2 (normal from 1 to 2)
    cx1, cy1, cz1 = p2x + tt * (q2x - p2x), p2y + tt * (q2y - p2y), p2z + tt * (q2z - p2z)
    cx2, cy2, cz2 = p1x + ss * (q1x - p1x), p1y + ss * (q1y - p1y), p1z + ss * (q1z - p1z)
    inv = 1.0 / d
    nx, ny, nz = (cx2 - cx1) * inv, (cy2 - cy1) * inv, (cz2 - cz1) * inv
    kn, ks, tan_phi, _, _ = contact_properties(mprop, fmat, rf, fmat, rf)
    wa, wb = 1.0 - ss, ss
    ua, ub = 1.0 - tt, tt
    vx = wa * v[a, 0] + wb * v[b, 0] - (ua * v[oa, 0] + ub * v[ob, 0])
    vy = wa * v[a, 1] + wb * v[b, 1] - (ua * v[oa, 1] + ub * v[ob, 1])
    vz = wa * v[a, 2] + wb * v[b, 2] - (ua * v[oa, 2] + ub * v[ob, 2])
    f1x, f1y, f1z, fsx, fsy, fsz, _, _, _ = frict_law(
        tp_on[c], tp_fs[c, 0], tp_fs[c, 1], tp_fs[c, 2], 0.0, 0.0, 0.0, tp_n[c, 0], tp_n[c, 1], tp_n[c, 2],
        nx, ny, nz, 0.0, un, kn, ks, tan_phi, 0.0, 0.0, 0.0, rf, vx, vy, vz, 0.0, 0.0, 0.0, h)
    tp_fs[c, 0], tp_fs[c, 1], tp_fs[c, 2] = fsx, fsy, fsz
    tp_n[c, 0], tp_n[c, 1], tp_n[c, 2] = nx, ny, nz
    tp_on[c] = 1
    F[a - base, 0] -= wa * f1x
    F[a - base, 1] -= wa * f1y
    F[a - base, 2] -= wa * f1z
    F[b - base, 0] -= wb * f1x
    F[b - base, 1] -= wb * f1y
    F[b - base, 2] -= wb * f1z


@kernel
def _tuft_pair_distances(x, seg_a, seg_b, i, j):
    out = np.empty(i.shape[0])
    for k in range(i.shape[0]):
        a, b, c, d = seg_a[i[k]], seg_b[i[k]], seg_a[j[k]], seg_b[j[k]]
        _, _, d2 = closest_segments(x[a, 0], x[a, 1], x[a, 2], x[b, 0], x[b, 1], x[b, 2],
                                    x[c, 0], x[c, 1], x[c, 2], x[d, 0], x[d, 1], x[d, 2])
        out[k] = math.sqrt(d2)
    return out


def build_tuft_pairs(fibres, skin, old=None):
    """Tuft-tuft contact candidates: every directed pair (segment of one tuft, segment of
    another) whose axes are closer than 2 rf + skin, CSR by the first segment's tuft, with
    the shear history of ``old`` (the previous lists) carried over pair by pair.  Returns
    ``ftuft`` of :func:`fibre_step`: (start, seg, other, shear, normal, on)."""
    from scipy.spatial import cKDTree
    f = fibres
    rf = f.spec.radius_m
    nseg = f.n_segments
    mid = 0.5 * (f.x[f.seg_a] + f.x[f.seg_b])
    half = 0.5 * float(np.max(np.linalg.norm(f.x[f.seg_b] - f.x[f.seg_a], axis=1))) if nseg else 0.0
    ij = cKDTree(mid).query_pairs(2.0 * rf + skin + 2.0 * half, output_type="ndarray") if nseg else \
        np.zeros((0, 2), np.int64)
    i, j = ij[:, 0].astype(np.int64), ij[:, 1].astype(np.int64)
    keep = f.seg_tuft[i] != f.seg_tuft[j]
    i, j = i[keep], j[keep]
    near = _tuft_pair_distances(f.x, f.seg_a, f.seg_b, i, j) < 2.0 * rf + skin
    i, j = i[near], j[near]
    own, oth = np.concatenate([i, j]), np.concatenate([j, i])
    order = np.lexsort((oth, own))
    own, oth = own[order], oth[order]
    start = np.concatenate([[0], np.cumsum(np.bincount(f.seg_tuft[own], minlength=f.n_tufts))]).astype(np.int64)
    m = len(own)
    fs, nn, on = np.zeros((m, 3)), np.zeros((m, 3)), np.zeros(m, np.uint8)
    if old is not None and len(old[1]) and m:
        key_old = old[1] * nseg + old[2]
        key_new = own * nseg + oth
        pos = np.minimum(np.searchsorted(key_old, key_new), len(key_old) - 1)
        hit = key_old[pos] == key_new
        src = pos[hit]
        dst = np.nonzero(hit)[0]
        fs[dst], nn[dst], on[dst] = old[3][src], old[4][src], old[5][src]
    # clusters: the tufts joined by candidate pairs step together (connected components)
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    tq = f.seg_tuft
    g = coo_matrix((np.ones(m), (tq[own], tq[oth])), shape=(f.n_tufts, f.n_tufts))
    _, label = connected_components(g, directed=False)
    cl_tuft = np.argsort(label, kind="stable").astype(np.int64)
    cl_start = np.concatenate([[0], np.cumsum(np.bincount(label))]).astype(np.int64)
    return start, own, oth, fs, nn, on, cl_start, cl_tuft


def empty_tuft_pairs(n_tufts=0):
    """``ftuft`` of :func:`fibre_step` with no tuft-tuft contacts: every tuft its own
    cluster."""
    z3 = np.zeros((0, 3))
    return (np.zeros(n_tufts + 1, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64), z3, z3.copy(),
            np.zeros(0, np.uint8), np.arange(n_tufts + 1, dtype=np.int64), np.arange(n_tufts, dtype=np.int64))


@kernel
def fibre_wall_records(step, tris, wall_p, wall_R, fwall, rec_force, rec_torque, vertex_force, accumulate_vertex):
    """Serial: add the fibres' sub-step average forces on each wall to its force and torque
    record (about its pivot, at the contact point) and, on request, to the vertex forces
    (body frame, barycentric weights of the last sub-step's point)."""
    nw_start, nw_tri, fw_fs, fw_n, fw_on, fw_f, fw_q, fw_tri, fw_wt, sw_fs, sw_n, sw_on, sw_f, sw_q, sw_tri, sw_wt, \
        sw_s = fwall
    _add_fibre_wall_loads(step, fw_f, fw_tri, fw_q, fw_wt, tris, wall_p, wall_R, rec_force, rec_torque, vertex_force,
                          accumulate_vertex)  # the nodes'
    _add_fibre_wall_loads(step, sw_f, sw_tri, sw_q, sw_wt, tris, wall_p, wall_R, rec_force, rec_torque, vertex_force,
                          accumulate_vertex)  # the segments'


@inline
def _add_fibre_wall_loads(step, f, tri, q, wt, tris, wall_p, wall_R, rec_force, rec_torque, vertex_force,
                          accumulate_vertex):
    """Add each (contact, wall) row's force on the wall ``f`` at its point ``q`` (triangle
    ``tri``, weights ``wt``) to the wall records; rows of zero force are no contact."""
    for g in range(f.shape[0]):
        for w in range(f.shape[1]):
            fx, fy, fz = f[g, w, 0], f[g, w, 1], f[g, w, 2]
            if fx == 0.0 and fy == 0.0 and fz == 0.0:
                continue
            add_wall_load(step, w, tri[g, w], fx, fy, fz, q[g, w, 0], q[g, w, 1], q[g, w, 2], wt[g, w, 0], wt[g, w, 1],
                          wt[g, w, 2], tris, wall_p, wall_R, rec_force, rec_torque, vertex_force, accumulate_vertex)

@inline
def _bend_local(F, x, n0, i, j, k, kb):
    """Bending forces of the node triple (i, j, k), V = kb (1 - cos theta):
    F_n = kb d(cos theta)/dx_n, added to the tuft-local force array F (rows offset by n0)."""
    e1x, e1y, e1z = x[j, 0] - x[i, 0], x[j, 1] - x[i, 1], x[j, 2] - x[i, 2]
    e2x, e2y, e2z = x[k, 0] - x[j, 0], x[k, 1] - x[j, 1], x[k, 2] - x[j, 2]
    l1 = math.sqrt(e1x * e1x + e1y * e1y + e1z * e1z)
    l2 = math.sqrt(e2x * e2x + e2y * e2y + e2z * e2z)
    u1x, u1y, u1z = e1x / l1, e1y / l1, e1z / l1
    u2x, u2y, u2z = e2x / l2, e2y / l2, e2z / l2
    c = u1x * u2x + u1y * u2y + u1z * u2z
    # d c / d e1 = (u2 - c u1) / l1 ; d c / d e2 = (u1 - c u2) / l2 ; e1 = x_j - x_i, e2 = x_k - x_j
    g1x, g1y, g1z = kb * (u2x - c * u1x) / l1, kb * (u2y - c * u1y) / l1, kb * (u2z - c * u1z) / l1
    g2x, g2y, g2z = kb * (u1x - c * u2x) / l2, kb * (u1y - c * u2y) / l2, kb * (u1z - c * u2z) / l2
    i -= n0
    j -= n0
    k -= n0
    F[i, 0] -= g1x
    F[i, 1] -= g1y
    F[i, 2] -= g1z
    F[j, 0] += g1x - g2x
    F[j, 1] += g1y - g2y
    F[j, 2] += g1z - g2z
    F[k, 0] += g2x
    F[k, 1] += g2y
    F[k, 2] += g2z


@kernel
def fibre_energy(x, v, m, free, seg_a, seg_b, seg_l0, seg_ks, bend, bend_kb, gravity):
    ke = 0.0
    pg = 0.0
    for g in range(x.shape[0]):
        if free[g]:
            ke += 0.5 * m[g] * (v[g, 0] ** 2 + v[g, 1] ** 2 + v[g, 2] ** 2)
            pg -= m[g] * (gravity[0] * x[g, 0] + gravity[1] * x[g, 1] + gravity[2] * x[g, 2])
    es = 0.0
    for s in range(seg_a.shape[0]):
        a, b = seg_a[s], seg_b[s]
        L = math.sqrt((x[b, 0] - x[a, 0]) ** 2 + (x[b, 1] - x[a, 1]) ** 2 + (x[b, 2] - x[a, 2]) ** 2)
        es += 0.5 * seg_ks[s] * (L - seg_l0[s]) ** 2
    eb = 0.0
    for k in range(bend.shape[0]):
        i, j, l = bend[k, 0], bend[k, 1], bend[k, 2]
        e1 = x[j] - x[i]
        e2 = x[l] - x[j]
        c = (e1[0] * e2[0] + e1[1] * e2[1] + e1[2] * e2[2]) / math.sqrt(
            (e1 ** 2).sum() * (e2 ** 2).sum())
        eb += bend_kb[k] * (1.0 - c)
    return {"kinetic_J": ke, "stretch_J": es, "bend_J": eb, "gravity_J": pg}


@kernel(parallel=True)
def build_fibre_slots(pos, radius, skin, x, seg_a, seg_b, rf, seg_tuft, n_tufts, cell_lo, cell, dims, cell_start,
                      cell_items):
    """Sphere-segment candidates closer than r + rf + skin, ordered by tuft then sphere:
    (slot_seg, slot_sph, tuft_start).  Segments are binned by the (x, y) column of their
    midpoint (``cell_*``: a 2-D grid, cells larger than a segment plus the reach)."""
    n = pos.shape[0]
    counts = np.zeros(n, dtype=np.int64)
    for q in prange(n):
        # the loop index is int64 where Numba types the kernel and uint64 in the function it outlines for
        # the threads, and literal flags are types of their own: cast, so that _scan_segments compiles once
        i = np.int64(q)
        counts[i] = _scan_segments(i, pos, radius, skin, x, seg_a, seg_b, rf, cell_lo, cell, dims, cell_start,
                                   cell_items, counts, np.int64(0), np.bool_(False))
    start = np.zeros(n + 1, dtype=np.int64)
    for i in range(n):
        start[i + 1] = start[i] + counts[i]
    tmp = np.empty(start[n], dtype=np.int64)
    for q in prange(n):
        i = np.int64(q)
        _scan_segments(i, pos, radius, skin, x, seg_a, seg_b, rf, cell_lo, cell, dims, cell_start, cell_items,
                       tmp, start[i], np.bool_(True))
    m = start[n]
    sph = np.empty(m, dtype=np.int64)
    for i in range(n):
        for k in range(start[i], start[i + 1]):
            sph[k] = i
    # order by tuft (counting sort, stable: by tuft, then sphere, then segment)
    tc = np.zeros(n_tufts + 1, dtype=np.int64)
    for k in range(m):
        tc[seg_tuft[tmp[k]] + 1] += 1
    for q in range(n_tufts):
        tc[q + 1] += tc[q]
    fill = tc[:-1].copy()
    out_seg = np.empty(m, dtype=np.int64)
    out_sph = np.empty(m, dtype=np.int64)
    for k in range(m):
        q = seg_tuft[tmp[k]]
        out_seg[fill[q]] = tmp[k]
        out_sph[fill[q]] = sph[k]
        fill[q] += 1
    return out_seg, out_sph, tc


@kernel
def _scan_segments(i, pos, radius, skin, x, seg_a, seg_b, rf, cell_lo, cell, dims, cell_start, cell_items, out, k0,
                   write):
    k = k0
    rr = radius[i] + rf + skin
    px, py, pz = pos[i, 0], pos[i, 1], pos[i, 2]
    cx = int(math.floor((px - cell_lo[0]) / cell))
    cy = int(math.floor((py - cell_lo[1]) / cell))
    for gx in range(max(cx - 1, 0), min(cx + 2, dims[0])):
        for gy in range(max(cy - 1, 0), min(cy + 2, dims[1])):
            c = gx * dims[1] + gy
            for a in range(cell_start[c], cell_start[c + 1]):
                s = cell_items[a]
                ia, ib = seg_a[s], seg_b[s]
                t, qx, qy, qz = _closest_on_segment(px, py, pz, x[ia, 0], x[ia, 1], x[ia, 2], x[ib, 0], x[ib, 1],
                                                    x[ib, 2])
                if (px - qx) ** 2 + (py - qy) ** 2 + (pz - qz) ** 2 < rr * rr:
                    if write:
                        out[k] = s
                    k += 1
    return k - k0


def bin_segments(x, seg_a, seg_b, reach):
    """2-D (x, y) grid of segment midpoints: (lo, cell, dims, cell_start, cell_items).
    The cell is at least the longest segment plus ``reach``, so a sphere's 3 x 3 columns
    hold every segment within reach of it."""
    mid = 0.5 * (x[seg_a] + x[seg_b])
    seglen = np.linalg.norm(x[seg_b] - x[seg_a], axis=1).max() if len(seg_a) else 0.0
    cell = max(seglen + 2.0 * reach, 1e-6)
    lo = mid[:, :2].min(axis=0) - cell
    dims = np.maximum(np.ceil((mid[:, :2].max(axis=0) + cell - lo) / cell).astype(np.int64), 1)
    ij = np.floor((mid[:, :2] - lo) / cell).astype(np.int64)
    cid = ij[:, 0] * dims[1] + ij[:, 1]
    order = np.argsort(cid, kind="stable")
    counts = np.bincount(cid, minlength=int(dims[0] * dims[1]))
    cell_start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return lo, float(cell), dims, cell_start, order.astype(np.int64)


def empty_arrays():
    """:meth:`FibreSet.arrays` of no fibres (same types, zero length)."""
    z3 = np.zeros((0, 3))
    zi = np.zeros(0, np.int64)
    return (z3, z3.copy(), np.zeros(0), np.zeros(0, np.uint8), np.zeros(1, np.int64), zi, zi.copy(), np.zeros(0),
            np.zeros(0), zi.copy(), zi.copy(), np.zeros(1, np.int64), np.zeros((0, 3), np.int64), np.zeros(0),
            np.zeros(1, np.int64), z3.copy())


#: entries of the ``fwall`` tuple of :func:`fibre_step` (node CSR of candidate triangles, the
#: per (node, wall) state, then the per (segment, wall) state)
FWALL_LEN = 17


def empty_wall_slots(n_nodes, n_walls, n_segments=0):
    """Fibre-wall contact state with no candidates (``fwall`` of :func:`fibre_step`): per
    (node, wall) shear, normal, on, force on the wall, point, triangle, weights; then the same
    per (segment, wall) and the segment parameter of the point (``n_segments = 0``: no
    segment-wall contacts)."""
    def state(n):
        return (np.zeros((n, n_walls, 3)), np.zeros((n, n_walls, 3)), np.zeros((n, n_walls), np.uint8),
                np.zeros((n, n_walls, 3)), np.zeros((n, n_walls, 3)), np.full((n, n_walls), -1, np.int64),
                np.zeros((n, n_walls, 3)))
    return ((np.zeros(n_nodes + 1, np.int64), np.zeros(0, np.int64)) + state(n_nodes) + state(n_segments)
            + (np.zeros((n_segments, n_walls)),))


def _no_slots(n_tufts):
    z3 = np.zeros((0, 3))
    return (np.zeros(0, np.int64), np.zeros(0, np.int64), z3, z3.copy(), z3.copy(), np.zeros(0, np.uint8),
            np.zeros(0, np.int64), z3.copy(), z3.copy(), np.zeros(n_tufts + 1, np.int64), np.zeros((0, 6)),
            np.zeros(1, np.int64))


def advance_alone(fibres: FibreSet, dt: float, n_steps: int, n_sub: int, gravity=(0.0, 0.0, 0.0),
                  damping: float | None = None):
    """Advance the tufts with no spheres (verification: cantilevers, vibration, energy)."""
    g = np.asarray(gravity, dtype=np.float64)
    d = fibres.damping if damping is None else float(damping)
    mprop = np.zeros((1, 5))
    z = np.zeros((0, 3))
    zi = np.zeros(0, np.int64)
    slots = _no_slots(fibres.n_tufts)
    arr = fibres.arrays()
    fw = empty_wall_slots(len(fibres.x), 0)
    for _ in range(n_steps):
        fibre_step(dt, n_sub, g, d, arr, 0, fibres.spec.radius_m, z, z, z, np.zeros(0), np.zeros(0), zi, mprop,
                   *slots, z, z, np.zeros((0, 3), np.int64), zi, zi, z, fw, empty_tuft_pairs(fibres.n_tufts),
                   fibres.x, math.inf, math.inf)
