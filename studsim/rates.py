"""How fast the protocol moves the studs, and how fast that is for the infill.

``protocol.time_scale`` = k runs the quasi-static parts of the protocol k times faster: the
lowering speed and the rotation rate are multiplied by k (on top of ``protocol.fast``'s
lowering factor), so the same travel takes 1/k of the simulated time.  The push keeps its
2.58 m/s: it is an impact by design (section 3.3), not a quasi-static motion to be sped up.

A quasi-static signal is a function of the travel, so the rows per second of
``timeseries.csv`` are multiplied by k (the same rows per degree) and the slope split
(``record.slope_split_s``, Table 4.1's 2 s) is divided by k (the same 2 degrees).  The
low-pass cut-off (``record.filter_cutoff_hz``, 20 Hz) stays in time: what it removes, the
rattle of the contacts and the transients of slips, has the contacts' time scales, not the
motion's.  Scaled with k it let single-step spikes through (a 200 Hz cut-off passes a tenth
of a one-step spike) and they set the maxima: 320-700 N.mm at k = 10 where the same runs'
torque filtered at 20 Hz peaks at 90-100 N.mm, as at k = 1.  At k = 30 the 20 Hz filter
smooths over 1.5 degrees of rotation.  At k = 1 the run is the thesis's protocol to the bit.

Whether a motion is quasi-static is said by the inertial number (GDR MiDi 2004, Eur. Phys.
J. E 14:341; da Cruz et al. 2005, Phys. Rev. E 72:021309)::

    I = gamma_dot d / sqrt(p / rho_s)

with d the grain diameter (the mass-median one of a graded bed), rho_s the grain density, p the confining pressure and gamma_dot
the shear rate.  Here the shear rate is the fastest wall point's speed v over a shear zone
``SHEAR_ZONE_GRAINS`` grain diameters wide (the width of the shear bands along walls and
around intruders in dense granular flows, GDR MiDi 2004 section 3.1), and the pressure the
overburden at half the tips' final depth h below the levelled bed top,
p = phi rho_s g h / 2 (phi: the settled bed's solid fraction), the mean along the buried
stud.  So I = v / (10 sqrt(phi g h / 2)): neither the grain size nor the density enters.
Granular stresses stop depending on the rate below I ~ 1e-3 (``QUASI_STATIC_I``); a
lowering or rotation above it gets a warning in the log and in ``summary.json``.
"""
from __future__ import annotations

import math

#: the inertial number below which dense granular flow is rate independent (GDR MiDi 2004)
QUASI_STATIC_I = 1e-3
#: the width of the sheared zone around a moving wall, in grain diameters (GDR MiDi 2004)
SHEAR_ZONE_GRAINS = 10.0
#: gravity [m/s^2] (the scene's)
G_M_S2 = 9.81
#: the phases the time scale speeds up; the push is inertial by design
QUASI_STATIC_PHASES = ("lower", "rotate")


def time_scale(protocol: dict, phase: str) -> float:
    """The factor by which ``phase`` runs faster than the thesis's protocol: the phase's own
    ``time_scale_<phase>`` when it is set (> 0), else ``time_scale``; 1 for the push."""
    if phase not in QUASI_STATIC_PHASES:
        return 1.0
    own = float(protocol.get(f"time_scale_{phase}", 0.0) or 0.0)
    return own if own > 0 else float(protocol["time_scale"])


def lowering_speed_m_s(protocol: dict) -> float:
    """The lowering speed [m/s]: ``lower_speed_m_s`` x ``fast_factor`` (when ``fast``) x the
    lowering's time scale (:func:`time_scale`)."""
    v = protocol["lower_speed_m_s"] * (protocol["fast_factor"] if protocol["fast"] else 1.0)
    return v * time_scale(protocol, "lower")


def rotation_rate_rad_s(protocol: dict) -> float:
    """The rotation rate [rad/s]: ``rotation_rate_deg_s`` x the rotation's time scale."""
    return math.radians(protocol["rotation_rate_deg_s"]) * time_scale(protocol, "rotate")


def inertial_number(speed_m_s: float, depth_m: float, solid_fraction: float, grain_diameter_m: float,
                    density_kg_m3: float) -> dict:
    """The inertial number of a wall moving at ``speed_m_s`` with its tips ``depth_m`` below
    the bed top, and the quantities it is made of (module docstring)."""
    h = max(depth_m, grain_diameter_m)  # a tip at or above the top still presses a grain layer
    phi = solid_fraction if solid_fraction == solid_fraction and solid_fraction > 0 else 0.5
    p = phi * density_kg_m3 * G_M_S2 * h / 2.0
    rate = speed_m_s / (SHEAR_ZONE_GRAINS * grain_diameter_m)
    value = rate * grain_diameter_m / math.sqrt(p / density_kg_m3)
    return {"inertial_number": value, "wall_speed_m_s": speed_m_s, "shear_rate_1_s": rate,
            "pressure_Pa": p, "depth_m": h, "solid_fraction": phi, "grain_diameter_m": grain_diameter_m,
            "density_kg_m3": density_kg_m3}


DEFINITION = (f"I = gamma_dot d / sqrt(p / rho_s); gamma_dot = v / ({SHEAR_ZONE_GRAINS:g} d), v the fastest wall "
              "point's speed; p = phi rho_s g h / 2, h the tips' final depth below the levelled bed top, phi the "
              f"settled bed's solid fraction; quasi-static below {QUASI_STATIC_I:g} (GDR MiDi 2004)")


def lowering_travel_m(protocol: dict, tip_start_m: float) -> float:
    """The lowering's travel [m]: ``protocol.lower_depth_m``, less what a placed approach
    (``protocol.approach = "placed"``) skipped, so that the tips end at the start height less
    the depth either way."""
    if protocol["start"] == "height" and protocol["approach"] == "placed":
        return protocol["lower_depth_m"] - max(0.0, protocol["start_height_m"] - tip_start_m)
    return protocol["lower_depth_m"]


def motion_summary(phases, protocol: dict, bed_top_m: float, tip_start_m: float, solid_fraction: float,
                   grain_diameter_m: float, density_kg_m3: float) -> tuple[dict, list[str]]:
    """``summary.json``'s ``motion`` block (per phase: the time scale and the inertial number)
    and the warnings for quasi-static phases above :data:`QUASI_STATIC_I`."""
    depth = bed_top_m - (tip_start_m - lowering_travel_m(protocol, tip_start_m))
    out = {"time_scale": float(protocol["time_scale"]), "definition": DEFINITION,
           "quasi_static_bound": QUASI_STATIC_I, "phases": {}}
    warnings = []
    for ph in phases:
        d = inertial_number(ph.speed_m_s, depth, solid_fraction, grain_diameter_m, density_kg_m3)
        d["time_scale"] = time_scale(protocol, ph.name)
        out["phases"][ph.name] = d
        if ph.name in QUASI_STATIC_PHASES and d["inertial_number"] > QUASI_STATIC_I:
            warnings.append(f"{ph.name}: inertial number {d['inertial_number']:.3g} is above {QUASI_STATIC_I:g}: "
                            "the motion is not quasi-static, the torques may depend on the rate "
                            "(protocol.time_scale; docs/validation/rate-and-domain.md)")
    return out, warnings
