"""Graded beds (``bed.fine_zone_radius_m``, ``bed.outer_coarse_graining``): the grain sizes
where the config puts them, no overlaps at the interface, the counts, the refusals, and the
summary's account."""
import json

import numpy as np
import pytest

from studsim.cli import main
from studsim.config import load_case

CASE = "cases/infill-rotation"
#: a small graded bed: r = 2 mm grains within 30 mm of the axis, 4 mm farther out, 100 mm box
GRADED = ["bed.radius_m=0.002", "bed.box_inside_m=0.1", "bed.fill_height_m=0.02", "bed.fine_zone_radius_m=0.03",
          "studs.ring_radius_m=0.015", "solver.threads=1"]


@pytest.fixture(scope="module")
def packing():
    from dem.packing import cut_pack_grains
    from studsim.specs import grains, material, zones
    cfg, _ = load_case(CASE, GRADED)
    L, H = 0.1, 0.02
    pts, radii, frac = cut_pack_grains((-L / 2, -L / 2, 0), (L / 2, L / 2, H), grains(cfg), 0.54, 1,
                                       material(cfg, "infill"), zones=zones(cfg))
    return pts, radii, frac


def test_the_sizes_lie_where_the_config_puts_them(packing):
    pts, radii, _ = packing
    rho = np.hypot(pts[:, 0], pts[:, 1])
    assert set(np.unique(radii).tolist()) == {0.002, 0.004}  # the bed's grains and x 2, nothing else
    fine = radii == 0.002
    # the last relaxation (not followed by a move back) leaves the interface sharp to about an outer radius
    assert not np.any(~fine & (rho < 0.03 - 0.004))
    assert not np.any(fine & (rho > 0.03 + 0.008))
    assert np.any(fine & (rho > 0.03)) and np.any(~fine & (rho < 0.0305))  # the zones meet, no gap between them
    # each zone at about the packing's fraction of its own grains
    inner_vol = float(np.sum(4 / 3 * np.pi * radii[fine & (rho < 0.028)] ** 3))
    assert 0.40 < inner_vol / (np.pi * 0.028 ** 2 * 0.02) < 0.62  # (a cut leaves a shell a radius deep emptier)


def test_no_overlaps_at_the_interface(packing):
    from scipy.spatial import cKDTree
    pts, radii, _ = packing
    pairs = cKDTree(pts).query_pairs(2 * 0.004, output_type="ndarray")
    d = np.linalg.norm(pts[pairs[:, 0]] - pts[pairs[:, 1]], axis=1)
    gap = d - radii[pairs[:, 0]] - radii[pairs[:, 1]]
    small = np.minimum(radii[pairs[:, 0]], radii[pairs[:, 1]])
    mixed = radii[pairs[:, 0]] != radii[pairs[:, 1]]
    assert mixed.sum() > 50  # the zones touch: fine grains against coarse ones
    # a frictionless grown packing overlaps by ~1e-3 of a radius; a bad join (a grain placed into another) by most of it
    assert (-gap / small).max() < 0.02
    assert (-gap[mixed] / small[mixed]).max() < 0.02


def test_a_graded_run_says_what_its_zones_hold(tmp_path):
    from .test_cases import smoke_args
    out = tmp_path / "r"
    assert main(["run", CASE, "--out", str(out), "--quiet", *smoke_args(GRADED + ["record.field_interval_s=0"])]) == 0
    s = json.loads((out / "summary.json").read_text())
    z = s["grains"]["zones"]
    assert z["fine_zone_radius_m"] == 0.03 and z["outer"]["radius_max_m"] == 0.004
    assert z["spheres_within_zone"] > z["spheres_outside_zone"] > 0
    assert s["grains"]["radius_min_in_bed_m"] == 0.002 and s["grains"]["radius_max_in_bed_m"] == 0.004
    # the time step follows the fine grains (r = 2 mm), as an all-fine bed's
    cfg, _ = load_case(CASE, smoke_args(GRADED)[1::2])
    from studsim.preflight import check
    assert s["steps"] > 0 and check(cfg, "x")["dt_s"] == pytest.approx(
        check(load_case(CASE, smoke_args(GRADED + ["bed.fine_zone_radius_m=0"])[1::2])[0], "x")["dt_s"])


@pytest.mark.parametrize("extra, says", [
    (["bed.fine_zone_radius_m=0.02"], "the studs reach"),  # ring 15 mm + a round stud's 9.6 mm
    (["bed.fine_zone_radius_m=0.04"], "less than two outer grains"),
    (["bed.fine_zone_radius_m=0.03", "bed.outer_coarse_graining=1.0"], "must be coarser"),
    # a push's zone follows the studs' axis: 30 mm + 10 mm of travel leaves 10 mm, not two 4 mm grains, to the wall
    (["bed.fine_zone_radius_m=0.03", "protocol.kind=\"push\"", "protocol.push_travel_m=0.01"], "push's travel of 10"),
])
def test_a_bad_zone_is_refused_before_any_work(tmp_path, capsys, extra, says):
    from .test_cases import smoke_args
    out = tmp_path / "r"
    rc = main(["run", CASE, "--out", str(out), "--quiet", *smoke_args([s for s in GRADED if "fine_zone" not in s] + extra)])
    err = capsys.readouterr().err
    assert rc == 2 and says in err and "fine_zone_radius_m" in err or "outer_coarse_graining" in err
    assert len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_surface_profile_reads_a_layer_of_spheres_and_a_step_in_it():
    """A square layer of touching spheres (r = 1 mm) with centres at 20 mm: a vertical line that
    meets a sphere meets it at the centre height plus sqrt(r^2 - d^2), 2 r / 3 on average over
    the disc; the inner 12 mm raised by 1.5 mm reads 1.5 mm higher there, the rest not."""
    from studsim.scene_build import surface_profile
    r, L = 1e-3, 0.06
    g = np.arange(-L / 2 + r, L / 2, 2 * r)
    X, Y = np.meshgrid(g, g, indexing="ij")
    pos = np.c_[X.ravel(), Y.ravel(), np.full(X.size, 0.020)]
    rad = np.full(len(pos), r)
    # a grid finer than the default's: the lattice's regular centres would alias with it
    flat = surface_profile(pos, rad, L, spacing_m=1.7e-4)
    assert np.allclose(flat["mean_height_m"], 0.020 + 2 * r / 3, atol=0.02 * r)
    inner = np.hypot(pos[:, 0], pos[:, 1]) < 0.012
    pos[inner, 2] += 1.5e-3
    step = surface_profile(pos, rad, L, spacing_m=1.7e-4)
    e = np.array(step["annulus_edges_m"])
    h = np.array(step["mean_height_m"])
    assert np.allclose(h[e[1:] <= 0.010], 0.0215 + 2 * r / 3, atol=0.02 * r)
    assert np.allclose(h[e[:-1] >= 0.015], 0.020 + 2 * r / 3, atol=0.02 * r)


def test_a_push_beds_fine_zone_follows_the_push():
    """A push's graded bed: the fine grains lie within the zone's radius of the studs' axis
    over its travel (a stadium along the push, here +y for the three-stud direction), the
    coarse ones outside it, the fine grains' count scales with the stadium's area (not a
    disk's), and the bed's cache key follows the push's path (a protocol key that shapes it)."""
    from dem.packing import cut_pack_grains, path_distance
    from studsim import bed_cache
    from studsim.preflight import expected_spheres
    from studsim.specs import grains, material, zones
    push = ["protocol.kind=\"push\"", "protocol.push_direction=\"three-stud\"", "protocol.push_travel_m=0.012"]
    sets = [s for s in GRADED if "fine_zone" not in s] + ["bed.fine_zone_radius_m=0.026", *push]
    cfg, _ = load_case(CASE, sets)
    zn = zones(cfg)
    assert zn.travel_xy_m == (0.0, 0.012) and zn.area_m2() == pytest.approx(np.pi * 0.026 ** 2 + 2 * 0.026 * 0.012)
    L, H = 0.1, 0.02
    pts, radii, _ = cut_pack_grains((-L / 2, -L / 2, 0), (L / 2, L / 2, H), grains(cfg), 0.54, 1,
                                    material(cfg, "infill"), zones=zn)
    d = path_distance(pts[:, 0], pts[:, 1], zn.travel_xy_m)[0]
    fine = radii == 0.002
    assert not np.any(~fine & (d < 0.026 - 0.004)) and not np.any(fine & (d > 0.026 + 0.008))
    # the stadium's far end holds fine grains a disk about the axis would not
    assert np.any(fine & (pts[:, 1] > 0.026 + 0.004)) and not np.any(fine & (pts[:, 1] < -0.026 - 0.008))
    disk = load_case(CASE, [s for s in sets if "push" not in s])[0]
    n_fine, n_disk = fine.sum(), expected_spheres(disk)
    ratio = zn.area_m2() / (np.pi * 0.026 ** 2)
    assert expected_spheres(cfg) > n_disk
    # the fine grains in the kept bed per unit of zone area, as the disk's prediction gives them
    per_area = 0.54 * (H - 2 * 0.002) / (4 / 3 * np.pi * 0.002 ** 3)
    assert n_fine == pytest.approx(per_area * zn.area_m2(), rel=0.12)
    assert n_fine > 1.15 * per_area * zn.area_m2() / ratio  # more than a disk about the axis holds
    keys = {bed_cache.key(load_case(CASE, s)[0]) for s in
            (sets, [*sets, "protocol.push_direction=\"two-stud\""], [*sets, "protocol.push_travel_m=0.01"],
             [s for s in sets if "push" not in s])}
    assert len(keys) == 4
    # a bed of one grain set does not depend on the push
    plain = [s for s in sets if "fine_zone" not in s]
    assert bed_cache.key(load_case(CASE, plain)[0]) == bed_cache.key(
        load_case(CASE, [*plain, "protocol.push_direction=\"two-stud\""])[0])


def test_a_graded_push_runs_and_says_where_its_zone_lies(tmp_path):
    from .test_cases import smoke_args
    out = tmp_path / "r"
    sets = [s for s in GRADED if "fine_zone" not in s] + [
        "bed.fine_zone_radius_m=0.026", "protocol.kind=\"push\"", "protocol.push_direction=\"two-stud\"",
        "record.field_interval_s=0"]
    assert main(["run", CASE, "--out", str(out), "--quiet", *smoke_args(sets), "--set",
                 "protocol.push_travel_m=0.008"]) == 0
    s = json.loads((out / "summary.json").read_text())
    z = s["grains"]["zones"]
    assert z["fine_zone_travel_xy_m"] == [0.008, 0.0] and s["maximum_force_N"] > 0
    assert z["fine_zone_area_m2"] == pytest.approx(np.pi * 0.026 ** 2 + 2 * 0.026 * 0.008)
    assert z["spheres_within_zone"] > z["spheres_outside_zone"] > 0


def test_a_bed_struck_by_its_surface_has_that_surface_in_each_zone(packing):
    """``bed.level_by = "surface"`` (dem.packing.strike_off_surface): each zone of the graded
    packing struck at its own height leaves its real surface at the level, to within the step
    one grain makes; the probe's one strike height (dem.packing.strike_off) leaves both below it
    (the probe reads the highest grain top per cell of the largest grain's diameter)."""
    from dem.packing import first_hit, strike_off, strike_off_surface
    from studsim.config import load_case as load
    from studsim.scene_build import strike_off_by_surface
    pts, radii, _ = packing
    L, level = 0.1, 0.012
    cfg, _ = load(CASE, GRADED + ["bed.level_top_m=0.012", "bed.level_by=\"surface\""])
    cut = strike_off_by_surface(pts, radii, cfg)
    g = np.arange(-L / 2 + 0.004, L / 2 - 0.004, 0.001)
    X, Y = np.meshgrid(g, g, indexing="ij")
    grid = np.c_[X.ravel(), Y.ravel()]
    rho = np.hypot(grid[:, 0], grid[:, 1])
    fine_pts, coarse_pts = grid[rho < 0.03 - 0.004], grid[rho > 0.03 + 0.004]

    def surfaces(keep):
        h = first_hit(pts[keep], radii[keep], grid)
        return np.nanmean(h[rho < 0.026]), np.nanmean(h[rho > 0.034])

    fine_s, coarse_s = surfaces(~cut)
    # below the level by less than one grain's step (the largest grain: 4 mm across), each zone
    assert level - 1e-3 < fine_s <= level + 2e-4 and level - 1e-3 < coarse_s <= level + 2e-4
    assert abs(fine_s - coarse_s) < 6e-4
    probe_fine, probe_coarse = surfaces(~strike_off(pts, radii, (-L / 2, -L / 2), (L / 2, L / 2), level))
    # the probe reads the highest grain top per 8 mm cell: its strike leaves the real surface a grain radius or more low
    assert probe_fine < level - 1e-3 and probe_coarse < level - 1e-3
    zone_of = (np.hypot(pts[:, 0], pts[:, 1]) >= 0.03).astype(int)
    with pytest.raises(ValueError, match="below the level"):
        strike_off_surface(pts, radii, zone_of, [fine_pts, coarse_pts], 0.05)


def test_a_run_levelled_by_the_surface_has_one_surface_across_its_zones(tmp_path):
    """The same small graded bed run with ``bed.level_by`` "probe" and "surface" (level 10 mm, settled
    fully before and after the strike):
    struck by the probe, its outer zone's settled surface lies below its fine zone's; struck by
    the surface, the two zones' settled surfaces (the summary's ``bed_surface_profile``, after
    the settling that follows the strike) are within a quarter of a fine grain's radius of each
    other and of the level, and the beds differ (the level_by key is part of the bed's cache key)."""
    from .test_cases import smoke_args
    prof = {}
    for how in ("probe", "surface"):
        out = tmp_path / how
        sets = GRADED + ["record.field_interval_s=0", "bed.level_top_m=0.010", f"bed.level_by=\"{how}\"",
                         "solver.settle_steps_min=3000", "solver.settle_steps_max=6000"]
        assert main(["run", CASE, "--out", str(out), "--quiet", *smoke_args(sets)]) == 0
        s = json.loads((out / "summary.json").read_text())
        p = s["bed_surface_profile"]
        inner = [a["mean_height_m"] for a in p if a["r_to_m"] <= 0.025]
        outer = [a["mean_height_m"] for a in p if a["r_from_m"] >= 0.035]
        prof[how] = (float(np.mean(inner)), float(np.mean(outer)), s["spheres"])
    fine, coarse, n_surface = prof["surface"]
    # (measured: 10.12 and 10.05 mm struck by the surface; 8.01 and 7.48 by the probe)
    assert abs(fine - coarse) < 5e-4 and abs(fine - 0.010) < 5e-4 and abs(coarse - 0.010) < 5e-4
    assert prof["probe"][2] != n_surface
    probe_fine, probe_coarse, _ = prof["probe"]
    assert probe_fine < 0.010 - 1e-3  # the probe reads grain tops: the surface it leaves lies lower
    assert probe_coarse < probe_fine - 2.5e-4  # and lower still where the grains are coarser
