"""Stud dimensions of the thesis's Appendix A, computed from its formulas.

Every stud is 19.05 mm tall and has the volume of the round tapered stud
(radius 9.525 mm at the bracket, 4.76 mm at the tip):

    V = pi/3 (R^2 + R r + r^2) h = 3166.6 mm^3      (Appendix A, "Tapered Cylinder")

All lengths here are in metres (SI); the thesis's Octave code works in mm.
The stud frame: the tip face lies in z = 0, the wide end (fixed to the bracket)
in z = h, the axis is the z axis.  Each shape has a "long axis" along local +y
(the wedge's edge, the blade's flat length); a turn angle rotates the stud about
its own axis (see :mod:`geometry.bracket`).

Choices where the Octave text is ambiguous (stated once here and in each function):

* wedge: Appendix A gives the prismatoid volume V = b h / 6 (2a + c) of a
  rectangular base a x b whose top is an edge of length c parallel to a.  It
  does not say where the edge sits; we centre it over the base by default
  (a symmetric wedge).  ``edge_offset`` moves it towards one long side
  (+1 puts it straight above the +x long edge, a right-angled wedge); the
  volume does not depend on it (Cavalieri).
* cross: the Octave formula V = s^2 h + 4 (1/2 (s/2) l h) is that of a straight
  prism (a 9.52 mm square with a triangular arm of base s/2 and length l on each
  side, constant over the height), so the cross is *not* tapered, unlike the
  other five.  We follow the formula.
* bladed: a rectangle with two half-discs at its ends ("stadium"); the discs'
  radii taper from R/2 at the bracket to r/2 at the tip (the Octave code's
  ``big_r_2``, ``small_r_2``), the straight length A does not taper.
"""
from __future__ import annotations

from dataclasses import dataclass, field
import math

import numpy as np

#: stud height, Appendix A [m]
HEIGHT_M = 19.05e-3
#: round stud radius at the bracket (big end), Appendix A [m]
ROUND_BASE_RADIUS_M = 9.525e-3
#: round stud radius at the tip (small end), Appendix A [m]
ROUND_TIP_RADIUS_M = 4.76e-3

SHAPES = ("round", "square", "hex", "wedge", "cross", "bladed")


def frustum_volume(r_big: float, r_small: float, h: float) -> float:
    """Volume of a circular frustum [m^3]: pi/3 (R^2 + R r + r^2) h (Appendix A)."""
    return math.pi / 3.0 * (r_big**2 + r_big * r_small + r_small**2) * h


def reference_volume_m3(h: float = HEIGHT_M, r_big: float = ROUND_BASE_RADIUS_M,
                        r_small: float = ROUND_TIP_RADIUS_M) -> float:
    """Volume every stud must have: that of the round tapered stud [m^3] (3166.6 mm^3)."""
    return frustum_volume(r_big, r_small, h)


@dataclass(frozen=True)
class StudDims:
    """Dimensions of one stud shape [m], with the volume its formula gives [m^3]."""

    shape: str
    height_m: float
    volume_m3: float
    params: dict = field(default_factory=dict)

    def tip_polygon(self) -> np.ndarray | None:
        """Tip cross-section as an (n, 2) polygon (counter-clockwise), or None (curved)."""
        return _polygon(self, tip=True)

    def base_polygon(self) -> np.ndarray | None:
        """Base (bracket-side) cross-section as an (n, 2) polygon, or None (curved)."""
        return _polygon(self, tip=False)


def round_dims(h=HEIGHT_M, R=ROUND_BASE_RADIUS_M, r=ROUND_TIP_RADIUS_M) -> StudDims:
    """Round tapered stud: circular frustum, radius R at the bracket, r at the tip."""
    return StudDims("round", h, frustum_volume(R, r, h), {"base_radius_m": R, "tip_radius_m": r})


def square_dims(h=HEIGHT_M, R=ROUND_BASE_RADIUS_M, r=ROUND_TIP_RADIUS_M) -> StudDims:
    """Tapered square stud (truncated pyramid), Appendix A.

    Tip side b = 2 r (the round tip's diameter, "to require similar force to enter
    the ground"); base side a is the positive root of the quadratic
    V = h/3 (a^2 + a b + b^2).
    """
    V = frustum_volume(R, r, h)
    b = 2.0 * r
    disc = b * b + 4.0 * (3.0 * V / h - b * b)
    a = (-b + math.sqrt(disc)) / 2.0
    if a <= 0:  # the Octave code falls back to the other root
        a = (-b - math.sqrt(disc)) / 2.0
    vol = h / 3.0 * (a * a + a * b + b * b)
    return StudDims("square", h, vol, {"base_side_m": a, "tip_side_m": b})


def wedge_dims(h=HEIGHT_M, R=ROUND_BASE_RADIUS_M, r=ROUND_TIP_RADIUS_M,
               edge_offset: float = 0.0) -> StudDims:
    """Tapered wedge (prismatoid), Appendix A.

    Base rectangle: short length b = the square stud's base side, long length
    a = (6 V / (h b) - c) / 2; the tip is an edge of length c = 2 r parallel to a.
    V = b h / 6 (2 a + c).  The long length lies along the stud's y axis.
    ``edge_offset`` in [-1, 1]: where the edge sits across the short length
    (0: centred, our default; +-1: above a long edge).
    """
    if not -1.0 <= edge_offset <= 1.0:
        raise ValueError(f"wedge edge_offset must lie in [-1, 1], got {edge_offset}")
    V = frustum_volume(R, r, h)
    b = square_dims(h, R, r).params["base_side_m"]
    c = 2.0 * r
    a = (6.0 * V / (h * b) - c) / 2.0
    vol = b * h / 6.0 * (2.0 * a + c)
    return StudDims("wedge", h, vol, {"base_long_m": a, "base_short_m": b, "tip_edge_m": c,
                                      "edge_offset": edge_offset})


def hex_dims(h=HEIGHT_M, R=ROUND_BASE_RADIUS_M, r=ROUND_TIP_RADIUS_M) -> StudDims:
    """Tapered hexagonal stud (hexagonal frustum), Appendix A.

    Tip area S1 = pi r^2 (the round tip's area); base area S2 from
    V = h/3 (S1 + S2 + sqrt(S1 S2)), the root of the two Octave gives that
    satisfies it; side of a regular hexagon of area S: sqrt(2 S / (3 sqrt 3)).
    """
    V = frustum_volume(R, r, h)
    S1 = math.pi * r * r
    root = math.sqrt(3.0) * math.sqrt(4.0 * S1 * V - h * S1 * S1) / math.sqrt(h)
    vol = None
    for S2 in (0.5 * (-root + 6.0 * V / h - S1), 0.5 * (root + 6.0 * V / h - S1)):
        if S2 > 0:
            v = h / 3.0 * (S1 + S2 + math.sqrt(S1 * S2))
            if abs(v - V) <= 1e-9 * V:
                vol = v
                break
    if vol is None:  # pragma: no cover - the formulas always give one root
        raise ArithmeticError("no hexagon frustum root matches the reference volume")
    side = lambda S: math.sqrt(2.0 * S / (3.0 * math.sqrt(3.0)))  # noqa: E731
    return StudDims("hex", h, vol, {"base_side_m": side(S2), "tip_side_m": side(S1),
                                    "base_area_m2": S2, "tip_area_m2": S1})


def bladed_dims(h=HEIGHT_M, R=ROUND_BASE_RADIUS_M, r=ROUND_TIP_RADIUS_M) -> StudDims:
    """Tapered blade ("stadium"), Appendix A.

    Half-disc radii R/2 (bracket) and r/2 (tip); the straight part is a
    rectangle whose short side tapers from B = R to b = r and whose long side
    A = 2 (V - V_ends) / (h (b + B)) does not taper.  The long side lies along y.
    """
    V = frustum_volume(R, r, h)
    rb, rt = R / 2.0, r / 2.0
    v_ends = frustum_volume(rb, rt, h)
    b, B = 2.0 * rt, 2.0 * rb
    A = 2.0 * (V - v_ends) / (h * (b + B))
    vol = h / 6.0 * (A * b + A * B + 2.0 * (A * b + A * B)) + v_ends
    return StudDims("bladed", h, vol, {"straight_length_m": A, "base_end_radius_m": rb,
                                       "tip_end_radius_m": rt})


def cross_dims(h=HEIGHT_M, R=ROUND_BASE_RADIUS_M, r=ROUND_TIP_RADIUS_M) -> StudDims:
    """Cross stud (custom design of Appendix A): a prism, not tapered.

    A square of side s = 2 r with, on each side, a triangular arm of base s/2
    (centred on the side) and length l = (V - s^2 h) / (s h) pointing away.
    """
    V = frustum_volume(R, r, h)
    s = 2.0 * r
    l = (V - s * s * h) / (s * h)
    vol = s * s * h + 4.0 * 0.5 * (s / 2.0) * l * h
    return StudDims("cross", h, vol, {"square_side_m": s, "arm_length_m": l, "arm_base_m": s / 2.0})


_BUILDERS = {"round": round_dims, "square": square_dims, "hex": hex_dims,
             "wedge": wedge_dims, "cross": cross_dims, "bladed": bladed_dims}


def stud_dims(shape: str, **kw) -> StudDims:
    """Dimensions of ``shape`` (one of :data:`SHAPES`)."""
    try:
        return _BUILDERS[shape](**kw)
    except KeyError:
        raise ValueError(f"unknown stud shape {shape!r}; choose one of {', '.join(SHAPES)}") from None


def _regular(n: int, side: float, phase: float) -> np.ndarray:
    circ = side / (2.0 * math.sin(math.pi / n))
    ang = phase + 2.0 * math.pi * np.arange(n) / n
    return np.column_stack([circ * np.cos(ang), circ * np.sin(ang)])


def _polygon(d: StudDims, tip: bool) -> np.ndarray | None:
    p = d.params
    if d.shape == "square":
        s = p["tip_side_m"] if tip else p["base_side_m"]
        return _regular(4, s, math.pi / 4.0)
    if d.shape == "hex":
        s = p["tip_side_m"] if tip else p["base_side_m"]
        return _regular(6, s, 0.0)
    if d.shape == "cross":
        s, l, w = p["square_side_m"], p["arm_length_m"], p["arm_base_m"]
        q, hw = s / 2.0, w / 2.0
        pts = []
        for k in range(4):  # arms on +x, +y, -x, -y; counter-clockwise
            c, sn = math.cos(k * math.pi / 2), math.sin(k * math.pi / 2)
            for (u, v) in ((q, -q), (q, -hw), (q + l, 0.0), (q, hw)):
                pts.append((c * u - sn * v, sn * u + c * v))
        return np.array(pts)
    if d.shape == "wedge":
        if tip:
            e = p["edge_offset"] * p["base_short_m"] / 2.0
            c = p["tip_edge_m"] / 2.0
            return np.array([[e, -c], [e, c]])
        a, b = p["base_long_m"] / 2.0, p["base_short_m"] / 2.0
        return np.array([[-b, -a], [b, -a], [b, a], [-b, a]])
    return None
