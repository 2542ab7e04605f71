"""Contact physics (Yade's Ip2 step): two materials and two radii mixed into one contact's
properties, in one place, for every kind of contact (sphere-sphere, sphere-wall,
sphere-fibre, fibre-wall).

The material table (:func:`material_table`) has one row per material and the columns
named below; kernels index it by these names only.  The mixing is
Ip2_FrictMat_FrictMat_FrictPhys (Yade pkg/dem/FrictPhys.cpp; thesis eq. 2.1):

* kn = 2 E1 R1 E2 R2 / (E1 R1 + E2 R2), ks the same with E_i nu_i (Yade's ``poisson`` is
  the ks/kn ratio, see :mod:`dem.materials`);  for a sphere of radius r on a wall (a
  facet), the wall's radius is ``WALL_RADIUS_FACTOR`` r = 2 r, as Yade's
  Ig2_Facet_Sphere_ScGeom sets its refR1 (measured in Yade 2023.02a: a 4 mm sphere of
  E = 3 MPa, ks/kn 0.48, on a facet of E = 3 MPa, ks/kn 0.3: kn = 16000 N/m, ks = 6400 N/m;
  on steel, 200 GPa: kn = 23999.82 N/m; validation/yade_parity.py);
* tan(phi) = min(tan phi1, tan phi2) (the contact takes the smaller friction angle), unless
  the pair has its own angle (:func:`material_table`'s ``pair_friction_deg``: a measured
  friction of two surfaces is a property of the pair, not of either material, e.g.
  polyethylene yarn on a steel stud);

and, for this project's two extensions, the same rule as friction:
* restitution e = min(e1, e2) (the more dissipative one; 1 = no dashpot);
* rolling friction mu_r = min(mu_r1, mu_r2) (0 = none).
"""
from __future__ import annotations

import math

import numpy as np

from .contact_law import sphere_sphere_stiffness
from .jit import inline

#: columns of the material table; then one column per material: the pair's tan(phi), or -1
YOUNG, POISSON, TAN_FRICTION, RESTITUTION, ROLLING = 0, 1, 2, 3, 4
N_COLUMNS = 5
PAIR_TAN_FRICTION = N_COLUMNS  # column PAIR_TAN_FRICTION + m2 of row m1


def material_table(materials, pair_friction_deg=None) -> np.ndarray:
    """The (materials, :data:`N_COLUMNS` + materials) table of :class:`dem.materials.FrictMat`
    rows: E [Pa], ks/kn ratio, tan(friction angle), restitution, rolling friction, then the
    pair friction: ``pair_friction_deg`` {(m1, m2): angle [deg]} sets tan(angle) for both
    orders of the pair; -1 elsewhere (the min rule)."""
    n = len(materials)
    t = np.zeros((n, N_COLUMNS + n))
    t[:, PAIR_TAN_FRICTION:] = -1.0
    for k, m in enumerate(materials):
        t[k, YOUNG] = m.young_Pa
        t[k, POISSON] = m.poisson
        t[k, TAN_FRICTION] = math.tan(math.radians(m.friction_deg))
        t[k, RESTITUTION] = m.restitution
        t[k, ROLLING] = m.rolling_friction
    for (a, b), deg in (pair_friction_deg or {}).items():
        if not (0 <= a < n and 0 <= b < n):
            raise ValueError(f"pair friction for materials {a}, {b}: only {n} materials")
        if not 0.0 <= deg < 90.0:
            raise ValueError(f"pair friction angle {deg} deg: must be in [0, 90)")
        t[a, PAIR_TAN_FRICTION + b] = t[b, PAIR_TAN_FRICTION + a] = math.tan(math.radians(deg))
    return np.ascontiguousarray(t)


@inline
def mixed_friction(mprop, m1, m2):
    """tan(phi) of a contact between materials m1 and m2: the pair's own when it has one,
    else min(tan phi1, tan phi2)."""
    p = mprop[m1, PAIR_TAN_FRICTION + m2]
    if p >= 0.0:
        return p
    return min(mprop[m1, TAN_FRICTION], mprop[m2, TAN_FRICTION])


#: a wall's (facet's) radius in the stiffness mixing, in units of the sphere's radius (Yade)
WALL_RADIUS_FACTOR = 2.0


@inline
def contact_properties(mprop, m1, r1, m2, r2):
    """(kn [N/m], ks [N/m], tan(phi), restitution, rolling friction) of a contact between a
    body of material m1 and radius r1 [m] and one of m2, r2 (Ip2, see the module doc)."""
    kn, ks = sphere_sphere_stiffness(mprop[m1, YOUNG], r1, mprop[m1, POISSON], mprop[m2, YOUNG], r2,
                                     mprop[m2, POISSON])
    return (kn, ks, mixed_friction(mprop, m1, m2), min(mprop[m1, RESTITUTION], mprop[m2, RESTITUTION]),
            min(mprop[m1, ROLLING], mprop[m2, ROLLING]))


@inline
def dashpot(e, kn, meff):
    """Normal dashpot coefficient [N s/m] giving restitution e for a contact of stiffness kn
    and effective mass meff: 2 zeta sqrt(meff kn), zeta = -ln e / sqrt(pi^2 + ln^2 e)
    (Tsuji et al. 1992; 0 for e = 1)."""
    if e >= 1.0:
        return 0.0
    le = math.log(e)
    return 2.0 * (-le / math.sqrt(math.pi * math.pi + le * le)) * math.sqrt(meff * kn)
