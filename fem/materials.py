"""Isotropic linear-elastic materials of the deformable assembly.

Continuum constants (here ``poisson`` *is* the continuum Poisson ratio, unlike the
DEM's FrictMat where Yade's ``poisson`` is a stiffness ratio).

Default values and their sources (orders of magnitude for a generic boot; a user with
datasheet values for a given product should set them in the case file):

- ``stud``: thermoplastic polyurethane (TPU) of football studs, Shore ~60D.
  E = 200 MPa, nu = 0.45.  TPU datasheets for 55D-64D grades list tensile / flexural
  moduli of about 100-300 MPa (e.g. BASF Elastollan, Covestro Desmopan families).
  TPU is rubbery: nu 0.45-0.48.
- ``sole``: polyamide (PA 11/12) sole plate, E = 1.5 GPa, nu = 0.40 (PA12 datasheets,
  e.g. Evonik VESTAMID L, tensile modulus 1.1-1.8 GPa; nu of semicrystalline
  polyamides about 0.4).  Stiffer than the studs, as the plates of football boots are.
- ``foot``: a soft proxy of plantar soft tissue, E = 1.15 MPa, nu = 0.49
  (Cheung, Zhang, Leung & Fan 2005, J. Biomech. 38:1045-1054, "Three-dimensional finite
  element analysis of the foot during standing": encapsulated soft tissue
  E = 1.15 MPa, nu = 0.49).  Nearly incompressible: linear tetrahedra lock, so the
  model's default element is quadratic (P2).

Densities are for the natural frequencies only: TPU 1200 kg/m3, PA12 1010 kg/m3,
soft tissue 1000 kg/m3 (Cheung et al. 2005 use 950-1100).
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ElasticMaterial:
    """Young's modulus [Pa], Poisson ratio [-], density [kg/m3]."""

    young_Pa: float
    poisson: float
    density_kg_m3: float
    name: str = ""

    def __post_init__(self):
        if not self.young_Pa > 0:
            raise ValueError(f"material {self.name!r}: young_Pa must be > 0, got {self.young_Pa}")
        if not -1.0 < self.poisson < 0.5:
            raise ValueError(f"material {self.name!r}: poisson must lie in (-1, 0.5), got {self.poisson}")
        if not self.density_kg_m3 > 0:
            raise ValueError(f"material {self.name!r}: density_kg_m3 must be > 0, got {self.density_kg_m3}")

    @property
    def lame_Pa(self) -> tuple[float, float]:
        """(lambda, mu) [Pa]."""
        return lame_parameters(self.young_Pa, self.poisson)

    @property
    def shear_modulus_Pa(self) -> float:
        return self.young_Pa / (2.0 * (1.0 + self.poisson))


def lame_parameters(young_Pa: float, poisson: float) -> tuple[float, float]:
    """Lame's (lambda, mu) [Pa] from E [Pa] and nu (as skfem.models.elasticity)."""
    lam = young_Pa * poisson / ((1.0 + poisson) * (1.0 - 2.0 * poisson))
    mu = young_Pa / (2.0 * (1.0 + poisson))
    return lam, mu


STUD_TPU = ElasticMaterial(200e6, 0.45, 1200.0, "stud TPU")
SOLE_PA12 = ElasticMaterial(1.5e9, 0.40, 1010.0, "sole PA12")
FOOT_TISSUE = ElasticMaterial(1.15e6, 0.49, 1000.0, "foot soft tissue")

DEFAULT_MATERIALS = {"stud": STUD_TPU, "sole": SOLE_PA12, "foot": FOOT_TISSUE}
