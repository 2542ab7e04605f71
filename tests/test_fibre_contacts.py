"""Fibre-wall contacts along the segments: a capsule pressed against a mesh edge between two
nodes, against a face, and against an edge at a node, gives the force of the contact law
(kn x overlap, Ip2_FrictMat_FrictMat_FrictPhys stiffness of the fibre radius), once."""
import numpy as np
import pytest

from dem.fibres import FibreSet, FibreSpec
from dem.materials import contact_stiffness

E_STEEL, E_PE, NU = 200e9, 1e9, 0.3


def _scene(wall_contact, pts, tris, velocity=(0.0, 0.0, 0.0), mass_scaling=1e6, dt=1e-6):
    """One vertical 22 mm tuft of 10 segments (nodes every 2.2 mm) rooted at the origin and a
    steel wall of the given triangles; heavy nodes (``mass_scaling``) so that one step leaves
    the fibre where it was."""
    from dem.materials import FrictMat
    from dem.scene import Scene
    from geometry.mesh import SurfaceMesh
    sc = Scene(gravity_m_s2=(0.0, 0.0, 0.0), damping=0.0)
    steel = sc.add_material(FrictMat(young_Pa=E_STEEL, poisson=NU, density_kg_m3=8050.0, friction_deg=0.0,
                                     name="steel"))
    pe = sc.add_material(FrictMat(young_Pa=E_PE, poisson=NU, density_kg_m3=920.0, friction_deg=0.0, name="fibre"))
    spec = FibreSpec(segments=10)
    f = FibreSet([[0.0, 0.0, 0.0]], spec, pe, damping=0.0, mass_scaling=mass_scaling, wall_contact=wall_contact)
    sc.add_fibres(f)
    w = sc.add_wall(SurfaceMesh(np.asarray(pts, float), np.asarray(tris), np.zeros(len(tris), np.int64)), steel,
                    name="wall")
    sc.set_time_step(dt)
    if any(velocity):
        sc.set_wall_motion(w, velocity_m_s=velocity)
    return sc, f, w, spec


def _kn(rf):
    return contact_stiffness(E_PE, rf, NU, E_STEEL, rf, NU)[0]


def _knife(x_edge, z_edge):
    """A horizontal steel sheet in the plane z = z_edge whose edge (parallel to y) lies at
    x = x_edge and which extends towards +x."""
    return ([[x_edge, -0.01, z_edge], [0.03, -0.01, z_edge], [0.03, 0.01, z_edge], [x_edge, 0.01, z_edge]],
            [[0, 1, 2], [0, 2, 3]])


@pytest.mark.parametrize("wall_contact", ["segments", "nodes"])
def test_a_mesh_edge_between_two_nodes_presses_on_the_capsule(wall_contact):
    """The sheet's edge crosses the tuft between nodes 5 and 6 (z = 12.1 mm, 1.1 mm from each),
    0.1 mm into the 0.6 mm capsule: the segment contact gives kn x 0.1 mm along +x on the wall;
    the node spheres alone (1.1 mm from the edge) feel nothing."""
    spec = FibreSpec(segments=10)
    rf, delta = spec.radius_m, 1e-4
    sc, f, w, _ = _scene(wall_contact, *_knife(rf - delta, 0.0121))
    rec = sc.run(1)
    F = rec.wall_force_N[0, w]
    if wall_contact == "nodes":
        assert np.all(F == 0.0)
        return
    assert F[0] == pytest.approx(_kn(rf) * delta, rel=1e-6)
    assert abs(F[1]) < 1e-9 * F[0] and abs(F[2]) < 1e-9 * F[0]
    # the force acts at the edge, at the height where it crosses the fibre
    assert rec.wall_torque_Nm[0, w, 1] == pytest.approx(F[0] * (0.0121 - sc.wall_p[w, 2]), rel=1e-6)


@pytest.mark.parametrize("wall_contact", ["segments", "nodes"])
def test_a_face_on_the_tip_gives_one_contact(wall_contact):
    """A horizontal face 0.1 mm into the tip node's sphere (a tuft's end): kn x 0.1 mm upward
    on the wall, the same with and without segment contacts (the segment's closest point is
    the node, whose contact has it)."""
    spec = FibreSpec(segments=10)
    rf, delta = spec.radius_m, 1e-4
    z = spec.height_m + rf - delta
    pts = [[-0.01, -0.01, z], [0.01, -0.01, z], [0.01, 0.01, z], [-0.01, 0.01, z]]
    sc, f, w, _ = _scene(wall_contact, pts, [[0, 2, 1], [0, 3, 2]])
    F = sc.run(1).wall_force_N[0, w]
    assert F[2] == pytest.approx(_kn(rf) * delta, rel=1e-6)
    assert abs(F[0]) < 1e-9 * F[2] and abs(F[1]) < 1e-9 * F[2]


def test_an_edge_at_a_node_is_counted_once():
    """The sheet's edge at node 5's height (z = 11.0 mm), 0.1 mm into the capsule: the two
    segments meeting there both find that node closest, and the node's contact alone acts:
    kn x 0.1 mm, not twice."""
    spec = FibreSpec(segments=10)
    rf, delta = spec.radius_m, 1e-4
    sc, f, w, _ = _scene("segments", *_knife(rf - delta, 0.011))
    F = sc.run(1).wall_force_N[0, w]
    assert F[0] == pytest.approx(_kn(rf) * delta, rel=1e-6)


def test_an_edge_pushed_through_a_tuft_between_its_nodes_bends_it():
    """The sheet's edge at z = 12.1 mm (between two nodes) moving along -x into a light tuft
    (polyethylene's own inertia x 100) for 2 mm: with segment contacts the tuft bends ahead of
    it and pushes back with the cantilever stiffness of that height (between 3EI/L^3 and
    3EI/a^3 of the travel past contact); with node spheres alone the edge slips through."""
    spec = FibreSpec(segments=10)
    rf = spec.radius_m
    x0, v, n = 0.001 + rf, -0.05, 1000  # starts 1 mm clear, moves 2.5 mm
    out = {}
    for mode in ("segments", "nodes"):
        pts, tris = _knife(x0, 0.0121)
        sc, f, w, _ = _scene(mode, pts, tris, velocity=(v, 0.0, 0.0), mass_scaling=100.0, dt=5e-5)
        f.damping = 0.5
        rec = sc.run(n)
        out[mode] = rec.wall_force_N[:, w, 0]
    assert np.all(out["nodes"] == 0.0)
    fx = out["segments"]
    assert fx[:300].max() == 0.0 and fx[-1] > 0.0
    travel = -v * n * 5e-5 - 0.001
    EI = spec.young_Pa * spec.second_moment_m4
    assert 3 * EI / spec.height_m ** 3 * travel * 0.8 < fx[-1] < 3 * EI / 0.0121 ** 3 * travel * 1.2


def _crossing_tufts(delta, tuft_contact=True, mass_scaling=1e6):
    """Tuft A vertical at the origin; tuft B horizontal along +x, rooted 12.1 mm before A's
    axis so that both cross mid-segment (at 12.1 mm along each), their axes 2 rf - delta
    apart along y."""
    from dem.materials import FrictMat
    from dem.scene import Scene
    from geometry.mesh import SurfaceMesh
    spec = FibreSpec(segments=10)
    rf = spec.radius_m
    sc = Scene(gravity_m_s2=(0.0, 0.0, 0.0), damping=0.0)
    steel = sc.add_material(FrictMat(young_Pa=E_STEEL, poisson=NU, density_kg_m3=8050.0, friction_deg=0.0,
                                     name="steel"))
    pe = sc.add_material(FrictMat(young_Pa=E_PE, poisson=NU, density_kg_m3=920.0, friction_deg=0.0, name="fibre"))
    roots = [[0.0, 0.0, 0.0], [-0.0121, 2 * rf - delta, 0.0121]]
    f = FibreSet(roots, spec, pe, direction=[[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]], damping=0.0,
                 mass_scaling=mass_scaling, tuft_contact=tuft_contact)
    sc.add_fibres(f)
    # a far-away floor: the scene needs a wall to set its step from
    pts = [[0.1, 0.1, -0.01], [0.12, 0.1, -0.01], [0.12, 0.12, -0.01]]
    sc.add_wall(SurfaceMesh(np.array(pts), np.array([[0, 1, 2]]), np.zeros(1, np.int64)), steel, name="far")
    sc.set_time_step(1e-6)
    return sc, f, spec


@pytest.mark.parametrize("tuft_contact", [True, False])
def test_two_crossing_capsules_repel_with_the_force_of_the_law(tuft_contact):
    """Overlapping 0.1 mm where they cross: each tuft is pushed away from the other along y
    with kn x 0.1 mm (fibre-fibre Ip2 stiffness), equal and opposite, shared by the two nodes
    of the crossing segment; with the contacts off they pass through each other."""
    delta = 1e-4
    sc, f, spec = _crossing_tufts(delta, tuft_contact)
    sc.run(1)
    npt = spec.segments + 2
    p = (f.mass * f.v[:, 1]) / sc.dt  # momentum gained in the step / dt = the mean force [N]
    fa, fb = p[:npt].sum(), p[npt:].sum()
    if not tuft_contact:
        assert fa == 0.0 and fb == 0.0
        return
    kn = contact_stiffness(E_PE, spec.radius_m, NU, E_PE, spec.radius_m, NU)[0]
    assert fa == pytest.approx(-kn * delta, rel=1e-3)
    assert fb == pytest.approx(kn * delta, rel=1e-3)
    # on A, the two nodes on either side of the crossing (11.0 and 13.2 mm) share it equally
    assert p[1 + 5] == pytest.approx(p[1 + 6], rel=1e-3) and p[1 + 5] == pytest.approx(fa / 2, rel=1e-3)


def test_crossing_tufts_released_part_without_gaining_energy():
    """Released from a 2 um overlap at polyethylene's own inertia and no damping, the two
    tufts spring apart, vibrate and strike each other again for 60 ms: the energy they carry
    stays at the contact's elastic energy at release, within the leapfrog's measure of the
    stiff axial modes the strike excites (omega h = 0.5 at 18 sub-steps: ~10 %).  Tufts that
    saw each other at the step's start instead of stepping together gained x1700 here."""
    delta = 2e-6
    sc, f, spec = _crossing_tufts(delta, True, mass_scaling=1.0)
    sc.set_time_step(2e-5)
    kn = contact_stiffness(E_PE, spec.radius_m, NU, E_PE, spec.radius_m, NU)[0]
    e0 = 0.5 * kn * delta ** 2
    seen = []
    for _ in range(10):
        sc.run(300)
        seen.append(sum(f.energy().values()) / e0)
    assert 0.5 < min(seen) and max(seen) < 1.3


def _stud_among_tufts(skin_fraction):
    """The thesis's round stud (faceted) lowered fast onto a patch of 15 leaning tufts (the grass
    cases' tufts, friction and damping), its tip on a tuft: tufts caught by the tip snap free of
    its edge, and their nodes move farther within one step than a small skin."""
    from dem.fibres import lean_directions, tuft_layout
    from dem.materials import STEEL, FrictMat
    from dem.scene import Scene
    from geometry.builders import faceted_stud_surface
    from geometry.mesh import SurfaceMesh
    sc = Scene(gravity_m_s2=(0.0, 0.0, -9.81), damping=0.2, skin_fraction=skin_fraction)
    steel = sc.add_material(STEEL)
    pe = sc.add_material(FrictMat(young_Pa=E_PE, poisson=NU, density_kg_m3=920.0, friction_deg=33.0, name="fibre"))
    sc.set_pair_friction(steel, pe, 14.04)
    roots = tuft_layout(0.04, 9e-3, 19.05e-3)
    f = FibreSet(roots, FibreSpec(segments=10), pe, direction=lean_directions(len(roots), 3.0, 1), damping=0.2,
                 mass_scaling=100.0)
    sc.add_fibres(f)
    # a steel sheet just above the roots, below every free node, listed before the stud: the
    # nodes' candidate lists then hold two walls' triangles (one of them never touched)
    sheet = np.array([[-0.03, -0.03, 0.5e-3], [0.03, -0.03, 0.5e-3], [0.03, 0.03, 0.5e-3], [-0.03, 0.03, 0.5e-3]])
    sc.add_wall(SurfaceMesh(sheet, np.array([[0, 1, 2], [0, 2, 3]]), np.zeros(2, np.int64)), steel, name="sheet")
    stud = faceted_stud_surface("round")
    w = sc.add_wall(SurfaceMesh(stud.points + np.array([-0.018, 0.0, 0.023]), stud.triangles), steel, name="stud")
    sc.set_time_step(2.5636e-4)
    sc.set_wall_motion(w, velocity_m_s=(0.0, 0.0, -0.02))
    return sc, f, w


def test_fibre_wall_contacts_do_not_depend_on_the_verlet_skin():
    """The contact lists are checked after each step, but a tuft snapping free of a stud edge
    moves its nodes by more than a small skin within the step: such a node tests every wall
    triangle for the rest of the step.  So a skin of 0.3 fibre radii (0.18 mm; the nodes escape
    their lists in thousands of sub-steps) and one of 10 radii (6 mm) give the same trajectory to
    the bit (without the fallback the small skin misses contacts: the final force differs in its
    third digit)."""
    runs = []
    for skin_fraction in (0.3, 10.0):
        sc, f, w = _stud_among_tufts(skin_fraction)
        rec = sc.run(3900)  # the tip from 23 mm to 3 mm
        runs.append((f.x.copy(), rec.wall_force_N[:, w].copy(), sc.fibre_escapes.copy(), sc.n_rebuilds))
    (x_small, f_small, esc_small, reb_small), (x_big, f_big, esc_big, reb_big) = runs
    assert esc_small[0] > 10 * esc_big[0] and reb_small > 3 * reb_big  # the small skin's nodes do escape
    assert np.array_equal(x_small, x_big)
    assert np.array_equal(f_small, f_big)
    assert np.abs(f_small[:, 2]).max() > 1.0  # the stud meets tufts: the runs are not empty ones


def test_a_node_that_outruns_its_list_within_a_step_still_meets_the_wall():
    """A tuft flung at 15 m/s at a steel sheet 2.5 mm away crosses it within one 0.26 ms step
    (3.8 mm), while its nodes' lists, built at the step's start with a skin of 0.3 fibre radii,
    hold no triangle beyond 2 mm: the nodes leave their lists' reach during the step, test every
    triangle, and meet the sheet, exactly as with a skin of 20 radii whose lists hold it."""
    pts = [[0.0025, -0.01, -0.005], [0.0025, 0.01, -0.005], [0.0025, 0.01, 0.03], [0.0025, -0.01, 0.03]]
    tris = [[0, 1, 2], [0, 2, 3]]
    runs = []
    for skin_fraction in (0.3, 20.0):
        from dem.materials import FrictMat
        from dem.scene import Scene
        from geometry.mesh import SurfaceMesh
        sc = Scene(gravity_m_s2=(0.0, 0.0, 0.0), damping=0.0, skin_fraction=skin_fraction)
        steel = sc.add_material(FrictMat(young_Pa=E_STEEL, poisson=NU, density_kg_m3=8050.0, friction_deg=0.0,
                                         name="steel"))
        pe = sc.add_material(FrictMat(young_Pa=E_PE, poisson=NU, density_kg_m3=920.0, friction_deg=0.0,
                                      name="fibre"))
        f = FibreSet([[0.0, 0.0, 0.0]], FibreSpec(segments=10), pe, damping=0.0)
        sc.add_fibres(f)
        w = sc.add_wall(SurfaceMesh(np.asarray(pts, float), np.asarray(tris), np.zeros(2, np.int64)), steel,
                        name="sheet")
        sc.set_time_step(2.5636e-4)
        free = f.free.astype(bool)
        f.v[free, 0] = 15.0
        rec = sc.run(1)
        runs.append((f.x.copy(), rec.wall_force_N[0, w].copy(), sc.fibre_escapes.copy()))
    (x_small, f_small, esc_small), (x_big, f_big, esc_big) = runs
    assert esc_small[0] > 0 and esc_big[0] == 0
    assert f_small[0] > 0.0  # pushed along +x, onto the sheet
    assert np.array_equal(x_small, x_big) and np.array_equal(f_small, f_big)
    assert x_small[free, 0].max() < 0.0025  # no node went through


def _grain_at_a_tuft(skin_fraction):
    """One vertical polyethylene tuft at the origin and a dense rubber-like grain of r = 1 mm at
    mid-segment height, 0.3 mm clear of the capsule and moving at it along -x at 5 m/s: within
    one step of 0.1 ms it travels 0.5 mm, 0.2 mm into the capsule."""
    from dem.materials import FrictMat
    from dem.scene import Scene
    from geometry.mesh import SurfaceMesh
    spec = FibreSpec(segments=10)
    rf, r = spec.radius_m, 1e-3
    sc = Scene(gravity_m_s2=(0.0, 0.0, 0.0), damping=0.0, skin_fraction=skin_fraction)
    grain = sc.add_material(FrictMat(young_Pa=3e6, poisson=0.49, density_kg_m3=1e4, friction_deg=30.0, name="grain"))
    pe = sc.add_material(FrictMat(young_Pa=E_PE, poisson=NU, density_kg_m3=920.0, friction_deg=30.0, name="fibre"))
    sc.add_fibres(FibreSet([[0.0, 0.0, 0.0]], spec, pe, damping=0.0, mass_scaling=1.0))
    sc.add_spheres(np.array([[rf + r + 3e-4, 0.0, 0.0121]]), np.array([r]), grain, vel=np.array([[-5.0, 0.0, 0.0]]))
    pts = [[0.1, 0.1, -0.01], [0.12, 0.1, -0.01], [0.12, 0.12, -0.01]]
    sc.add_wall(SurfaceMesh(np.array(pts), np.array([[0, 1, 2]]), np.zeros(1, np.int64)), grain, name="far")
    sc.set_time_step(1e-4)
    return sc


def test_a_grain_that_outruns_the_fibre_lists_within_a_step_still_meets_the_tuft():
    """The same grain and tuft twice: with a skin of 3 mm the grain is in the tuft's lists from
    the start; with 0.05 mm it is not, and reaches the capsule within the step.  The contact
    outside the lists acts as the listed one does, but without history until the lists are
    rebuilt: the grain leaves the step with the same normal velocity, and a tangential one
    that differs only by the shear spring the listed contact built up over the sub-steps (the
    fibre's own sliding along its axis), a millionth of the normal change here."""
    listed, unlisted = _grain_at_a_tuft(3.0), _grain_at_a_tuft(0.05)
    for sc in (listed, unlisted):
        sc.run(1)
    assert listed.fibre_substeps == unlisted.fibre_substeps > 5
    dv = listed.vel[0, 0] + 5.0
    assert dv > 0.1  # the tuft pushed back on it: 0.48 m/s of its 5
    assert unlisted.vel[0, 0] == pytest.approx(listed.vel[0, 0], rel=1e-9)
    assert abs(unlisted.vel[0, 2] - listed.vel[0, 2]) < 1e-4 * dv
    np.testing.assert_allclose(unlisted.fibres.x, listed.fibres.x, rtol=0, atol=1e-4 * float(np.abs(listed.fibres.x - listed.fibres.x0).max()))
    assert listed.fibre_escapes[3] == 0 and listed.fibre_escapes[4] == 0
    assert unlisted.fibre_escapes[2] > 0 and unlisted.fibre_escapes[3] > 0 and unlisted.fibre_escapes[4] == 0
