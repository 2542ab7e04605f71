"""Geometry: Appendix A stud sizing, closed outward surfaces, valid tet meshes."""
import math

import numpy as np
import pytest

from geometry import studs
from geometry.mesh import (boundary_triangles, enclosed_volume, is_closed_manifold,
                           is_consistently_oriented, orient_outward, tet_volumes)
from tests.conftest import needs_gmsh

REF_MM3 = 3166.6  # Appendix A


def test_reference_volume_is_the_round_frustum():
    v = studs.reference_volume_m3() * 1e9
    assert v == pytest.approx(REF_MM3, rel=1e-4)
    # independent: frustum = big cone minus small cone
    R, r, h = 9.525, 4.76, 19.05
    H = h * R / (R - r)
    assert v == pytest.approx(math.pi / 3 * (R * R * H - r * r * (H - h)), rel=1e-12)


@pytest.mark.parametrize("shape", studs.SHAPES)
def test_formula_volumes_equal(shape):
    d = studs.stud_dims(shape)
    assert d.volume_m3 == pytest.approx(studs.reference_volume_m3(), rel=1e-9)
    assert d.height_m == pytest.approx(19.05e-3)


def test_appendix_a_derived_sizes():
    sq = studs.square_dims().params
    assert sq["tip_side_m"] == pytest.approx(9.52e-3)
    assert sq["base_side_m"] > sq["tip_side_m"]
    hx = studs.hex_dims().params
    assert hx["tip_area_m2"] == pytest.approx(math.pi * 4.76e-3 ** 2)
    # regular hexagon area from its side
    assert 1.5 * math.sqrt(3) * hx["base_side_m"] ** 2 == pytest.approx(hx["base_area_m2"], rel=1e-12)
    wd = studs.wedge_dims().params
    assert wd["base_short_m"] == pytest.approx(sq["base_side_m"])
    cr = studs.cross_dims().params
    assert cr["arm_base_m"] == pytest.approx(cr["square_side_m"] / 2)
    with pytest.raises(ValueError):
        studs.stud_dims("ellipse")


def test_polygon_areas_match_dims():
    def area(p):
        x, y = p[:, 0], p[:, 1]
        return 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    hx = studs.hex_dims()
    assert area(hx.base_polygon()) == pytest.approx(hx.params["base_area_m2"], rel=1e-12)
    cr = studs.cross_dims()
    assert area(cr.tip_polygon()) * cr.height_m == pytest.approx(cr.volume_m3, rel=1e-12)


def _cube():
    p = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float)
    t = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                  [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]])
    return p, t


def test_mesh_checks_on_a_cube():
    p, t = _cube()
    assert enclosed_volume(p, t) == pytest.approx(1.0)
    assert is_closed_manifold(t) and is_consistently_oriented(t)
    bad = t.copy()
    bad[[1, 5, 7]] = bad[[1, 5, 7]][:, ::-1]
    assert not is_consistently_oriented(bad)
    fixed = orient_outward(p, bad)
    assert is_consistently_oriented(fixed) and enclosed_volume(p, fixed) == pytest.approx(1.0)
    assert not is_closed_manifold(t[:-1])


def test_fixture_bracket_closed_and_outward(bracket_fixture):
    m = bracket_fixture
    for k in range(3):
        s = m.select(k)
        assert is_closed_manifold(s.triangles) and is_consistently_oriented(s.triangles)
        assert enclosed_volume(s.points, s.triangles) > 0


def test_fixture_assembly_valid(assembly_fixture):
    a = assembly_fixture
    v = tet_volumes(a.points, a.tets)
    assert v.min() > 1e-6 * v.mean()
    total = sum(a.region_volume_m3(n) for n in ["stud_0", "stud_1", "stud_2", "sole", "foot"])
    assert total == pytest.approx(v.sum(), rel=1e-12)
    closed = np.vstack([a.surfaces["contact"], a.surfaces["foot_top"]])
    assert is_consistently_oriented(closed)
    assert enclosed_volume(a.points, closed) == pytest.approx(v.sum(), rel=1e-9)
    assert len(boundary_triangles(a.tets)) == len(closed)


@needs_gmsh
@pytest.mark.parametrize("shape", studs.SHAPES)
def test_stud_surface_volume_and_height(shape):
    from geometry.builders import stud_surface
    m = stud_surface(shape, mesh_size_m=2e-3)
    assert is_closed_manifold(m.triangles) and is_consistently_oriented(m.triangles)
    vol = enclosed_volume(m.points, m.triangles) * 1e9
    assert vol == pytest.approx(REF_MM3, rel=5e-3)
    assert m.points[:, 2].min() == pytest.approx(0.0, abs=1e-12)
    assert m.points[:, 2].max() - m.points[:, 2].min() == pytest.approx(19.05e-3, rel=1e-9)
    # wide end at the bracket: cross-section at the top at least as large as at the tip
    top = m.points[np.isclose(m.points[:, 2], 19.05e-3)]
    tip = m.points[np.isclose(m.points[:, 2], 0.0)]
    assert np.ptp(top[:, 0]) >= np.ptp(tip[:, 0]) - 1e-12


@needs_gmsh
@pytest.mark.parametrize("shape", ["round", "wedge"])
def test_bracket_tips_coplanar_centroid_on_axis(shape):
    from geometry.builders import BracketSpec, bracket_surface
    b = bracket_surface(BracketSpec(shape=shape, mesh_size_m=3e-3, include_plate=True))
    tips = []
    for k in range(3):
        s = b.select(k)
        zmin = s.points[:, 2].min()
        on_tip = np.all(np.abs(s.points[s.triangles][:, :, 2] - zmin) < 1e-12, axis=1)
        if on_tip.any():  # a tip face: its area centroid
            t = s.points[s.triangles[on_tip]]
            area = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
            tips.append([*(area[:, None] * t.mean(axis=1)[:, :2]).sum(0) / area.sum(), zmin])
        else:  # a tip edge (wedge): the midpoint of its end points
            e = s.points[np.abs(s.points[:, 2] - zmin) < 1e-12]
            tips.append([*(e[:, :2].min(0) + e[:, :2].max(0)) / 2, zmin])
    tips = np.array(tips)
    assert np.ptp(tips[:, 2]) < 1e-12
    assert np.linalg.norm(tips[:, :2].mean(axis=0)) < 1e-9
    # the +y stud, ring radius 20 mm
    assert tips[0, 1] == pytest.approx(20e-3, abs=1e-9) and abs(tips[0, 0]) < 1e-9
    plate = b.select(3)
    assert enclosed_volume(plate.points, plate.triangles) == pytest.approx(
        math.pi * 35e-3 ** 2 * 6.35e-3, rel=1e-2)


@needs_gmsh
def test_box_normals_point_inward():
    from geometry.builders import box_surface
    from geometry.mesh import triangle_normals
    b = box_surface()
    n = triangle_normals(b.points, b.triangles)
    floor = b.part == 0
    assert np.allclose(n[floor], [0, 0, 1])
    c = b.points[b.triangles].mean(axis=1)
    walls = ~floor
    assert np.all(np.einsum("ij,ij->i", n[walls][:, :2], -c[walls][:, :2]) > 0)
    assert b.points[:, 0].max() == pytest.approx(0.21230 / 2)


@needs_gmsh
def test_assembly_regions_and_surfaces():
    from geometry.builders import AssemblySpec, assembly_volume
    a = assembly_volume(AssemblySpec(shape="square", mesh_size_m=6e-3))
    v = tet_volumes(a.points, a.tets)
    assert v.min() > 0
    assert a.region_volume_m3("sole") == pytest.approx(70e-3 * 70e-3 * 4e-3, rel=1e-9)
    assert a.region_volume_m3("foot") == pytest.approx(70e-3 * 70e-3 * 20e-3, rel=1e-9)
    for k in range(3):
        assert a.region_volume_m3(f"stud_{k}") == pytest.approx(REF_MM3 * 1e-9, rel=5e-3)
    closed = np.vstack([a.surfaces["contact"], a.surfaces["foot_top"]])
    assert is_consistently_oriented(closed)
    top = a.points[np.unique(a.surfaces["foot_top"])]
    assert np.allclose(top[:, 2], 19.05e-3 + 24e-3)
    # each stud's exposed faces are part of the contact surface
    contact = {tuple(sorted(t)) for t in a.surfaces["contact"].tolist()}
    assert all(tuple(sorted(t)) in contact for t in a.surfaces["stud_0"].tolist())


@needs_gmsh
def test_cli_geometry(tmp_path):
    from studsim.cli import main
    assert main(["geometry", "--shape", "hex", "--out", str(tmp_path), "--no-assembly",
                 "--mesh-size-mm", "3"]) == 0
    import meshio
    m = meshio.read(tmp_path / "bracket_hex.stl")
    assert len(m.cells_dict["triangle"]) > 0
    assert (tmp_path / "box.msh").exists()


def test_cli_bad_input_exits_2(tmp_path, capsys):
    from studsim.cli import main
    with pytest.raises(SystemExit) as e:
        main(["geometry", "--shape", "hex", "--out", str(tmp_path), "--mesh-size-mm", "-1"])
    assert e.value.code == 2
    assert "--mesh-size-mm" in capsys.readouterr().err


@pytest.mark.parametrize("shape", ["round", "square", "hex", "wedge", "cross"])
def test_faceted_stud_surface_exact_and_minimal(shape):
    from geometry.builders import faceted_stud_surface
    m = faceted_stud_surface(shape, 32, turn_deg=17)
    assert is_closed_manifold(m.triangles) and is_consistently_oriented(m.triangles)
    # equal-area facets keep the Appendix A volume exactly
    assert enclosed_volume(m.points, m.triangles) * 1e9 == pytest.approx(3166.37, rel=1e-5)
    assert m.points[:, 2].min() == pytest.approx(0) and m.points[:, 2].max() == pytest.approx(19.05e-3)
    assert len(m.triangles) <= {"round": 128, "square": 16, "hex": 24, "wedge": 8, "cross": 64}[shape]
