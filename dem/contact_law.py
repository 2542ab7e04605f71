"""Contact law: Yade's Law2_ScGeom_FrictPhys_CundallStrack with ScGeom's kinematics
(thesis eqs 2.2-2.6), as scalar functions compiled into the engine's loops.

Sources (Yade, GPL; reimplemented here, not copied):

* pkg/dem/ElasticContactLaw.cpp, ``Law2_ScGeom_FrictPhys_CundallStrack::go``:
  Fn = kn * max(un, 0) * n;  Fs <- rotate(Fs) - ks * du_s;  |Fs| capped at |Fn| tan(phi);
  force on body 1 = -(Fn + Fs), on body 2 = +(Fn + Fs); torques
  (r_i - un/2) n x F1 on both (the "sphericalBodies" branch).
* pkg/dem/ScGeom.cpp, ``ScGeom::precompute`` / ``rotate``: the shear force follows the
  contact frame, Fs -= Fs x (n_old x n_new);  Fs -= Fs x (dt/2 (w1 + w2).n n);
  shear increment du_s = dt * tangential part of the relative velocity at the contact,
  with ``avoidGranularRatcheting`` for sphere-sphere contacts
  (v_rel = alpha (v2 - v1) + w2 x (-r2 n) - w1 x (r1 n), alpha = (r1 + r2) / (r1 + r2 - un))
  and the exact contact-point velocities for sphere-facet contacts.

Normal n points from body 1 to body 2; un > 0 is the overlap.  Optional extensions,
off by default: a viscous normal dashpot (cn un_dot) giving restitution e, and the
elastic-plastic rolling resistance of Ai et al. (2011, Powder Technol. 206:269, model C):
k_r = 2.25 kn mu_r^2 R^2, M_r <- M_r - k_r dtheta_rel, |M_r| <= mu_r R Fn.
"""
from __future__ import annotations

import math

from .jit import inline


@inline
def rotate_shear(fx, fy, fz, nox, noy, noz, nx, ny, nz, twist):
    """ScGeom::rotate: carry a tangential vector from the old normal no to n.
    ``twist`` = dt/2 (w1 + w2).n.  Returns the rotated vector."""
    # orthonormal_axis = n_old x n_new
    ox = noy * nz - noz * ny
    oy = noz * nx - nox * nz
    oz = nox * ny - noy * nx
    # f -= f x o
    fx, fy, fz = fx - (fy * oz - fz * oy), fy - (fz * ox - fx * oz), fz - (fx * oy - fy * ox)
    # twist_axis = twist * n ; f -= f x t
    tx, ty, tz = twist * nx, twist * ny, twist * nz
    fx, fy, fz = fx - (fy * tz - fz * ty), fy - (fz * tx - fx * tz), fz - (fx * ty - fy * tx)
    return fx, fy, fz


@inline
def shear_update(fx, fy, fz, ks, vx, vy, vz, nx, ny, nz, dt, fn, tan_phi):
    """Incremental shear force: Fs -= ks * (v_rel tangential) dt, then the Coulomb cap
    |Fs| <= fn tan(phi).  Returns (fsx, fsy, fsz, sliding).  Without branches on the
    data (a select, and a factor of exactly 1 when not sliding), so that a loop over
    contacts of it can be vectorised."""
    vn = vx * nx + vy * ny + vz * nz
    tx, ty, tz = vx - vn * nx, vy - vn * ny, vz - vn * nz
    fx -= ks * tx * dt
    fy -= ks * ty * dt
    fz -= ks * tz * dt
    fs2 = fx * fx + fy * fy + fz * fz
    cap = fn * tan_phi
    cap = 0.0 if cap < 0.0 else cap
    slide = fs2 > cap * cap  # implies fs2 > 0
    ratio = cap / math.sqrt(fs2) if slide else 1.0
    return fx * ratio, fy * ratio, fz * ratio, slide


@inline
def rolling_update(mx, my, mz, kr, wx, wy, wz, nx, ny, nz, dt, cap):
    """Elastic-plastic rolling moment on body 1 (Ai et al. 2011, model C), driven by the
    relative angular velocity w = w1 - w2 (its rolling part, normal to n).
    Returns the new moment (capped at ``cap``)."""
    wn = wx * nx + wy * ny + wz * nz
    rx, ry, rz = wx - wn * nx, wy - wn * ny, wz - wn * nz
    mx -= kr * rx * dt
    my -= kr * ry * dt
    mz -= kr * rz * dt
    m2 = mx * mx + my * my + mz * mz
    if cap <= 0.0:
        return 0.0, 0.0, 0.0
    if m2 > cap * cap:
        s = cap / math.sqrt(m2)
        return mx * s, my * s, mz * s
    return mx, my, mz


@inline
def sphere_sphere_stiffness(E1, r1, nu1, E2, r2, nu2):
    """Ip2_FrictMat_FrictMat_FrictPhys (thesis eq. 2.1), see :func:`dem.materials.contact_stiffness`."""
    a = E1 * r1
    b = E2 * r2
    kn = 2.0 * a * b / (a + b)
    c = a * nu1
    d = b * nu2
    ks = 2.0 * c * d / (c + d)
    return kn, ks


@inline
def frict_law_parts(on, fsx, fsy, fsz, mrx, mry, mrz, nox, noy, noz, nx, ny, nz, twist,
                    un, kn, ks, tan_phi, cn, vn, mur, reff, vx, vy, vz, wx, wy, wz, dt):
    """:func:`frict_law` before the force is put together: returns the normal force fn
    (kn un - cn vn) and the new shear force and rolling moment
    (fn, fsx, fsy, fsz, mrx, mry, mrz); the force on body 1 is -(fn n + Fs)."""
    # the history carried to the new frame, or none for a new contact (a select, see shear_update)
    gx, gy, gz = rotate_shear(fsx, fsy, fsz, nox, noy, noz, nx, ny, nz, twist)
    fsx = gx if on else 0.0
    fsy = gy if on else 0.0
    fsz = gz if on else 0.0
    if on:
        if mur > 0.0:
            mrx, mry, mrz = rotate_shear(mrx, mry, mrz, nox, noy, noz, nx, ny, nz, twist)
    else:
        mrx = mry = mrz = 0.0
    fn_el = kn * un
    fsx, fsy, fsz, slid = shear_update(fsx, fsy, fsz, ks, vx, vy, vz, nx, ny, nz, dt, fn_el, tan_phi)
    fn = fn_el - cn * vn
    if mur > 0.0:
        kr = 2.25 * kn * mur * mur * reff * reff
        mrx, mry, mrz = rolling_update(mrx, mry, mrz, kr, wx, wy, wz, nx, ny, nz, dt, mur * reff * fn_el)
    return fn, fsx, fsy, fsz, mrx, mry, mrz


@inline
def frict_law(on, fsx, fsy, fsz, mrx, mry, mrz, nox, noy, noz, nx, ny, nz, twist,
              un, kn, ks, tan_phi, cn, vn, mur, reff, vx, vy, vz, wx, wy, wz, dt):
    """One contact's law, the pieces combined (Law2_ScGeom_FrictPhys_CundallStrack + options).

    ``on``: the contact existed last step (its history, carried from normal ``no``, is
    rotated to ``n`` with the ``twist``); ``un`` overlap; ``kn``, ``ks`` stiffness;
    ``cn`` dashpot coefficient and ``vn`` normal relative velocity (body 2 w.r.t. 1);
    ``mur``, ``reff`` rolling friction and radius; ``v`` relative contact velocity,
    ``w`` relative angular velocity (w1 - w2).  Returns the force on body 1
    -(Fn n + Fs) and the new shear force and rolling moment:
    (f1x, f1y, f1z, fsx, fsy, fsz, mrx, mry, mrz).
    """
    fn, fsx, fsy, fsz, mrx, mry, mrz = frict_law_parts(
        on, fsx, fsy, fsz, mrx, mry, mrz, nox, noy, noz, nx, ny, nz, twist,
        un, kn, ks, tan_phi, cn, vn, mur, reff, vx, vy, vz, wx, wy, wz, dt)
    return -(fn * nx + fsx), -(fn * ny + fsy), -(fn * nz + fsz), fsx, fsy, fsz, mrx, mry, mrz
