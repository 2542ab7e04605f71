"""Grain sizes of a bed: one radius, or a sieve curve (the infill's Table 3.1).

A sieve analysis gives the mass retained on each of a stack of sieves, largest opening
first: what is retained on sieve k passed sieve k - 1, so its diameters lie between
opening k and opening k - 1 (the first sieve, which everything passes, retains nothing).
Within a class the mass is taken as spread evenly over the diameter (the usual linear
interpolation of a grading curve between its sieves), so the number of grains per
diameter falls as d^-3 there.  A bed is drawn by number: a class with probability
proportional to the grains its mass makes, then a diameter by inverse transform of
F(d) = (a^-2 - d^-2) / (a^-2 - b^-2) on [a, b].

``coarse_graining`` multiplies every diameter (the curve keeps its shape): a factor k
takes k^3 fewer grains for the same bed and a k times longer time step.

Table 3.1 of the thesis (500 g of cryogenic SBR shaken 5 min on US sieves #10-#100)::

    sieve opening [mm]  2.00  1.68  1.41  1.19  1.00  0.85  0.425  0.25
    retained [g]        0     0.5   24.5  111   98.5  108   156.5  0.5

:data:`TABLE_3_1` is that table (0.25-2.0 mm; the mass-median diameter, linear within its sieve class, is 0.98 mm).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Table 3.1 (thesis): sieve openings [mm], largest first, and the mass retained on each [g]
TABLE_3_1_OPENINGS_MM = (2.0, 1.68, 1.41, 1.19, 1.00, 0.85, 0.425, 0.25)
TABLE_3_1_RETAINED_G = (0.0, 0.5, 24.5, 111.0, 98.5, 108.0, 156.5, 0.5)


@dataclass(frozen=True)
class GrainSizes:
    """The grain sizes of a bed.  ``classes``: (d_lo [m], d_hi [m], mass fraction) per sieve
    class, empty for a monodisperse bed of ``radius_m``.  Diameters include the coarse
    graining (``scale``)."""

    radius_m: float = 0.0
    classes: tuple = ()
    name: str = "monodisperse"
    scale: float = 1.0

    @property
    def monodisperse(self) -> bool:
        return not self.classes

    @property
    def r_min(self) -> float:
        """The smallest radius a grain can have [m] (the time step's)."""
        return self.radius_m if self.monodisperse else min(a for a, _, f in self.classes if f > 0) / 2

    @property
    def r_max(self) -> float:
        """The largest radius a grain can have [m]."""
        return self.radius_m if self.monodisperse else max(b for _, b, f in self.classes if f > 0) / 2

    @property
    def d50_m(self) -> float:
        """The mass-median diameter [m] (half the mass in smaller grains)."""
        if self.monodisperse:
            return 2.0 * self.radius_m
        acc = 0.0
        for a, b, f in sorted(self.classes):  # smallest first
            if f > 0 and acc + f >= 0.5:
                return a + (0.5 - acc) / f * (b - a)
            acc += f
        return self.r_max * 2  # pragma: no cover - the fractions sum to 1

    def _number_weights(self) -> np.ndarray:
        """Grains per unit mass of each class (relative), times its mass fraction."""
        w = []
        for a, b, f in self.classes:
            w.append(f * (a ** -2 - b ** -2) / (2.0 * (b - a)) if f > 0 else 0.0)
        w = np.array(w)
        return w / w.sum()

    def mean_volume_m3(self) -> float:
        """The mean volume of a grain, by number [m3]."""
        if self.monodisperse:
            return 4.0 / 3.0 * math.pi * self.radius_m ** 3
        w = self._number_weights()
        v = [math.pi / 6.0 * 2.0 * (b - a) / (a ** -2 - b ** -2) for a, b, _ in self.classes]
        return float(np.dot(w, v))

    def count_for(self, volume_m3: float, fraction: float) -> int:
        """How many grains fill ``volume_m3`` at solid ``fraction``."""
        return int(round(fraction * volume_m3 / self.mean_volume_m3()))

    def sample_radii(self, n: int, seed: int, stream: int = 0x5133) -> np.ndarray:
        """``n`` radii [m] drawn from the curve (module docstring), largest first; reproducible
        from ``seed`` (a stream of its own, ``stream``: the positions' stream is not touched;
        a graded bed's outer zone draws from another)."""
        if self.monodisperse:
            return np.full(n, self.radius_m)
        rng = np.random.default_rng([int(seed), int(stream)])
        w = self._number_weights()
        k = rng.choice(len(self.classes), size=n, p=w)
        u = rng.random(n)
        a = np.array([c[0] for c in self.classes])[k]
        b = np.array([c[1] for c in self.classes])[k]
        d = (a ** -2 - u * (a ** -2 - b ** -2)) ** -0.5
        return np.sort(d / 2.0)[::-1].copy()

    def mass_fractions(self, radii) -> np.ndarray:
        """The mass fraction of ``radii`` in each class (a drawn bed's grading)."""
        d = 2.0 * np.asarray(radii, float)
        v = d ** 3
        out = []
        for a, b, _ in self.classes:
            out.append(v[(d >= a) & (d <= b)].sum())
        return np.array(out) / v.sum()

    def scaled(self, k: float) -> "GrainSizes":
        """The same curve with every diameter x ``k`` (a graded bed's coarser zone)."""
        if self.monodisperse:
            return GrainSizes(radius_m=self.radius_m * k, name=self.name, scale=self.scale * k)
        return GrainSizes(classes=tuple((a * k, b * k, f) for a, b, f in self.classes), name=self.name,
                          scale=self.scale * k)

    def describe(self) -> dict:
        """What ``summary.json`` says of the grains."""
        return {"distribution": self.name, "coarse_graining": self.scale, "radius_min_m": self.r_min,
                "radius_max_m": self.r_max, "d50_m": self.d50_m,
                "classes": [{"d_lo_m": a, "d_hi_m": b, "mass_fraction": f} for a, b, f in self.classes]}


def sieve_curve(openings_mm, retained, scale: float = 1.0, name: str = "sieve") -> GrainSizes:
    """A :class:`GrainSizes` from a sieve table: openings [mm], largest first, and the mass
    retained on each (any unit).  Raises ValueError naming what is wrong."""
    o = [float(x) for x in openings_mm]
    m = [float(x) for x in retained]
    if len(o) != len(m):
        raise ValueError(f"{len(o)} sieve openings but {len(m)} retained masses")
    if len(o) < 2:
        raise ValueError("a sieve table needs at least two sieves")
    if not all(x > 0 and math.isfinite(x) for x in o) or any(b >= a for a, b in zip(o, o[1:])):
        raise ValueError(f"the sieve openings must be positive and decrease, largest first: {o}")
    if not all(x >= 0 and math.isfinite(x) for x in m) or sum(m[1:]) <= 0:
        raise ValueError(f"the retained masses must be >= 0 with some retained below the first sieve: {m}")
    if m[0] > 0:
        raise ValueError(f"the first sieve ({o[0]} mm) retains {m[0]}: grains above it have no upper size; "
                         "start the table with a sieve that everything passes")
    if not scale > 0:
        raise ValueError(f"coarse graining {scale}: must be > 0")
    total = sum(m)
    classes = tuple((o[k] * 1e-3 * scale, o[k - 1] * 1e-3 * scale, m[k] / total) for k in range(1, len(o)))
    return GrainSizes(classes=classes, name=name, scale=scale)


TABLE_3_1 = sieve_curve(TABLE_3_1_OPENINGS_MM, TABLE_3_1_RETAINED_G, name="table-3.1")
