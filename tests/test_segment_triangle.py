"""Closest points of a segment and a triangle (the geometry of a capsule-wall contact):
against a dense brute-force search over the segment on random configurations, and on the
cases that decide a contact: across an edge, parallel above the face, piercing it."""
import math

import numpy as np
import pytest

from dem.contact_geometry import closest_point_triangle, closest_segment_triangle, closest_segments, \
    segment_beyond_triangle


def _brute(p, q, a, b, c, n=1001):
    best = (math.inf, None)
    for s in np.linspace(0.0, 1.0, n):
        x = p + s * (q - p)
        y = np.array(closest_point_triangle(*x, *a, *b, *c)[:3])
        d2 = float(np.sum((x - y) ** 2))
        if d2 < best[0]:
            best = (d2, s)
    return best


def test_random_configurations_match_a_dense_search():
    rng = np.random.default_rng(7)
    for _ in range(100):
        a, b, c = rng.normal(size=(3, 3))
        p, q = rng.normal(size=(2, 3)) * 1.5
        s, x, y, z, wa, wb, wc, d2 = closest_segment_triangle(*p, *q, *a, *b, *c)
        tri_pt = wa * a + wb * b + wc * c
        assert np.allclose(tri_pt, [x, y, z], atol=1e-12) and wa + wb + wc == pytest.approx(1.0)
        assert min(wa, wb, wc) >= -1e-12 and 0.0 <= s <= 1.0
        seg_pt = p + s * (q - p)
        assert float(np.sum((seg_pt - tri_pt) ** 2)) == pytest.approx(d2, abs=1e-12)
        ref, _ = _brute(p, q, a, b, c)
        # the dense search is an upper bound within its sampling error of the minimum
        assert d2 <= ref + 1e-12 and math.sqrt(ref) - math.sqrt(d2) < 1e-2


def test_a_segment_across_an_edge_between_its_nodes():
    """A fibre segment lying across a stud's edge: the contact is at the crossing, between the
    nodes (a node sphere would miss it while both nodes are clear of the wall)."""
    a, b, c = np.array([0.0, -1, 0]), np.array([0.0, 1, 0]), np.array([-1.0, 0, 0])  # the edge a b on x = 0
    p, q = np.array([0.3, 0.2, 0.1]), np.array([-0.3, 0.2, 0.1])  # over the edge, then 0.1 above the face
    s, x, y, z, wa, wb, wc, d2 = closest_segment_triangle(*p, *q, *a, *b, *c)
    assert d2 == pytest.approx(0.01) and z == pytest.approx(0.0) and 0.5 <= s <= 1.0
    p, q = np.array([0.2, 0.3, -0.2]), np.array([-0.2, 0.3, 0.2])  # pierces the plane at x = 0, on the edge
    s, x, y, z, wa, wb, wc, d2 = closest_segment_triangle(*p, *q, *a, *b, *c)
    assert d2 == pytest.approx(0.0, abs=1e-24) and s == pytest.approx(0.5) and x == pytest.approx(0.0)
    # a wedge's edge under a segment whose nodes are 1 mm off it: the capsule feels the edge
    a, b, c = np.array([0.0, -5e-3, 0]), np.array([0.0, 5e-3, 0]), np.array([-3e-3, 0, -3e-3])
    p, q = np.array([1.1e-3, 0.0, 0.5e-3]), np.array([-1.1e-3, 0.0, 0.5e-3])
    s, x, y, z, wa, wb, wc, d2 = closest_segment_triangle(*p, *q, *a, *b, *c)
    assert math.sqrt(d2) == pytest.approx(0.5e-3) and s == pytest.approx(0.5) and wc == pytest.approx(0.0)
    end = closest_point_triangle(*p, *a, *b, *c)[:3]
    assert math.dist(p, end) > 1.1e-3  # the nodes alone are twice as far


def test_parallel_segment_above_a_face_and_segments():
    a, b, c = np.array([0.0, 0, 0]), np.array([1.0, 0, 0]), np.array([0.0, 1, 0])
    p, q = np.array([0.1, 0.1, 0.2]), np.array([0.4, 0.1, 0.2])
    s, x, y, z, *_, d2 = closest_segment_triangle(*p, *q, *a, *b, *c)
    assert d2 == pytest.approx(0.04) and z == 0.0
    s, t, d2 = closest_segments(0, 0, 0, 1, 0, 0, 0.5, -1, 1, 0.5, 1, 1)  # skew: x and y axes 1 apart
    assert (s, t, d2) == pytest.approx((0.5, 0.5, 1.0))
    s, t, d2 = closest_segments(0, 0, 0, 1, 0, 0, 2, 0, 1, 3, 0, 1)  # parallel, apart along x
    assert d2 == pytest.approx(2.0) and s == 1.0 and t == 0.0


def test_the_range_test_never_rejects_a_triangle_within_range():
    """``segment_beyond_triangle`` lets the fibre-wall contacts skip candidates: over random
    segments, points (p = q) and triangles, every rejected triangle is farther than r (the
    exact distance), and the test rejects most of the far ones, which is what it is for."""
    rng = np.random.default_rng(11)
    far = rejected = 0
    for i in range(4000):
        a, b, c = rng.normal(size=(3, 3))
        p = rng.normal(size=3) * 2.0
        q = p if i % 2 else p + rng.normal(size=3) * 0.5
        r = float(rng.uniform(0.05, 1.0))
        d2 = closest_segment_triangle(*p, *q, *a, *b, *c)[-1]
        beyond = segment_beyond_triangle(*p, *q, *a, *b, *c, r)
        if beyond:
            assert d2 > r * r
        if d2 > 4 * r * r:
            far += 1
            rejected += beyond
    assert far > 1000 and rejected > 0.5 * far
    # at the edge of the range: a point r above the face's centroid is kept, one just beyond it is not
    a, b, c = np.array([0.0, 0, 0]), np.array([1.0, 0, 0]), np.array([0.0, 1, 0])
    m = (a + b + c) / 3
    assert not segment_beyond_triangle(*(m + [0, 0, 0.3]), *(m + [0, 0, 0.3]), *a, *b, *c, 0.3)
    assert segment_beyond_triangle(*(m + [0, 0, 0.3 + 1e-6]), *(m + [0, 0, 0.31]), *a, *b, *c, 0.3)
    # a degenerate triangle (a point) is never rejected by its plane
    assert not segment_beyond_triangle(0.0, 0.0, 0.1, 0.0, 0.0, 0.2, *a, *a, *a, 0.3)
