"""The engine's mirror symmetry: a mirrored scene evolves into the mirror image of the
scene, to the bit.

Newton's laws, the contact law (Yade's Cundall-Strack with its shear-history rotation and
rolling resistance) and Cundall's damping are covariant under a reflection: positions,
velocities and forces map as vectors, spins and torques as pseudo-vectors
(:mod:`dem.symmetry`).  IEEE arithmetic is sign-symmetric and the engine's contact lists
are ordered by sphere and triangle ids, not by coordinates, so a mirrored scene whose
triangles keep their vertex order runs through the same arithmetic, sign for sign: any
term that treats +x and -x differently (a non-covariant formula, an order that depends on
coordinates) shows as a first differing bit.  With reversed windings (the geometric
mirror, outward normals kept) the closest points are computed in another vertex order:
the same to round-off, then apart as a chaotic run parts from a perturbed copy.
"""
import numba
import numpy as np
import pytest

from dem.materials import FrictMat
from dem.packing import random_positions, region_box_mesh
from dem.scene import Scene
from dem.symmetry import QUARTER_TURN_Z, SignedPermutation, mirror_pseudovectors, mirror_vectors, reflected, transformed
from geometry.builders import BracketSpec, bracket_surface


def _bed(rolling: bool):
    """~190 spheres of 3-4 mm poured into a 70 mm box for 400 steps (in motion, touching
    one another and the floor), three faceted round studs on the 20 mm ring just above."""
    s = Scene(damping=0.2)
    m = s.add_material(FrictMat(2e6, 0.45, 1500, 30, restitution=0.5 if rolling else 1.0,
                                rolling_friction=0.1 if rolling else 0.0))
    steel = s.add_material(FrictMat(2e11, 0.3, 7850, 22))
    s.add_wall(region_box_mesh((-0.035, -0.035, 0.0), (0.035, 0.035, 0.08)), steel, name="box")
    rng = np.random.default_rng(3)
    pts = random_positions((-0.034, -0.034, 0.001), (0.034, 0.034, 0.04), 4e-3, 190, 3)
    s.add_spheres(pts, rng.uniform(3e-3, 4e-3, len(pts)), m)
    s.set_time_step(0.3 * s.rayleigh_time_step())
    s.run(400)
    top = float((s.pos[:, 2] + s.radius).max())
    studs = bracket_surface(BracketSpec(facets=12)).transformed(shift=(0.0, 0.0, top - 0.006))
    w = s.add_wall(studs, steel, name="studs")
    return s, w


def _drive(scene, w, motions):
    """Run the (velocity, angular velocity, steps) legs; the stud wall's force [N] and
    torque [N m] per step."""
    F, T = [], []
    for v, om, n in motions:
        scene.set_wall_motion(w, v, om)
        rec = scene.run(n)
        F.append(rec.wall_force_N[:, w].copy())
        T.append(rec.wall_torque_Nm[:, w].copy())
    return np.vstack(F), np.vstack(T)


def _mirror_motions(motions, axis):
    return [(mirror_vectors(v, axis), mirror_pseudovectors(om, axis), n) for v, om, n in motions]


LOWER = (np.array([0.0, 0.0, -0.2]), np.zeros(3), 300)
CASES = {
    # lowered, then turned about the ring's axis: x -> -x maps the ring onto itself
    "rotation": (0, [LOWER, (np.zeros(3), np.array([0.0, 0.0, 8.0]), 300)]),
    # lowered, then pushed along +y: mirrored across the push direction (x -> -x)
    "push-along-mirror-plane": (0, [LOWER, (np.array([0.0, 0.4, 0.0]), np.zeros(3), 300)]),
    # lowered, then pushed along +x: mirrored across its normal plane (the push reverses)
    "push-reversed": (0, [LOWER, (np.array([0.4, 0.0, 0.0]), np.zeros(3), 300)]),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_mirrored_scene_runs_into_the_mirror_image_to_the_bit(name):
    axis, motions = CASES[name]
    n0 = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        base, w = _bed(rolling=name == "rotation")
        a = reflected(base, None)
        b = reflected(base, axis, reverse_windings=False)
        Fa, Ta = _drive(a, w, motions)
        Fb, Tb = _drive(b, w, _mirror_motions(motions, axis))
    finally:
        numba.set_num_threads(n0)
    assert np.abs(Ta[:, 2]).max() > 1e-4 and np.abs(Fa).max() > 0.1  # the studs work the bed
    assert np.array_equal(Fb, mirror_vectors(Fa, axis))
    assert np.array_equal(Tb, mirror_pseudovectors(Ta, axis))
    assert np.array_equal(b.pos, mirror_vectors(a.pos, axis))
    assert np.array_equal(b.angvel, mirror_pseudovectors(a.angvel, axis))


def test_mirror_with_outward_normals_agrees_to_round_off_then_parts_like_chaos():
    """The geometric mirror (windings reversed) differs only in the closest points'
    vertex order: the first steps agree to round-off and the two part gradually (chaos
    amplifying round-off, no jump: about 1e-12 m after 100 steps here, 1e-4 m after 300):
    the windings carry no physics."""
    n0 = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        base, w = _bed(rolling=False)
        a = reflected(base, None)
        b = reflected(base, 0)
        a.set_wall_motion(w, LOWER[0], LOWER[1])
        b.set_wall_motion(w, LOWER[0], LOWER[1])
        gaps = []
        for _ in range(4):
            a.run(25)
            b.run(25)
            gaps.append(np.abs(b.pos - mirror_vectors(a.pos, 0)).max())
    finally:
        numba.set_num_threads(n0)
    gaps = np.array(gaps)
    assert gaps[0] < 1e-15  # metres: a few ulps of a 4 mm coordinate
    assert gaps[-1] < 1e-10 and np.all(np.diff(np.log10(np.maximum(gaps, 1e-20))) < 3)


def test_a_quarter_turn_of_the_scene_runs_into_the_turned_image_to_the_bit():
    """A mirror maps each component to itself (with its sign), so a sign error in one
    component of a cross product stays mirror-covariant; a quarter turn about z exchanges x
    and y and catches it.  The box maps onto itself, the stud ring onto a turned ring."""
    q = SignedPermutation(*QUARTER_TURN_Z)
    _, motions = CASES["rotation"]
    n0 = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        base, w = _bed(rolling=True)
        a = transformed(base, None)
        b = transformed(base, q)
        Fa, Ta = _drive(a, w, motions)
        Fb, Tb = _drive(b, w, [(q.vectors(v), q.pseudovectors(om), n) for v, om, n in motions])
    finally:
        numba.set_num_threads(n0)
    assert np.abs(Ta[:, 2]).max() > 1e-4
    assert np.array_equal(Fb, q.vectors(Fa)) and np.array_equal(Tb, q.pseudovectors(Ta))
    assert np.array_equal(b.pos, q.vectors(a.pos)) and np.array_equal(b.angvel, q.pseudovectors(a.angvel))


def test_the_image_carries_the_contact_history_mapped():
    """A bed that has run (shear forces and rolling moments built up in its contacts) mapped
    with its histories: the identity's copy goes on exactly as the scene itself, the mirror
    image as its mirror image, to the bit."""
    n0 = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        base, w = _bed(rolling=True)
        base.set_wall_motion(w, LOWER[0], LOWER[1])
        base.run(150)  # the studs in the bed: wall contacts with history too
        a = transformed(base, None, history="all")
        b = reflected(base, 0, reverse_windings=False, history="all")
        assert np.abs(a.contact_lists()["pairs"]["c"][:, 0:3]).max() > 0  # a history to carry
        ra, rb, r0 = a.run(200), b.run(200), base.run(200)
    finally:
        numba.set_num_threads(n0)
    assert np.array_equal(a.pos, base.pos) and np.array_equal(ra.wall_torque_Nm, r0.wall_torque_Nm)
    assert np.array_equal(b.pos, mirror_vectors(a.pos, 0))
    assert np.array_equal(rb.wall_torque_Nm, mirror_pseudovectors(ra.wall_torque_Nm, 0))


def test_the_mirrored_bed_takes_its_wall_history_onto_the_walls_as_they_are():
    """The bed mirrored with every history and the walls kept (``walls=False``): each wall
    contact's history moves onto the triangle under its mirrored contact point, so on a
    set-up that is symmetric as a surface (the box, the studs on the ring) it runs as the
    geometric mirror does to round-off, where dropping the wall history moves the grains by
    microns in one step; walls that are not symmetric are refused."""
    n0 = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        base, w = _bed(rolling=True)
        base.set_wall_motion(w, LOWER[0], LOWER[1])
        base.run(150)
        assert base.contact_lists()["wall_slots"]["on"].sum() > 10  # wall contacts with history
        c = reflected(base, 0, reverse_windings=True, history="all")
        b = reflected(base, 0, walls=False, history="all")
        bp = reflected(base, 0, walls=False, history="pairs")
        rc, rb, _ = c.run(10), b.run(10), bp.run(10)
        assert np.abs(b.pos - c.pos).max() < 1e-12
        assert np.allclose(rb.wall_torque_Nm, rc.wall_torque_Nm, rtol=1e-9, atol=1e-15)
        assert np.abs(bp.pos - c.pos).max() > 1e-9
        base.set_wall_displacement(w, np.tile([0.002, 0.0, 0.0], (len(base.wall_reference_points(w)), 1)))
        with pytest.raises(ValueError, match="not symmetric"):
            reflected(base, 0, walls=False, history="all")
    finally:
        numba.set_num_threads(n0)


@pytest.mark.parametrize("case", ["infill-rotation", "infill-rotation-graded", "quick-rotation"])
def test_the_cases_set_ups_are_mirror_symmetric_surfaces(case):
    """The studs and the box of the rotation cases map onto themselves under x -> -x as
    surfaces (whatever their triangulations), so that a handedness in their runs can only come
    from the bed; a stud ring turned off its symmetric pose is caught."""
    from pathlib import Path

    from dem.symmetry import surface_asymmetry_m
    from studsim.config import load_case
    from studsim.scene_build import base_scene
    from studsim.specs import bracket_spec
    cfg, _ = load_case(Path(__file__).resolve().parents[1] / "cases" / case, [])
    studs = bracket_surface(bracket_spec(cfg))
    assert surface_asymmetry_m(studs.points, studs.triangles, 0) < 1e-12
    sc = base_scene(cfg)
    for w in range(len(sc.wall_names)):
        assert surface_asymmetry_m(sc.wall_reference_points(w), sc.wall_triangles(w), 0) < 1e-12
    turned = bracket_surface(BracketSpec(turn_deg=7.0, facets=12))
    assert surface_asymmetry_m(turned.points, turned.triangles, 0) > 1e-4
