"""The staggered loop's settings, one field per ``coupling.*`` key of a case (sources and
defaults: :file:`studsim/defaults.toml`)."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class CouplingSettings:
    """``scheme``: rigid, explicit or implicit (``none``, no assembly, is not run by the
    staggered loop); ``n_sub``: DEM steps per coupling step; ``relaxation``: the relaxation
    factor (Aitken's start value for the implicit scheme); ``tolerance``: the implicit
    scheme's relative residual; ``max_iterations``: per coupling step;
    ``max_displacement_m``: an explicit step beyond this is divergence;
    ``field_interval_s``: full FEM fields this often [s]; ``elastic_rate``: the wall
    vertices carry the elastic rate in the contact law; ``fallback``: none or implicit;
    ``fallback_steps``: the first implicit stretch after a fallback [coupling steps].
    No defaults here: a case's come from :file:`studsim/defaults.toml`."""

    scheme: str
    n_sub: int
    relaxation: float
    tolerance: float
    max_iterations: int
    max_displacement_m: float
    field_interval_s: float
    elastic_rate: bool
    fallback: str
    fallback_steps: int
