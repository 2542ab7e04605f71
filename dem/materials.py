"""Materials, contact stiffness and time steps, as Yade defines them.

``FrictMat`` mirrors Yade's FrictMat (young, poisson, density, frictionAngle).
Note that Yade's ``poisson`` is *not* a continuum Poisson ratio: it is the ratio of
shear to normal contact stiffness, ks = poisson * kn for equal materials
(Yade, pkg/dem/FrictPhys.cpp, Ip2_FrictMat_FrictMat_FrictPhys::go; thesis eq. 2.1).
The thesis's 0.48 therefore means ks/kn = 0.48.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class FrictMat:
    """Yade FrictMat: ``young_Pa``, ``poisson`` (ks/kn ratio, see module doc),
    ``density_kg_m3``, ``friction_deg``; optional extensions (off by default):
    ``restitution`` (viscous normal damping, 1 = none) and ``rolling_friction``
    (dimensionless mu_r of the elastic-plastic rolling resistance)."""

    young_Pa: float
    poisson: float
    density_kg_m3: float
    friction_deg: float = 0.0
    restitution: float = 1.0
    rolling_friction: float = 0.0
    name: str = ""

    def __post_init__(self):
        if not self.young_Pa > 0:
            raise ValueError(f"material {self.name!r}: young_Pa must be > 0, got {self.young_Pa}")
        if not self.poisson > 0:
            raise ValueError(f"material {self.name!r}: poisson must be > 0, got {self.poisson}")
        if not self.density_kg_m3 > 0:
            raise ValueError(f"material {self.name!r}: density_kg_m3 must be > 0, got {self.density_kg_m3}")
        if not 0 <= self.friction_deg < 90:
            raise ValueError(f"material {self.name!r}: friction_deg must lie in [0, 90), got {self.friction_deg}")
        if not 0 < self.restitution <= 1:
            raise ValueError(f"material {self.name!r}: restitution must lie in (0, 1], got {self.restitution}")
        if not self.rolling_friction >= 0:
            raise ValueError(f"material {self.name!r}: rolling_friction must be >= 0")


#: Thesis infill (App. H): r = 4 mm spheres, E 3 MPa, poisson 0.48, 38 degrees, 9615.2 kg/m3.
RUBBER = FrictMat(3e6, 0.48, 9615.2, 38.0, name="rubber")
#: Steel, rigid walls (App. H): 200 GPa, 0.3, 8050 kg/m3.  App. H sets no friction angle, so
#: Yade's FrictMat default of 0.5 rad (28.6 deg) applies; a contact takes min(phi_a, phi_b)
#: (:func:`pair_friction`), so sphere-steel contacts slide at 28.6 deg, sphere-sphere at 38.
STEEL = FrictMat(200e9, 0.3, 8050.0, math.degrees(0.5), name="steel")


def contact_stiffness(E1, R1, nu1, E2, R2, nu2):
    """Normal and shear stiffness [N/m] of Ip2_FrictMat_FrictMat_FrictPhys (thesis eq. 2.1).

    kn = 2 E1 R1 E2 R2 / (E1 R1 + E2 R2)
    ks = 2 E1 R1 nu1 E2 R2 nu2 / (E1 R1 nu1 + E2 R2 nu2)

    Source: Yade pkg/dem/FrictPhys.cpp, Ip2_FrictMat_FrictMat_FrictPhys::go
    ("harmonic average of the two stiffnesses when (Ri.Ei/2) is the stiffness of a
    contact point on sphere i").  For sphere-wall contacts R1 = R2 = the sphere's radius.
    """
    kn = 2.0 * E1 * R1 * E2 * R2 / (E1 * R1 + E2 * R2)
    ks = 2.0 * E1 * R1 * nu1 * E2 * R2 * nu2 / (E1 * R1 * nu1 + E2 * R2 * nu2)
    return kn, ks


def pair_friction(phi1_deg, phi2_deg):
    """tan of the contact friction angle: min(phi1, phi2) (Yade Ip2_FrictMat_FrictMat_FrictPhys)."""
    return math.tan(math.radians(min(phi1_deg, phi2_deg)))


def rayleigh_time_step(radius_m, density_kg_m3, young_Pa, poisson) -> float:
    """Yade's RayleighWaveTimeStep [s] for spheres (pkg/dem/Shop_02.cpp):

    min over spheres of pi r sqrt(rho / G) / (0.1631 nu + 0.8766), G = E / (2 (1 + nu)).
    For r = 4 mm, E = 3 MPa, nu = 0.48, rho = 9615.2 kg/m3: 1.2818e-3 s, and
    0.2 x that = 2.5636e-4 s, the thesis's time step (App. F).
    """
    r = np.asarray(radius_m, dtype=float)
    rho = np.broadcast_to(np.asarray(density_kg_m3, dtype=float), r.shape)
    E = np.broadcast_to(np.asarray(young_Pa, dtype=float), r.shape)
    nu = np.broadcast_to(np.asarray(poisson, dtype=float), r.shape)
    G = E / (2.0 * (1.0 + nu))
    return float(np.min(math.pi * r * np.sqrt(rho / G) / (0.1631 * nu + 0.8766)))


def damping_ratio(restitution: float) -> float:
    """Critical-damping ratio zeta of a linear spring-dashpot with restitution e:
    zeta = -ln e / sqrt(pi^2 + ln^2 e)  (e.g. Tsuji et al. 1992; Schwager & Poeschel 2007)."""
    if restitution >= 1.0:
        return 0.0
    le = math.log(restitution)
    return -le / math.sqrt(math.pi**2 + le * le)


def critical_time_step(mass_kg, inertia_kgm2, radius_m, kn, ks) -> float:
    """Critical step [s] of the explicit (leapfrog) mass-spring system of one contact:
    2 / omega_max with omega^2 = kn / m (normal), ks / m + ks r^2 / I (tangential, with the
    rolling lever arm).  A lower bound on what keeps a single contact stable."""
    w2 = max(kn / mass_kg, ks / mass_kg + ks * radius_m**2 / inertia_kgm2)
    return 2.0 / math.sqrt(w2)
