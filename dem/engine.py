"""The DEM step, compiled: Yade's engine sequence without its Python.

One call of :func:`advance` runs up to ``n_steps`` steps and returns early when the
Verlet lists need a rebuild.  Each step (Yade: ForceResetter -> collider ->
InteractionLoop(geometry, physics, law) -> NewtonIntegrator, plus kinematic engines):

1. walls: each wall's rigid pose advances exactly (translation of its pivot, rotation
   about it); its vertices are placed at R (X_ref + u) + t, u the elastic displacement
   set from outside (coupling), with velocities v + w x (x - p) + R du/dt.
2. one parallel region over blocks of sphere pairs (contact geometry + Cundall-Strack
   law, vectorised for materials without dashpot and rolling friction; each pair's
   history and result in one row of 8 doubles, no scatter) and wall vertices (step 1's
   placement);
3. one parallel region over spheres: sphere-wall contacts (closest feature, one contact
   per touched feature), gather of the pair forces, Newton's law with Cundall damping,
   leapfrog update;
4. a serial pass summing each wall's force and torque (and, on request, the force on
   each wall vertex, split by the barycentric weights of the contact point so that force
   and moment are conserved).

Units: SI.  Sources: see :mod:`dem.contact_law` (law, ScGeom kinematics) and
Yade pkg/dem/NewtonIntegrator.cpp (``cundallDamp2nd``: a_k *= 1 - damping *
sign(a_k (v_k + dt a_k / 2)), gravity damped too, Yade's default ``dampGravity``).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .contact_geometry import closest_point_triangle, feature_vertices
from .contact_law import frict_law, frict_law_parts, sphere_sphere_stiffness
from .contact_physics import (POISSON, RESTITUTION, ROLLING, WALL_RADIUS_FACTOR, YOUNG, contact_properties, dashpot,
                              mixed_friction)
from .fibres import fibre_step, fibre_wall_records
from .jit import inline, kernel, prange
from .wall_loads import add_wall_load

# bits of the per-sphere ``blocked`` mask (Yade's blockedDOFs)
BLOCK_X, BLOCK_Y, BLOCK_Z, BLOCK_RX, BLOCK_RY, BLOCK_RZ = 1, 2, 4, 8, 16, 32
BLOCK_ALL = 63


# ------------------------------------------------------------------ the kernels' structures
# What :func:`advance` takes: a handful of named groups of arrays (Numba compiles a
# NamedTuple's fields as if they were separate arguments).  :class:`dem.scene.Scene` owns
# the arrays and builds these views of them for each call.
class Controls(NamedTuple):
    """The run's scalars: time step ``dt`` [s], ``gravity`` [m/s^2] (3,), Cundall ``damping``,
    Verlet ``skin`` [m], ``accumulate_vertex`` (sum the per-vertex wall forces)."""

    dt: float
    gravity: np.ndarray
    damping: float
    skin: float
    accumulate_vertex: bool


class Spheres(NamedTuple):
    """Per sphere: position, velocity [m, m/s] (n, 3), angular velocity [rad/s], radius [m],
    mass [kg], inertia [kg m^2], material id, ``blocked`` DOF mask, position at the last list
    build, and the last step's force [N] and torque [N m] on it (n, 3)."""

    pos: np.ndarray
    vel: np.ndarray
    angvel: np.ndarray
    radius: np.ndarray
    mass: np.ndarray
    inertia: np.ndarray
    mat: np.ndarray
    blocked: np.ndarray
    pos_build: np.ndarray
    force: np.ndarray
    torque: np.ndarray


class Walls(NamedTuple):
    """Every wall's vertices (one global array: reference positions ``Xref``, elastic offset
    ``u`` and its rate ``du`` in the body frame, owning wall ``vwall``, placed positions
    ``xv`` and velocities ``vv``, positions at the last build ``xv_build``), triangles
    ``tris`` and their wall ``twall``; per wall its material ``mat``, pose (``R``, ``t``,
    pivot ``p``) and motion (pivot velocity ``v``, angular velocity ``w`` about ``p``)."""

    Xref: np.ndarray
    u: np.ndarray
    du: np.ndarray
    vwall: np.ndarray
    xv: np.ndarray
    vv: np.ndarray
    xv_build: np.ndarray
    tris: np.ndarray
    twall: np.ndarray
    mat: np.ndarray
    R: np.ndarray
    t: np.ndarray
    p: np.ndarray
    v: np.ndarray
    w: np.ndarray


class Pairs(NamedTuple):
    """The sphere-pair half list (i < j, CSR by i: ``start``; its transpose ``tr_start``,
    ``tr_pair``) with each pair's history: rolling moment ``mr`` (m, 3), in-contact flag
    ``on``, and its row ``c`` (m, 8) = shear force (3), normal (3), normal force, overlap."""

    i: np.ndarray
    j: np.ndarray
    mr: np.ndarray
    on: np.ndarray
    c: np.ndarray
    start: np.ndarray
    tr_start: np.ndarray
    tr_pair: np.ndarray


class WallSlots(NamedTuple):
    """Sphere-triangle candidates (CSR by sphere: ``start``, triangle ``tri``) with the
    contact history (shear force ``fs``, rolling moment ``mr``, normal ``n``, ``on``) and the
    step's results (closest point and barycentric weights ``q`` (s, 6), distance ``d``,
    feature ``feat`` and its vertices ``k``, ``valid`` contact, force ``f`` on the wall)."""

    start: np.ndarray
    tri: np.ndarray
    fs: np.ndarray
    mr: np.ndarray
    n: np.ndarray
    on: np.ndarray
    q: np.ndarray
    d: np.ndarray
    feat: np.ndarray
    k: np.ndarray
    valid: np.ndarray
    f: np.ndarray


class StepRecords(NamedTuple):
    """Per step s: ``force[s, w]`` and ``torque[s, w]`` on wall w [N, N m about its pivot],
    ``contacts[s]`` (sphere-sphere, sphere-wall); ``vertex_force`` (V, 3), the per-vertex
    wall force summed over the steps in each wall's body frame (with accumulate_vertex)."""

    force: np.ndarray
    torque: np.ndarray
    contacts: np.ndarray
    vertex_force: np.ndarray


class FibreState(NamedTuple):
    """The grass (:mod:`dem.fibres`; empty arrays when there is none): ``arrays``
    (:meth:`dem.fibres.FibreSet.arrays`), ``par`` = (material id, radius [m], sub-steps per
    step, damping, skin [m], 1 / mass scaling, tuft-tuft contacts on), ``slots`` (the
    sphere-segment contact slots by tuft and their sphere CSR), ``wall`` (the node- and
    segment-wall contacts), ``tufts`` (the tuft-tuft contact pairs), ``escapes`` (int64[5],
    added to by each step: node sub-steps taken beyond the node's wall-candidate list, which
    then scanned every triangle; steps with any; node sub-steps beyond the sphere-segment
    lists' reach; sphere contact sub-steps found outside those lists and acted on; such
    contacts left out, :func:`dem.fibres.fibre_step`)."""

    arrays: tuple
    par: np.ndarray
    slots: tuple
    wall: tuple
    tufts: tuple
    escapes: np.ndarray


@inline
def _sign(x):
    """sign(x) in {-1, 0, 1}, without branches (the signs in Cundall damping are random)."""
    return (1.0 if x > 0.0 else 0.0) - (1.0 if x < 0.0 else 0.0)


@kernel
def update_wall_poses(dt, wall_R, wall_t, wall_p, wall_v, wall_w):
    """Advance each wall's rigid pose by dt: pivot p += v dt; R <- exp(w dt) R;
    t <- p_new + exp(w dt) (t - p_old).  Exact for constant v, w."""
    nw = wall_R.shape[0]
    for w in range(nw):
        ox, oy, oz = wall_w[w, 0] * dt, wall_w[w, 1] * dt, wall_w[w, 2] * dt
        ang = math.sqrt(ox * ox + oy * oy + oz * oz)
        # element by element: np.eye and an array assigned to a slice (below) cost seconds
        # of compilation (numpy's broadcasting and its shape errors) for nine numbers
        R = np.zeros((3, 3))
        R[0, 0] = 1.0
        R[1, 1] = 1.0
        R[2, 2] = 1.0
        if ang > 0.0:
            kx, ky, kz = ox / ang, oy / ang, oz / ang
            c, s = math.cos(ang), math.sin(ang)
            C = 1.0 - c
            R[0, 0] = c + kx * kx * C
            R[0, 1] = kx * ky * C - kz * s
            R[0, 2] = kx * kz * C + ky * s
            R[1, 0] = ky * kx * C + kz * s
            R[1, 1] = c + ky * ky * C
            R[1, 2] = ky * kz * C - kx * s
            R[2, 0] = kz * kx * C - ky * s
            R[2, 1] = kz * ky * C + kx * s
            R[2, 2] = c + kz * kz * C
        tp = np.empty(3)
        for d in range(3):
            tp[d] = wall_t[w, d] - wall_p[w, d]
            wall_p[w, d] += wall_v[w, d] * dt
        for d in range(3):
            wall_t[w, d] = wall_p[w, d] + R[d, 0] * tp[0] + R[d, 1] * tp[1] + R[d, 2] * tp[2]
        Rn = np.empty((3, 3))
        for a in range(3):
            for b in range(3):
                Rn[a, b] = R[a, 0] * wall_R[w, 0, b] + R[a, 1] * wall_R[w, 1, b] + R[a, 2] * wall_R[w, 2, b]
        for a in range(3):
            for b in range(3):
                wall_R[w, a, b] = Rn[a, b]


@inline
def _place_vertex(k, Xref, u, du, vwall, xv, vv, wall_R, wall_t, wall_p, wall_v, wall_w):
    w = vwall[k]
    X0 = Xref[k, 0] + u[k, 0]
    X1 = Xref[k, 1] + u[k, 1]
    X2 = Xref[k, 2] + u[k, 2]
    for d in range(3):
        xv[k, d] = wall_R[w, d, 0] * X0 + wall_R[w, d, 1] * X1 + wall_R[w, d, 2] * X2 + wall_t[w, d]
    rx = xv[k, 0] - wall_p[w, 0]
    ry = xv[k, 1] - wall_p[w, 1]
    rz = xv[k, 2] - wall_p[w, 2]
    wx, wy, wz = wall_w[w, 0], wall_w[w, 1], wall_w[w, 2]
    vv[k, 0] = wall_v[w, 0] + wy * rz - wz * ry
    vv[k, 1] = wall_v[w, 1] + wz * rx - wx * rz
    vv[k, 2] = wall_v[w, 2] + wx * ry - wy * rx
    for d in range(3):
        vv[k, d] += wall_R[w, d, 0] * du[k, 0] + wall_R[w, d, 1] * du[k, 1] + wall_R[w, d, 2] * du[k, 2]


@inline
def _pair_kinematics(dx, dy, dz, r1, r2, dvx, dvy, dvz, w1x, w1y, w1z, w2x, w2y, w2z, dt):
    """Ig2_Sphere_Sphere_ScGeom for spheres 1 and 2 touching (centre 2 - centre 1 = d,
    v2 - v1 = dv): overlap, unit normal from 1 to 2, the twist dt/2 (w1 + w2).n, and the
    relative velocity of 2 w.r.t. 1 at the contact with avoidGranularRatcheting
    (ScGeom.cpp).  Returns (un, nx, ny, nz, twist, vx, vy, vz)."""
    rs = r1 + r2
    dist = math.sqrt(dx * dx + dy * dy + dz * dz)
    un = rs - dist
    inv = 1.0 / dist
    nx, ny, nz = dx * inv, dy * inv, dz * inv
    twist = 0.5 * dt * (nx * (w1x + w2x) + ny * (w1y + w2y) + nz * (w1z + w2z))
    alpha = rs / (rs - un)
    vx = dvx * alpha + (w2y * (-r2 * nz) - w2z * (-r2 * ny)) - (w1y * (r1 * nz) - w1z * (r1 * ny))
    vy = dvy * alpha + (w2z * (-r2 * nx) - w2x * (-r2 * nz)) - (w1z * (r1 * nx) - w1x * (r1 * nz))
    vz = dvz * alpha + (w2x * (-r2 * ny) - w2y * (-r2 * nx)) - (w1x * (r1 * ny) - w1y * (r1 * nx))
    return un, nx, ny, nz, twist, vx, vy, vz


@inline
def _clear_pair(k, pair_on, pc, pair_mr):
    """A contact that ended: its row and rolling moment to zero (the gather adds zeros)."""
    pair_on[k] = 0
    for d in range(8):
        pc[k, d] = 0.0
    for d in range(3):
        pair_mr[k, d] = 0.0


@inline
def _pair_gap(i, j, k, pos, radius, pair_on, pc, pair_mr):
    """Pair k = (i, j): centre offset d = x_j - x_i and the radii; a pair that does not touch
    has its row cleared if it did (:func:`_clear_pair`).  Returns (apart, dx, dy, dz, r1, r2)."""
    dx = pos[j, 0] - pos[i, 0]
    dy = pos[j, 1] - pos[i, 1]
    dz = pos[j, 2] - pos[i, 2]
    r1 = radius[i]
    r2 = radius[j]
    rs = r1 + r2
    apart = dx * dx + dy * dy + dz * dz >= rs * rs
    if apart and pair_on[k]:
        _clear_pair(k, pair_on, pc, pair_mr)
    return apart, dx, dy, dz, r1, r2


@inline
def _pair_force(i, k, dt, pos, vel, angvel, radius, mass, mat, mprop, pair_j, pair_mr, pair_on, pc):
    """Sphere-sphere contact k (spheres i < j = pair_j[k]): Ig2_Sphere_Sphere_ScGeom +
    Ip2_FrictMat_FrictMat_FrictPhys + Law2_ScGeom_FrictPhys_CundallStrack, with every
    option (dashpot, rolling friction); :func:`_plain_pairs` is the same law, vectorised,
    for materials without them.

    One row of 8 doubles per pair, ``pc[k]`` = (shear force Fs (3), normal n (3), normal
    force fn, overlap un): the contact's history and its result in one cache line.  The
    gather (:func:`phase_spheres`) makes the force on i, F1 = -(fn n + Fs), and the
    torques (r - un/2) n x F1 from it; a pair not in contact has fn = un = 0 and Fs = 0
    (cleared once, when the contact ends), so the gather adds every row without a branch.
    The rolling moment's history is neither read nor written when rolling friction is off.
    Returns whether the spheres touch."""
    j = pair_j[k]
    apart, dx, dy, dz, r1, r2 = _pair_gap(i, j, k, pos, radius, pair_on, pc, pair_mr)
    if apart:
        return False
    rs = r1 + r2
    w1x, w1y, w1z = angvel[i, 0], angvel[i, 1], angvel[i, 2]
    w2x, w2y, w2z = angvel[j, 0], angvel[j, 1], angvel[j, 2]
    dvx, dvy, dvz = vel[j, 0] - vel[i, 0], vel[j, 1] - vel[i, 1], vel[j, 2] - vel[i, 2]
    un, nx, ny, nz, twist, vx, vy, vz = _pair_kinematics(dx, dy, dz, r1, r2, dvx, dvy, dvz,
                                                         w1x, w1y, w1z, w2x, w2y, w2z, dt)
    m1 = mat[i]
    m2 = mat[j]
    kn, ks, tan_phi, e, mur = contact_properties(mprop, m1, r1, m2, r2)
    cn = 0.0
    vn = 0.0
    if e < 1.0:
        cn = dashpot(e, kn, mass[i] * mass[j] / (mass[i] + mass[j]))
        vn = dvx * nx + dvy * ny + dvz * nz
    m0 = m1r = m2r = 0.0
    if mur > 0.0:
        m0, m1r, m2r = pair_mr[k, 0], pair_mr[k, 1], pair_mr[k, 2]
    on = pair_on[k]
    n0 = n1 = n2 = s0 = s1 = s2 = 0.0
    if on:
        s0, s1, s2 = pc[k, 0], pc[k, 1], pc[k, 2]
        n0, n1, n2 = pc[k, 3], pc[k, 4], pc[k, 5]
    fn, fsx, fsy, fsz, mrx, mry, mrz = frict_law_parts(
        on, s0, s1, s2, m0, m1r, m2r, n0, n1, n2, nx, ny, nz, twist, un, kn, ks, tan_phi, cn, vn,
        mur, r1 * r2 / rs, vx, vy, vz, w1x - w2x, w1y - w2y, w1z - w2z, dt)
    pc[k, 0] = fsx
    pc[k, 1] = fsy
    pc[k, 2] = fsz
    pc[k, 3] = nx
    pc[k, 4] = ny
    pc[k, 5] = nz
    pc[k, 6] = fn
    pc[k, 7] = un
    if mur > 0.0:  # without rolling friction the moment stays 0: no traffic
        pair_mr[k, 0] = mrx
        pair_mr[k, 1] = mry
        pair_mr[k, 2] = mrz
    pair_on[k] = 1
    return True


# Pairs per block of the vectorised law (:func:`_plain_pairs`): its staging rows lie
# LANES * 8 = 960 bytes apart, not a multiple of 4 KiB, so that the 34 rows do not fall
# into the same L1 cache sets; a block's staging (34 x 120 doubles, 33 KB) stays in L1.
LANES = 120
NSTAGE = 26  # staged inputs per contact (then the 8 results)


@inline
def _plain_pairs(k0, k1, dt, pos, vel, angvel, radius, mat, mprop, pair_i, pair_j, pair_mr, pair_on, pc):
    """Pairs k0..k1-1 (k1 - k0 <= LANES) with the plain law (no dashpot, no rolling
    friction: every material's restitution 1 and rolling friction 0), the same arithmetic
    as :func:`_pair_force` in three passes: the touching pairs' inputs are gathered into
    a block of contiguous rows (structure of arrays), the law runs over them in one loop
    without branches that LLVM vectorises (four contacts per AVX2 instruction; the rows
    are one allocation with compile-time strides, so it needs no aliasing checks), and
    the results are stored back into each pair's row.  Returns the contacts."""
    st = np.empty((NSTAGE + 8, LANES))
    idx = np.empty(LANES, dtype=np.int64)
    c = 0
    for k in range(k0, k1):
        i = pair_i[k]
        j = pair_j[k]
        apart, dx, dy, dz, r1, r2 = _pair_gap(i, j, k, pos, radius, pair_on, pc, pair_mr)
        if apart:
            continue
        m1 = mat[i]
        m2 = mat[j]
        idx[c] = k
        st[0, c] = dx
        st[1, c] = dy
        st[2, c] = dz
        st[3, c] = r1
        st[4, c] = r2
        st[5, c] = vel[j, 0] - vel[i, 0]
        st[6, c] = vel[j, 1] - vel[i, 1]
        st[7, c] = vel[j, 2] - vel[i, 2]
        st[8, c] = angvel[i, 0]
        st[9, c] = angvel[i, 1]
        st[10, c] = angvel[i, 2]
        st[11, c] = angvel[j, 0]
        st[12, c] = angvel[j, 1]
        st[13, c] = angvel[j, 2]
        st[14, c] = pc[k, 0]
        st[15, c] = pc[k, 1]
        st[16, c] = pc[k, 2]
        st[17, c] = pc[k, 3]
        st[18, c] = pc[k, 4]
        st[19, c] = pc[k, 5]
        st[20, c] = pair_on[k]
        # the stiffness is mixed in the vectorised pass below (contact_properties' formula)
        st[21, c] = mprop[m1, YOUNG]
        st[22, c] = mprop[m1, POISSON]
        st[23, c] = mprop[m2, YOUNG]
        st[24, c] = mprop[m2, POISSON]
        st[25, c] = mixed_friction(mprop, m1, m2)
        c += 1
    for t in range(c):
        r1 = st[3, t]
        r2 = st[4, t]
        w1x, w1y, w1z = st[8, t], st[9, t], st[10, t]
        w2x, w2y, w2z = st[11, t], st[12, t], st[13, t]
        un, nx, ny, nz, twist, vx, vy, vz = _pair_kinematics(
            st[0, t], st[1, t], st[2, t], r1, r2, st[5, t], st[6, t], st[7, t], w1x, w1y, w1z, w2x, w2y, w2z, dt)
        kn, ks = sphere_sphere_stiffness(st[21, t], r1, st[22, t], st[23, t], r2, st[24, t])
        fn, fsx, fsy, fsz, _, _, _ = frict_law_parts(
            st[20, t] != 0.0, st[14, t], st[15, t], st[16, t], 0.0, 0.0, 0.0, st[17, t], st[18, t], st[19, t],
            nx, ny, nz, twist, un, kn, ks, st[25, t], 0.0, 0.0, 0.0, r1 * r2 / (r1 + r2), vx, vy, vz,
            w1x - w2x, w1y - w2y, w1z - w2z, dt)
        st[NSTAGE, t] = fsx
        st[NSTAGE + 1, t] = fsy
        st[NSTAGE + 2, t] = fsz
        st[NSTAGE + 3, t] = nx
        st[NSTAGE + 4, t] = ny
        st[NSTAGE + 5, t] = nz
        st[NSTAGE + 6, t] = fn
        st[NSTAGE + 7, t] = un
    for t in range(c):
        k = idx[t]
        for d in range(8):
            pc[k, d] = st[NSTAGE + d, t]
        pair_on[k] = 1
    return c


@inline
def pair_result(pc, k):
    """Force on sphere i of pair k and n x that force, from its row (see :func:`_pair_force`):
    (f1x, f1y, f1z, cx, cy, cz, un)."""
    nx, ny, nz, fn = pc[k, 3], pc[k, 4], pc[k, 5], pc[k, 6]
    f1x = -(fn * nx + pc[k, 0])
    f1y = -(fn * ny + pc[k, 1])
    f1z = -(fn * nz + pc[k, 2])
    return f1x, f1y, f1z, ny * f1z - nz * f1y, nz * f1x - nx * f1z, nx * f1y - ny * f1x, pc[k, 7]


@inline
def _tri_has(tris, t, a):
    return tris[t, 0] == a or tris[t, 1] == a or tris[t, 2] == a


@inline
def wall_contacts(i, dt, pos, vel, angvel, radius, mass, mat, mprop,
                  xv, vv, tris, twall, wall_mat, wall_w,
                  ws_start, ws_tri, ws_fs, ws_mr, ws_n, ws_on, ws_q, ws_d, ws_feat, ws_k, ws_valid, ws_f):
    """All wall contacts of sphere i (sphere = body 2, wall = body 1 as in Ig2_Facet_Sphere_ScGeom).

    One contact per touched feature: a slot whose closest point lies on an edge or a
    vertex is kept only if every touching triangle that shares that feature also has
    its closest point there (the point is then a true local minimum of the distance to
    the mesh), and only once; a face contact is always kept (coincident points once).
    Contact history follows a contact that moves onto a neighbouring triangle.
    Returns the force and torque on the sphere (fx, fy, fz, tx, ty, tz).
    ``mprop``: the material table (:mod:`dem.contact_physics`).
    """
    s0 = ws_start[i]
    s1 = ws_start[i + 1]
    fx = fy = fz = tx = ty = tz = 0.0
    r = radius[i]
    px, py, pz = pos[i, 0], pos[i, 1], pos[i, 2]
    # A: closest features
    for s in range(s0, s1):
        t = ws_tri[s]
        ia, ib, ic = tris[t, 0], tris[t, 1], tris[t, 2]
        # cheap reject: centroid farther than r + the largest centroid-vertex distance
        gx = (xv[ia, 0] + xv[ib, 0] + xv[ic, 0]) / 3.0
        gy = (xv[ia, 1] + xv[ib, 1] + xv[ic, 1]) / 3.0
        gz = (xv[ia, 2] + xv[ib, 2] + xv[ic, 2]) / 3.0
        ra = (xv[ia, 0] - gx) ** 2 + (xv[ia, 1] - gy) ** 2 + (xv[ia, 2] - gz) ** 2
        rb = (xv[ib, 0] - gx) ** 2 + (xv[ib, 1] - gy) ** 2 + (xv[ib, 2] - gz) ** 2
        rc = (xv[ic, 0] - gx) ** 2 + (xv[ic, 1] - gy) ** 2 + (xv[ic, 2] - gz) ** 2
        reach = r + math.sqrt(max(ra, rb, rc))
        if (px - gx) ** 2 + (py - gy) ** 2 + (pz - gz) ** 2 >= reach * reach:
            ws_d[s] = 2.0 * r + 1.0
            ws_feat[s] = -1
            ws_k[s, 0] = -1
            ws_k[s, 1] = -1
            continue
        qx, qy, qz, f, wa, wb, wc = closest_point_triangle(
            px, py, pz, xv[ia, 0], xv[ia, 1], xv[ia, 2], xv[ib, 0], xv[ib, 1], xv[ib, 2],
            xv[ic, 0], xv[ic, 1], xv[ic, 2])
        ws_q[s, 0] = qx
        ws_q[s, 1] = qy
        ws_q[s, 2] = qz
        ws_q[s, 3] = wa
        ws_q[s, 4] = wb
        ws_q[s, 5] = wc
        ws_d[s] = math.sqrt((px - qx) * (px - qx) + (py - qy) * (py - qy) + (pz - qz) * (pz - qz))
        ws_feat[s] = f
        k0, k1 = feature_vertices(f, ia, ib, ic)
        ws_k[s, 0] = k0
        ws_k[s, 1] = k1
    # B: one contact per feature
    tol = 1e-9 * r
    for s in range(s0, s1):
        ok = ws_d[s] < r and ws_d[s] > 1e-12 * r
        if ok and ws_feat[s] != 0:
            k0, k1 = ws_k[s, 0], ws_k[s, 1]
            for m in range(s0, s1):
                if m == s or ws_d[m] >= r:
                    continue
                tm = ws_tri[m]
                if _tri_has(tris, tm, k0) and _tri_has(tris, tm, k1):
                    if ws_feat[m] == 0 or ws_k[m, 0] != k0 or ws_k[m, 1] != k1:
                        ok = False
                        break
                    if m < s:  # same feature reported by an earlier slot
                        ok = False
                        break
        if ok:
            for m in range(s0, s):
                if ws_valid[m] and abs(ws_q[m, 0] - ws_q[s, 0]) < tol and abs(ws_q[m, 1] - ws_q[s, 1]) < tol \
                        and abs(ws_q[m, 2] - ws_q[s, 2]) < tol:
                    ok = False
                    break
        ws_valid[s] = 1 if ok else 0
    # C: history follows a contact onto a neighbouring triangle of the same wall
    for s in range(s0, s1):
        if ws_valid[s] and not ws_on[s]:
            d = ws_d[s]
            nx, ny, nz = (px - ws_q[s, 0]) / d, (py - ws_q[s, 1]) / d, (pz - ws_q[s, 2]) / d
            best = -1
            bestdot = 0.5
            for m in range(s0, s1):
                if ws_on[m] and not ws_valid[m] and twall[ws_tri[m]] == twall[ws_tri[s]]:
                    dot = nx * ws_n[m, 0] + ny * ws_n[m, 1] + nz * ws_n[m, 2]
                    if dot > bestdot:
                        bestdot = dot
                        best = m
            if best >= 0:
                for dd in range(3):
                    ws_fs[s, dd] = ws_fs[best, dd]
                    ws_mr[s, dd] = ws_mr[best, dd]
                    ws_n[s, dd] = ws_n[best, dd]
                    ws_fs[best, dd] = 0.0
                    ws_mr[best, dd] = 0.0
                ws_on[s] = 1
                ws_on[best] = 0
    # D: forces
    ms = mat[i]
    for s in range(s0, s1):
        if not ws_valid[s]:
            if ws_on[s]:
                ws_on[s] = 0
                for dd in range(3):
                    ws_fs[s, dd] = 0.0
                    ws_mr[s, dd] = 0.0
            ws_f[s, 0] = 0.0
            ws_f[s, 1] = 0.0
            ws_f[s, 2] = 0.0
            continue
        t = ws_tri[s]
        w = twall[t]
        mw = wall_mat[w]
        d = ws_d[s]
        un = r - d
        qx, qy, qz = ws_q[s, 0], ws_q[s, 1], ws_q[s, 2]
        inv = 1.0 / d
        nx, ny, nz = (px - qx) * inv, (py - qy) * inv, (pz - qz) * inv
        # the wall's side of the contact has twice the sphere's radius (WALL_RADIUS_FACTOR)
        kn, ks, tan_phi, e, mur = contact_properties(mprop, ms, r, mw, WALL_RADIUS_FACTOR * r)
        w1x, w1y, w1z = wall_w[w, 0], wall_w[w, 1], wall_w[w, 2]
        w2x, w2y, w2z = angvel[i, 0], angvel[i, 1], angvel[i, 2]
        twist = 0.5 * dt * (nx * (w1x + w2x) + ny * (w1y + w2y) + nz * (w1z + w2z))
        # contact point: midway through the overlap (ScGeom contactPoint)
        a2 = r - 0.5 * un
        cx, cy, cz = px - a2 * nx, py - a2 * ny, pz - a2 * nz
        # wall velocity at the contact point: barycentric at q, plus w x (c - q)
        ia, ib, ic = tris[t, 0], tris[t, 1], tris[t, 2]
        wa, wb, wc = ws_q[s, 3], ws_q[s, 4], ws_q[s, 5]
        vwx = wa * vv[ia, 0] + wb * vv[ib, 0] + wc * vv[ic, 0] + (w1y * (cz - qz) - w1z * (cy - qy))
        vwy = wa * vv[ia, 1] + wb * vv[ib, 1] + wc * vv[ic, 1] + (w1z * (cx - qx) - w1x * (cz - qz))
        vwz = wa * vv[ia, 2] + wb * vv[ib, 2] + wc * vv[ic, 2] + (w1x * (cy - qy) - w1y * (cx - qx))
        rcx, rcy, rcz = cx - px, cy - py, cz - pz
        vsx = vel[i, 0] + (w2y * rcz - w2z * rcy)
        vsy = vel[i, 1] + (w2z * rcx - w2x * rcz)
        vsz = vel[i, 2] + (w2x * rcy - w2y * rcx)
        vx, vy, vz = vsx - vwx, vsy - vwy, vsz - vwz
        cn = 0.0
        if e < 1.0:
            cn = dashpot(e, kn, mass[i])
        f1x, f1y, f1z, fsx, fsy, fsz, mrx, mry, mrz = frict_law(
            ws_on[s], ws_fs[s, 0], ws_fs[s, 1], ws_fs[s, 2], ws_mr[s, 0], ws_mr[s, 1], ws_mr[s, 2],
            ws_n[s, 0], ws_n[s, 1], ws_n[s, 2], nx, ny, nz, twist, un, kn, ks, tan_phi, cn,
            vx * nx + vy * ny + vz * nz, mur, r, vx, vy, vz, w1x - w2x, w1y - w2y, w1z - w2z, dt)
        ws_f[s, 0] = f1x
        ws_f[s, 1] = f1y
        ws_f[s, 2] = f1z
        fx -= f1x
        fy -= f1y
        fz -= f1z
        # torque on the sphere (body 2): (r - un/2) n x F1, minus the rolling moment on body 1
        tx += a2 * (ny * f1z - nz * f1y) - mrx
        ty += a2 * (nz * f1x - nx * f1z) - mry
        tz += a2 * (nx * f1y - ny * f1x) - mrz
        ws_fs[s, 0] = fsx
        ws_fs[s, 1] = fsy
        ws_fs[s, 2] = fsz
        ws_mr[s, 0] = mrx
        ws_mr[s, 1] = mry
        ws_mr[s, 2] = mrz
        ws_n[s, 0] = nx
        ws_n[s, 1] = ny
        ws_n[s, 2] = nz
        ws_on[s] = 1
    return fx, fy, fz, tx, ty, tz


@kernel(parallel=True)
def phase_pairs(dt, sph, mprop, general, pairs, walls):
    """Parallel region 1: every sphere pair's contact (one row per pair, no scatter), in
    blocks of LANES pairs of the half list, vectorised (:func:`_plain_pairs`) when
    ``general`` is None (no material with a dashpot or rolling friction), else pair by pair
    (:func:`_pair_force`); and the placement of every wall vertex at the walls' current
    pose.  ``general`` is None or True (:func:`pair_law`), not a flag: Numba prunes the
    branch of the law not used before typing it, so that a scene compiles one law only.
    Returns the number of sphere pairs in contact (an integer sum: the same in any order)."""
    pos, vel, angvel, radius, mass, mat = sph.pos, sph.vel, sph.angvel, sph.radius, sph.mass, sph.mat
    pair_i, pair_j, pair_mr, pair_on, pc = pairs.i, pairs.j, pairs.mr, pairs.on, pairs.c
    Xref, u, du, vwall, xv, vv = walls.Xref, walls.u, walls.du, walls.vwall, walls.xv, walls.vv
    wall_R, wall_t, wall_p, wall_v, wall_w = walls.R, walls.t, walls.p, walls.v, walls.w
    npair = pair_j.shape[0]
    nv = xv.shape[0]
    nb = (npair + LANES - 1) // LANES
    nvb = (nv + LANES - 1) // LANES
    m = min(nb, nvb)
    ncontact = 0
    # pair blocks and vertex blocks interleaved (then the rest of the longer kind), so that
    # the static split of the loop gives each thread its share of both: a stud mesh has
    # about as many vertices as the thesis bed has spheres, and a vertex is cheap
    for q in prange(nb + nvb):
        if q < 2 * m:
            b = q // 2
            is_pairs = q % 2 == 0
        else:
            b = q - m
            is_pairs = nb > nvb
        c = 0
        if is_pairs:
            k0 = b * LANES
            k1 = min(npair, k0 + LANES)
            if general is None:
                c = _plain_pairs(k0, k1, dt, pos, vel, angvel, radius, mat, mprop, pair_i, pair_j, pair_mr,
                                 pair_on, pc)
            else:
                for k in range(k0, k1):
                    if _pair_force(pair_i[k], k, dt, pos, vel, angvel, radius, mass, mat, mprop, pair_j, pair_mr,
                                   pair_on, pc):
                        c += 1
        else:
            for k in range(b * LANES, min(nv, (b + 1) * LANES)):
                _place_vertex(k, Xref, u, du, vwall, xv, vv, wall_R, wall_t, wall_p, wall_v, wall_w)
        ncontact += c
    return ncontact


@kernel(parallel=True)
def phase_spheres(ctl, sph, mprop, walls, pairs, slots, rolling, store_force, disp2, fib_slots, has_fib):
    """Parallel region 2, per sphere: its wall contacts, the gather of its pair forces
    (and, with ``has_fib``, of its fibre contact slots' sub-step average force and torque,
    ``fs_f``/``fs_t`` through the sphere CSR ``sph_start``/``sph_slot``),
    Newton's law with Cundall damping (Yade cundallDamp2nd, gravity damped) and the
    leapfrog update; disp2[i] = squared displacement since the last list build.
    Returns the largest disp2 [m^2] (a max: the same in any order)."""
    dt, gravity, damping = ctl.dt, ctl.gravity, ctl.damping
    pos, vel, angvel, radius, mass, inertia = sph.pos, sph.vel, sph.angvel, sph.radius, sph.mass, sph.inertia
    mat, blocked, pos_build, sphere_force, sphere_torque = sph.mat, sph.blocked, sph.pos_build, sph.force, sph.torque
    xv, vv, tris, twall, wall_mat, wall_w = walls.xv, walls.vv, walls.tris, walls.twall, walls.mat, walls.w
    pc, pair_mr, pair_start, tr_start, tr_pair = pairs.c, pairs.mr, pairs.start, pairs.tr_start, pairs.tr_pair
    ws_start, ws_tri, ws_fs, ws_mr, ws_n, ws_on = slots.start, slots.tri, slots.fs, slots.mr, slots.n, slots.on
    ws_q, ws_d, ws_feat, ws_k, ws_valid, ws_f = slots.q, slots.d, slots.feat, slots.k, slots.valid, slots.f
    fs_f, fs_t, sph_start, sph_slot, fs_extra = fib_slots[7], fib_slots[8], fib_slots[10], fib_slots[11], fib_slots[13]
    n = pos.shape[0]
    dmax2 = 0.0
    for i in prange(n):
        fx, fy, fz, tx, ty, tz = wall_contacts(
            i, dt, pos, vel, angvel, radius, mass, mat, mprop,
            xv, vv, tris, twall, wall_mat, wall_w,
            ws_start, ws_tri, ws_fs, ws_mr, ws_n, ws_on, ws_q, ws_d, ws_feat, ws_k, ws_valid, ws_f)
        # pairs (i', i) with i' < i, through the transpose list, then i's own CSR range;
        # rows of pairs not in contact are zero (see _pair_force): no branch per pair
        ri = radius[i]
        for a in range(tr_start[i], tr_start[i + 1]):
            k = tr_pair[a]
            f1x, f1y, f1z, cx, cy, cz, un = pair_result(pc, k)
            fx -= f1x
            fy -= f1y
            fz -= f1z
            a2 = ri - 0.5 * un
            tx += a2 * cx
            ty += a2 * cy
            tz += a2 * cz
            if rolling:
                tx -= pair_mr[k, 0]
                ty -= pair_mr[k, 1]
                tz -= pair_mr[k, 2]
        for k in range(pair_start[i], pair_start[i + 1]):
            f1x, f1y, f1z, cx, cy, cz, un = pair_result(pc, k)
            fx += f1x
            fy += f1y
            fz += f1z
            a1 = ri - 0.5 * un
            tx += a1 * cx
            ty += a1 * cy
            tz += a1 * cz
            if rolling:
                tx += pair_mr[k, 0]
                ty += pair_mr[k, 1]
                tz += pair_mr[k, 2]
        if has_fib:
            for a in range(sph_start[i], sph_start[i + 1]):
                c = sph_slot[a]
                fx += fs_f[c, 0]
                fy += fs_f[c, 1]
                fz += fs_f[c, 2]
                tx += fs_t[c, 0]
                ty += fs_t[c, 1]
                tz += fs_t[c, 2]
            # the fibre contacts found outside the lists this step (dem.fibres.fibre_step; zero elsewhere)
            fx += fs_extra[i, 0]
            fy += fs_extra[i, 1]
            fz += fs_extra[i, 2]
            tx += fs_extra[i, 3]
            ty += fs_extra[i, 4]
            tz += fs_extra[i, 5]
        if store_force:
            sphere_force[i, 0] = fx
            sphere_force[i, 1] = fy
            sphere_force[i, 2] = fz
            sphere_torque[i, 0] = tx
            sphere_torque[i, 1] = ty
            sphere_torque[i, 2] = tz
        b = blocked[i]
        im = 1.0 / mass[i]
        ii = 1.0 / inertia[i]
        f3 = (fx, fy, fz)
        t3 = (tx, ty, tz)
        for d in range(3):
            if not (b >> d) & 1:
                acc = f3[d] * im + gravity[d]
                acc *= 1.0 - damping * _sign(acc * (vel[i, d] + 0.5 * dt * acc))
                vel[i, d] += dt * acc
            if not (b >> (3 + d)) & 1:
                aa = t3[d] * ii
                aa *= 1.0 - damping * _sign(aa * (angvel[i, d] + 0.5 * dt * aa))
                angvel[i, d] += dt * aa
        dd2 = 0.0
        for d in range(3):
            pos[i, d] += vel[i, d] * dt
            dd2 += (pos[i, d] - pos_build[i, d]) ** 2
        disp2[i] = dd2
        dmax2 = max(dmax2, dd2)
    return dmax2


@inline
def _book_slots(a, b, step, tris, twall, wall_p, wall_R, ws_tri, ws_q, ws_valid, ws_f, rec_force, rec_torque,
                vertex_force, accumulate_vertex):
    """Book the sphere-wall slots a..b-1 in contact onto their walls' records at ``step``
    (:func:`dem.wall_loads.add_wall_load`); returns how many were in contact."""
    cnt = 0
    for s in range(a, b):
        if ws_valid[s]:
            cnt += 1
            t = ws_tri[s]
            add_wall_load(step, twall[t], t, ws_f[s, 0], ws_f[s, 1], ws_f[s, 2], ws_q[s, 0], ws_q[s, 1], ws_q[s, 2],
                          ws_q[s, 3], ws_q[s, 4], ws_q[s, 5], tris, wall_p, wall_R, rec_force, rec_torque,
                          vertex_force, accumulate_vertex)
    return cnt


@kernel(parallel=True)
def phase_walls(step, walls, slots, rec, accumulate_vertex):
    """Each wall's total force and torque about its pivot (taken at the contact point on
    the wall surface, so that the barycentric split onto the vertices conserves force and
    moment exactly), and optionally the per-vertex forces, accumulated in each wall's *body frame* (R^T f:
    what a co-rotating FEM needs; for a wall that does not turn R = I).

    Serial with ``accumulate_vertex`` (the vertex sums scatter) or below 4,096 slots (where
    starting a parallel region costs more); else in 64 fixed chunks of slots summed in
    chunk order, the same for any thread count.  Returns the sphere-wall contacts."""
    tris, twall, wall_p, wall_R = walls.tris, walls.twall, walls.p, walls.R
    ws_tri, ws_q, ws_valid, ws_f = slots.tri, slots.q, slots.valid, slots.f
    rec_force, rec_torque, vertex_force = rec.force, rec.torque, rec.vertex_force
    nw = wall_p.shape[0]
    nslot = ws_tri.shape[0]
    for w in range(nw):
        for d in range(3):
            rec_force[step, w, d] = 0.0
            rec_torque[step, w, d] = 0.0
    nwc = 0
    if accumulate_vertex or nslot < 4096:
        nwc = _book_slots(0, nslot, step, tris, twall, wall_p, wall_R, ws_tri, ws_q, ws_valid, ws_f,
                          rec_force, rec_torque, vertex_force, accumulate_vertex)
    else:
        nch = 64
        part_f = np.zeros((nch, 1, nw, 3))
        part_t = np.zeros((nch, 1, nw, 3))
        part_n = np.zeros(nch, dtype=np.int64)
        for c in prange(nch):
            part_n[c] = _book_slots(nslot * c // nch, nslot * (c + 1) // nch, 0, tris, twall, wall_p, wall_R, ws_tri,
                                    ws_q, ws_valid, ws_f, part_f[c], part_t[c], vertex_force, False)
        for c in range(nch):
            nwc += part_n[c]
            for w in range(nw):
                for d in range(3):
                    rec_force[step, w, d] += part_f[c, 0, w, d]
                    rec_torque[step, w, d] += part_t[c, 0, w, d]
    return nwc


@kernel(parallel=True)
def max_of(x):
    """Largest entry of a non-negative array (0 when empty), over fixed chunks in parallel
    (serial below 65,536 entries)."""
    m = x.shape[0]
    if m < 65536:
        v = 0.0
        for k in range(m):
            v = max(v, x[k])
        return v
    nch = 64
    part = np.zeros(nch)
    for c in prange(nch):
        a = m * c // nch
        b = m * (c + 1) // nch
        v = 0.0
        for k in range(a, b):
            v = max(v, x[k])
        part[c] = v
    return part.max()


@inline
def _wall_moved(xv, xv_build, vv, dt):
    """Largest wall-vertex displacement since the build, with the coming step's travel [m]."""
    wmax2 = 0.0
    vmax2 = 0.0
    for k in range(xv.shape[0]):
        dv2 = (xv[k, 0] - xv_build[k, 0]) ** 2 + (xv[k, 1] - xv_build[k, 1]) ** 2 + (xv[k, 2] - xv_build[k, 2]) ** 2
        if dv2 > wmax2:
            wmax2 = dv2
        sp2 = vv[k, 0] ** 2 + vv[k, 1] ** 2 + vv[k, 2] ** 2
        if sp2 > vmax2:
            vmax2 = sp2
    return math.sqrt(wmax2) + 1.01 * math.sqrt(vmax2) * dt


@inline
def _moved(disp2, xv, xv_build, vv, dt):
    """(largest sphere displacement since the build, largest wall-vertex displacement with
    the coming step's travel) [m]."""
    return math.sqrt(max_of(disp2)), _wall_moved(xv, xv_build, vv, dt)


@inline
def _push_top2(a, b, v):
    """(a, b), the two largest values seen (a >= b), after seeing v."""
    if v > b:
        if v > a:
            return v, a
        return a, v
    return a, b


@kernel(parallel=True)
def top2_of(x):
    """The two largest entries (a >= b) of a non-negative array (0 where there are fewer),
    over 64 fixed chunks in parallel (serial below 65,536 entries)."""
    m = x.shape[0]
    nch = 64 if m >= 65536 else 1
    pa = np.zeros(nch)
    pb = np.zeros(nch)
    for c in prange(nch):
        a = 0.0
        b = 0.0
        for k in range(m * c // nch, m * (c + 1) // nch):
            a, b = _push_top2(a, b, x[k])
        pa[c] = a
        pb[c] = b
    a = 0.0
    b = 0.0
    for c in range(nch):
        a, b = _push_top2(a, b, pa[c])
        a, b = _push_top2(a, b, pb[c])
    return a, b


@kernel
def lists_stale(dmax2, disp2, xv, xv_build, vv, dt, skin):
    """Verlet criterion, after a step: the lists (every pair closer than r_i + r_j + skin, every
    sphere-triangle pair closer than r + skin, at the build) still hold every contact while
    d_1 + d_2 < skin and d_1 + d_wall < skin, d_1 >= d_2 the two largest sphere
    displacements since the build and d_wall the largest wall-vertex displacement counted
    one step ahead (a wall is placed at the start of the next step): a pair closes by at
    most the sum of its two displacements.  ``dmax2`` = d_1^2 (what :func:`phase_spheres`
    returns); d_2 is looked up in ``disp2`` only once 2 d_1 reaches the skin (the test
    that cannot fail before d_1 + d_2 does), so a lone fast sphere (a rattler on a
    settled bed) lets the lists live up to twice as long as the criterion 2 d_1 < skin.
    Returns True when the lists must be rebuilt before the next step."""
    ds1 = math.sqrt(dmax2)
    if ds1 + _wall_moved(xv, xv_build, vv, dt) >= skin:
        return True
    if 2.0 * ds1 < skin:
        return False
    a, b = top2_of(disp2)
    return math.sqrt(a) + math.sqrt(b) >= skin


@kernel
def law_flags(mprop):
    """(rolling, plain) for the materials ``mprop``: some material has rolling friction (the
    gather adds the rolling moments); none has a dashpot or rolling friction (the pair phase
    runs the vectorised plain law)."""
    rolling = False
    plain = True
    for m in range(mprop.shape[0]):
        if mprop[m, ROLLING] > 0.0:
            rolling = True
        if mprop[m, ROLLING] > 0.0 or mprop[m, RESTITUTION] < 1.0:
            plain = False
    return rolling, plain


def pair_law(mprop):
    """The ``general`` argument of :func:`phase_pairs` and :func:`advance` for the material
    table ``mprop``: None when every material is plain (:func:`law_flags`), else True."""
    return None if law_flags(mprop)[1] else True


@kernel
def advance(n_steps, ctl, sph, mprop, walls, pairs, slots, rec, fib_slots, fib, general):
    """Run up to ``n_steps`` steps; returns (steps done, lists stale): fewer steps when the
    lists need a rebuild, and ``stale`` true when they do (checked after every step).

    ``ctl`` :class:`Controls`, ``sph`` :class:`Spheres`, ``mprop`` the material table
    (:mod:`dem.contact_physics`), ``walls`` :class:`Walls`, ``pairs`` :class:`Pairs`,
    ``slots`` :class:`WallSlots`, ``rec`` :class:`StepRecords` (rows from this call's first
    step), ``fib_slots`` the fibre contact slots (``FibreState.slots``; empty arrays without
    tufts), ``fib`` the :class:`FibreState`, or None for a scene without tufts: Numba then
    prunes the fibre branches before typing them, so that such scenes never compile the
    fibre step (a third of the engine's compilation).  Each step, after the pair forces, the
    tufts advance over dt in sub-steps against the spheres (moving at their velocity), and
    each sphere gets the sub-step average of its fibre forces; the fibre nodes' wall
    contacts are added to the wall records.  ``general`` is :func:`pair_law` of ``mprop``
    (None: the plain pair law only, compiled without the general one)."""
    dt, gravity, skin, accumulate_vertex = ctl.dt, ctl.gravity, ctl.skin, ctl.accumulate_vertex
    pos, vel, angvel, radius, mass, mat = sph.pos, sph.vel, sph.angvel, sph.radius, sph.mass, sph.mat
    xv, vv, xv_build, tris, twall, wall_mat = walls.xv, walls.vv, walls.xv_build, walls.tris, walls.twall, walls.mat
    wall_R, wall_t, wall_p, wall_v, wall_w, u, du = walls.R, walls.t, walls.p, walls.v, walls.w, walls.u, walls.du
    disp2 = np.zeros(pos.shape[0])
    done = 0
    stale = False
    rolling, plain = law_flags(mprop)
    if general is None and not plain:
        raise ValueError("advance: general=None (the plain pair law) for materials with a dashpot or rolling "
                         "friction; pass pair_law(mprop)")
    # False, but not the literal: typed bool either way, so that phase_spheres is compiled
    # once for scenes with and without tufts (a grass case builds its bed without them)
    has_fib = n_steps < 0
    if fib is not None:
        has_fib = fib.arrays[0].shape[0] > 0
    for step in range(n_steps):
        ncontact = phase_pairs(dt, sph, mprop, general, pairs, walls)
        if fib is not None:
            if has_fib:
                # the lists stay valid for a node while it has moved less than these since they
                # were built (the walls' and the spheres' travel to this step's end taken off the
                # skin); a node that snaps further within the step scans every triangle
                budget_w = skin - _wall_moved(xv, xv_build, vv, dt)
                budget_s = skin - _sphere_reach(pos, sph.pos_build, vel, dt)
                ew, es, gs, ms = _fibre_substeps(dt, gravity, fib, pos, vel, angvel, radius, mass, mat, mprop,
                                                 xv, vv, tris, twall, wall_mat, wall_w, budget_w, budget_s)
                fib.escapes[0] += ew
                fib.escapes[1] += 1 if ew > 0 else 0
                fib.escapes[2] += es
                fib.escapes[3] += gs
                fib.escapes[4] += ms
        dmax2 = phase_spheres(ctl, sph, mprop, walls, pairs, slots, rolling, step == n_steps - 1, disp2, fib_slots,
                              has_fib)
        # the counts are written here, in the serial kernel: written inside the parallel
        # one (Numba 0.68) they came back 0
        rec.contacts[step, 0] = ncontact
        rec.contacts[step, 1] = phase_walls(step, walls, slots, rec, accumulate_vertex)
        if fib is not None:
            if has_fib:
                fibre_wall_records(step, tris, wall_p, wall_R, fib.wall, rec.force, rec.torque, rec.vertex_force,
                                   accumulate_vertex)
        update_wall_poses(dt, wall_R, wall_t, wall_p, wall_v, wall_w)
        for k in range(u.shape[0]):  # elastic vertex offsets move at their rate (0 for rigid walls)
            for d in range(3):
                u[k, d] += du[k, d] * dt
        done = step + 1
        if lists_stale(dmax2, disp2, xv, xv_build, vv, dt, skin):
            stale = True
            break
        if fib is not None:
            if has_fib and fibres_stale(disp2, fib.arrays[0], fib.slots[12], xv, xv_build, vv, dt, fib.par[4],
                                        fib.par[6] > 0.0):
                stale = True
                break
    return done, stale


@inline
def _sphere_reach(pos, pos_build, vel, dt):
    """Largest sphere displacement since the lists' build plus that sphere's travel over the
    coming step [m] (what the fibre sub-steps, which see the spheres at pos + vel tau, need)."""
    best = 0.0
    for i in range(pos.shape[0]):
        d = math.sqrt((pos[i, 0] - pos_build[i, 0]) ** 2 + (pos[i, 1] - pos_build[i, 1]) ** 2
                      + (pos[i, 2] - pos_build[i, 2]) ** 2)
        d += math.sqrt(vel[i, 0] ** 2 + vel[i, 1] ** 2 + vel[i, 2] ** 2) * dt
        if d > best:
            best = d
    return best


@kernel
def _fibre_substeps(dt, gravity, fib, pos, vel, angvel, radius, mass, mat, mprop, xv, vv, tris, twall, wall_mat,
                    wall_w, budget_w, budget_s):
    """One step's fibre sub-steps (:func:`dem.fibres.fibre_step`) with ``fib``'s parameters:
    material, radius, sub-steps, damping, skin, 1 / mass scaling (``FibreState.par``), and the
    lists' validity budgets [m] (a node farther than ``budget_w`` from where the lists were
    built scans every wall triangle; one beyond ``budget_s`` is counted, and its segments
    tested against every sphere); returns the four counts of :func:`dem.fibres.fibre_step`."""
    fib_par = fib.par
    fmat, frad, fsub, fdamp = int(fib_par[0]), fib_par[1], int(fib_par[2]), fib_par[3]
    fgrav = gravity * fib_par[5]  # the fibres' weight is the physical one when their inertia is scaled
    fs_seg, fs_sph, fs_fs, fs_mr, fs_n, fs_on, fs_valid, fs_f, fs_t, fs_tuft_start, sph_start, sph_slot, fx_build, \
        fs_extra, fs_extra_ids = fib.slots
    return fibre_step(dt, fsub, fgrav, fdamp, fib.arrays, fmat, frad, pos, vel, angvel, radius, mass, mat, mprop,
                      fs_seg, fs_sph, fs_fs, fs_mr, fs_n, fs_on, fs_valid, fs_f, fs_t, fs_tuft_start, fs_extra,
                      fs_extra_ids, xv, vv, tris, twall, wall_mat, wall_w, fib.wall, fib.tufts, fx_build, budget_w,
                      budget_s)


@kernel
def fibres_stale(disp2, x, x_build, xv, xv_build, vv, dt, skin, tufts):
    """The sphere-segment and node-wall lists hold while d_node + max(d_sphere, d_wall) <
    skin (they kept every candidate within r + r_fibre + skin); with tuft-tuft contacts
    (``tufts``) also while 2 d_node < skin (two segments approach each other)."""
    ds, dw = _moved(disp2, xv, xv_build, vv, dt)
    nmax2 = 0.0
    for k in range(x.shape[0]):
        d2 = (x[k, 0] - x_build[k, 0]) ** 2 + (x[k, 1] - x_build[k, 1]) ** 2 + (x[k, 2] - x_build[k, 2]) ** 2
        if d2 > nmax2:
            nmax2 = d2
    dn = math.sqrt(nmax2)
    return dn + max(ds, dw) >= skin or (tufts and 2.0 * dn >= skin)
