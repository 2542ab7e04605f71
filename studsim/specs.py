"""The one place where the resolved config becomes the libraries' specs.

Every other module asks here for a material, a bracket, an assembly, a fibre set or the
coupling's settings, so a key is read in one place and its default lives in
:file:`studsim/defaults.toml` only.  Units: SI, as the keys' names say.
"""
from __future__ import annotations

import numpy as np

from coupling.settings import CouplingSettings
from dem.grains import TABLE_3_1_OPENINGS_MM, TABLE_3_1_RETAINED_G, GrainSizes, sieve_curve
from dem.materials import FrictMat
from dem.packing import Zones
from geometry.builders import AssemblySpec, BracketSpec

from .errors import UserError

#: the push directions of the thesis's two push cases (section 3.3): two studs lead (+x),
#: or one stud leads and two trail (+y)
PUSH_DIRECTIONS = {"two-stud": np.array([1.0, 0.0, 0.0]), "three-stud": np.array([0.0, 1.0, 0.0])}


def grains(cfg, src: str = "config") -> GrainSizes:
    """The bed's grain sizes (``bed.size_distribution``, ``bed.coarse_graining``; :mod:`dem.grains`)."""
    b = cfg["bed"]
    kind, k = b["size_distribution"], b["coarse_graining"]
    if kind == "monodisperse":
        return GrainSizes(radius_m=b["radius_m"] * k, scale=k)
    if kind == "table-3.1":
        return sieve_curve(TABLE_3_1_OPENINGS_MM, TABLE_3_1_RETAINED_G, k, "table-3.1")
    try:
        return sieve_curve(b["sieve_openings_mm"], b["sieve_retained"], k, "sieve")
    except ValueError as e:
        raise UserError(f"{src}: keys 'bed.sieve_openings_mm' = {b['sieve_openings_mm']!r} and 'bed.sieve_retained' = "
                        f"{b['sieve_retained']!r}: {e}") from None


def zone_travel_xy_m(cfg) -> tuple[float, float]:
    """The xy path [m] of the studs' axis that a graded bed's fine zone follows: a push's
    travel along its direction, (0, 0) for a rotation (the axis stays put)."""
    p = cfg["protocol"]
    if p["kind"] != "push":
        return 0.0, 0.0
    d = PUSH_DIRECTIONS[p["push_direction"]] * p["push_travel_m"]
    return float(d[0]), float(d[1])


def zones(cfg, src: str = "config") -> Zones | None:
    """A graded bed's zones (``bed.fine_zone_radius_m``, ``bed.outer_coarse_graining``; for a
    push the zone follows the studs' axis over the travel: :func:`zone_travel_xy_m`), None
    for a bed of one grain set."""
    b = cfg["bed"]
    if not b["fine_zone_radius_m"] > 0:
        return None
    return Zones(b["fine_zone_radius_m"], grains(cfg, src).scaled(b["outer_coarse_graining"]), zone_travel_xy_m(cfg))


def radius_bounds(cfg, src: str = "config") -> tuple[float, float]:
    """(the smallest, the largest) radius a grain of the bed can have [m], over every zone."""
    g, z = grains(cfg, src), zones(cfg, src)
    if z is None:
        return g.r_min, g.r_max
    return min(g.r_min, z.outer.r_min), max(g.r_max, z.outer.r_max)


def lowering_force_window_m(cfg, src: str = "config") -> float:
    """The travel over which the lowering's end force is fitted [m]: one mass-median diameter
    of the grains the studs meet (the bed's, or a graded bed's inner zone's), the period of the
    grain layers' oscillation in the force (:func:`studsim.postprocess.end_value`)."""
    return grains(cfg, src).d50_m


def material(cfg, name: str) -> FrictMat:
    """The DEM material ``materials.<name>`` (Yade's FrictMat and its two extensions)."""
    m = cfg["materials"][name]
    return FrictMat(m["young_Pa"], m["poisson"], m["density_kg_m3"], m["friction_deg"],
                    m["restitution"], m["rolling_friction"], name=name)


def bracket_spec(cfg) -> BracketSpec:
    """The rigid bracket's DEM wall (``studs.*``)."""
    st = cfg["studs"]
    return BracketSpec(shape=st["shape"], ring_radius_m=st["ring_radius_m"], turn_deg=st["turn_deg"],
                       include_plate=st["include_plate"], mesh_size_m=st["mesh_size_m"],
                       curvature_points=st["curvature_points"], facets=st["facets"],
                       layout=tuple(tuple(r) for r in st["layout"]), mesh_file=st["mesh_file"],
                       mesh_unit=st["mesh_unit"], mesh_tip=st["mesh_tip"])


def assembly_spec(cfg) -> AssemblySpec:
    """The deformable assembly of the FEM (``studs.*`` for the layout, ``fem.*`` for the mesh)."""
    st, f = cfg["studs"], cfg["fem"]
    return AssemblySpec(shape=st["shape"], ring_radius_m=st["ring_radius_m"], turn_deg=st["turn_deg"],
                        mesh_size_m=f["mesh_size_m"], tip_mesh_size_m=f["tip_mesh_size_m"] or None,
                        curvature_points=f["curvature_points"], foot_thickness_m=f["foot_thickness_m"])


def fem_materials(cfg) -> dict:
    """Linear-elastic materials of the assembly's regions (``fem.stud``, ``fem.sole``, ``fem.foot``)."""
    from fem.materials import ElasticMaterial
    f = cfg["fem"]
    return {k: ElasticMaterial(f[k]["young_Pa"], f[k]["poisson"], f[k]["density_kg_m3"], k)
            for k in ("stud", "sole", "foot")}


def coupling_settings(cfg) -> CouplingSettings:
    """The staggered loop's settings (``coupling.*``)."""
    c = cfg["coupling"]
    return CouplingSettings(scheme=c["scheme"], n_sub=int(c["n_sub"]), relaxation=float(c["relaxation"]),
                            tolerance=float(c["tolerance"]), max_iterations=int(c["max_iterations"]),
                            max_displacement_m=float(c["max_displacement_m"]),
                            field_interval_s=float(c["field_interval_s"]), elastic_rate=bool(c["elastic_rate"]),
                            fallback=c["fallback"], fallback_steps=int(c["fallback_steps"]))


def fibre_set(cfg, material_id: int):
    """The grass (``grass.*``, ``materials.fibre``) as a :class:`dem.fibres.FibreSet`."""
    from dem.fibres import FibreSet, FibreSpec, lean_directions, tuft_layout
    b, g, s = cfg["bed"], cfg["grass"], cfg["solver"]
    fm = cfg["materials"]["fibre"]
    spec = FibreSpec(young_Pa=fm["young_Pa"], density_kg_m3=fm["density_kg_m3"], radius_m=g["radius_m"],
                     poisson_continuum=g["poisson_continuum"], height_m=g["height_m"], segments=int(g["segments"]))
    if spec.segments < 1 or (g["mode"] == "flexible" and spec.segments < 2):
        raise UserError(f"grass.segments = {g['segments']}: a flexible tuft needs at least 2 segments")
    roots = tuft_layout(b["box_inside_m"], g["spacing_x_m"], g["spacing_y_m"])
    # flexible tufts lean (they must be able to buckle); frozen ones stand plumb as App. J's
    dirs = lean_directions(len(roots), g["lean_deg"] if g["mode"] == "flexible" else 0.0, s["seed"])
    return FibreSet(roots, spec, material_id, direction=dirs, rigid=g["mode"] == "rigid", damping=g["damping"],
                    mass_scaling=g["mass_scaling"], wall_contact=g["wall_contact"],
                    tuft_contact=g["tuft_contact"])
