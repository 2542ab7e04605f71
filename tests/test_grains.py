"""Graded beds: the sieve curve's classes and sampling (the mass fractions of a drawn bed
match the table within sampling error), coarse graining, a polydisperse packing, and the
time step set by the smallest grain."""
import math

import numpy as np
import pytest

import studsim
from dem.grains import TABLE_3_1, TABLE_3_1_RETAINED_G, GrainSizes, sieve_curve
from dem.materials import FrictMat, rayleigh_time_step
from studsim.errors import UserError

from .test_cases import CASES, SMOKE

RUBBER = FrictMat(3e6, 0.48, 9615.2, 38.0)


def test_table_3_1_classes_are_the_thesis_sieves():
    lo = [round(a * 1e3, 3) for a, _, _ in TABLE_3_1.classes]
    hi = [round(b * 1e3, 3) for _, b, _ in TABLE_3_1.classes]
    assert lo == [1.68, 1.41, 1.19, 1.0, 0.85, 0.425, 0.25] and hi == [2.0, 1.68, 1.41, 1.19, 1.0, 0.85, 0.425]
    f = np.array([c[2] for c in TABLE_3_1.classes])
    assert f == pytest.approx(np.array(TABLE_3_1_RETAINED_G[1:]) / 499.5)
    # Table 3.1's passing column: 53.1 % passes 1.00 mm, so the mass median lies just below it
    assert 0.85e-3 < TABLE_3_1.d50_m < 1.0e-3
    assert TABLE_3_1.r_min == pytest.approx(0.125e-3) and TABLE_3_1.r_max == pytest.approx(1.0e-3)


def test_drawn_bed_mass_fractions_match_the_table_within_sampling_error():
    n = 40000
    r = TABLE_3_1.sample_radii(n, seed=7)
    d = 2 * r
    v = d ** 3
    want = np.array([c[2] for c in TABLE_3_1.classes])
    got = TABLE_3_1.mass_fractions(r)
    # the standard error of a ratio estimator sum(v 1_k) / sum(v) (delta method)
    for k, (a, b, f) in enumerate(TABLE_3_1.classes):
        z = v * (((d >= a) & (d <= b)) - got[k])
        se = z.std(ddof=1) / math.sqrt(n) / v.mean()
        assert abs(got[k] - want[k]) <= 4 * se + 1e-12, (k, got[k], want[k], se)
    assert np.all(np.diff(r) <= 0)  # largest first: RSA places the big grains while there is room
    assert d.min() >= 0.25e-3 - 1e-15 and d.max() <= 2.0e-3 + 1e-15


def test_mean_volume_by_number_matches_the_drawn_grains():
    r = TABLE_3_1.sample_radii(200000, seed=3)
    v = 4 / 3 * math.pi * r ** 3
    assert TABLE_3_1.mean_volume_m3() == pytest.approx(v.mean(), rel=4 * v.std() / v.mean() / math.sqrt(len(v)))


def test_coarse_graining_scales_every_size_and_keeps_the_fractions():
    k = 3.0
    g = sieve_curve([2.0, 1.68, 1.41, 1.19, 1.0, 0.85, 0.425, 0.25], TABLE_3_1_RETAINED_G, scale=k)
    assert g.d50_m == pytest.approx(k * TABLE_3_1.d50_m) and g.r_min == pytest.approx(k * TABLE_3_1.r_min)
    assert g.mean_volume_m3() == pytest.approx(k ** 3 * TABLE_3_1.mean_volume_m3())
    assert [c[2] for c in g.classes] == [c[2] for c in TABLE_3_1.classes]
    assert np.allclose(g.sample_radii(100, 1), k * TABLE_3_1.sample_radii(100, 1))


@pytest.mark.parametrize("openings, retained, match", [
    ([2.0, 1.0], [1.0, 1.0], "retains"),
    ([1.0, 2.0], [0.0, 1.0], "decrease"),
    ([2.0, 1.0], [0.0, 0.0], "retained"),
    ([2.0, 1.0, 0.5], [0.0, 1.0], "openings but"),
])
def test_bad_sieve_tables_are_refused(openings, retained, match):
    with pytest.raises(ValueError, match=match):
        sieve_curve(openings, retained)


def test_bad_sieve_keys_name_the_keys(tmp_path):
    with pytest.raises(UserError, match="bed.sieve_openings_mm"):
        studsim.run(CASES / "infill-rotation", [*SMOKE, 'bed.size_distribution="sieve"',
                                                 "bed.sieve_openings_mm=[1.0, 2.0]", "bed.sieve_retained=[0, 1]"],
                    tmp_path / "x", progress=False)
    with pytest.raises(UserError, match="bed.sieve_retained"):
        studsim.run(CASES / "infill-rotation", [*SMOKE, 'bed.sieve_retained=["a"]'], tmp_path / "y", progress=False)
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_polydisperse_packing_has_its_grains_and_no_deep_overlaps():
    from scipy.spatial import cKDTree

    from dem.packing import cut_pack_grains
    g = sieve_curve([8.0, 6.0, 4.0], [0.0, 1.0, 1.0])  # 4-6 and 6-8 mm, half the mass each
    lo, hi = np.array([-0.02, -0.02, 0.0]), np.array([0.02, 0.02, 0.02])
    p, r, frac = cut_pack_grains(lo, hi, g, 0.5, seed=4, material=RUBBER)
    assert len(p) > 20 and 0.25 < frac < 0.6
    assert np.all(p - r[:, None] >= lo - 1e-12) and np.all(p + r[:, None] <= hi + 1e-12)
    assert r.min() >= 2e-3 - 1e-12 and r.max() <= 4e-3 + 1e-12 and r.max() / r.min() > 1.3
    i, j = cKDTree(p).query_pairs(8e-3, output_type="ndarray").T
    overlap = (r[i] + r[j] - np.linalg.norm(p[i] - p[j], axis=1)) / np.minimum(r[i], r[j])
    assert overlap.max() < 0.05


def test_graded_bed_time_step_comes_from_its_smallest_grain(tmp_path):
    sets = [*SMOKE, "bed.size_distribution=\"sieve\"", "bed.sieve_openings_mm=[8.0, 6.0, 3.0]",
            "bed.sieve_retained=[0, 1, 1]", "record.field_interval_s=0", "solver.threads=1",
            "protocol.rotation_deg=1"]
    s = studsim.run(CASES / "infill-rotation", sets, tmp_path / "g", progress=False).summary
    g = s["grains"]
    rmin = g["radius_min_in_bed_m"]
    assert 1.5e-3 <= rmin < 2.0e-3 and g["radius_max_in_bed_m"] <= 4e-3 and g["distribution"] == "sieve"
    dt = 0.2 * rayleigh_time_step(np.array([rmin]), np.array([9615.2]), np.array([3e6]), np.array([0.48]))
    ph = {p["name"]: p for p in s["phases"]}
    assert ph["rotate"]["dt_s"] == pytest.approx(float(dt), rel=1e-12)
    assert f"r = {rmin * 1e3:.4g} mm" in ph["rotate"]["dt_limited_by"]
    assert s["motion"]["phases"]["rotate"]["grain_diameter_m"] == pytest.approx(GrainSizes(
        classes=tuple((a * 1e-3, b * 1e-3, 0.5) for a, b in ((6.0, 8.0), (3.0, 6.0))), name="sieve").d50_m)
