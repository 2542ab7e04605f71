"""DEM engine: determinism, neighbour lists, packing, wall kinematics."""
import math

import numba
import numpy as np
import pytest

from dem.materials import RUBBER, STEEL, FrictMat
from dem.packing import bed_top, cut_pack, grow_pack, load_packing, random_positions, save_packing, spatial_order
from dem.scene import Scene
from tests.dem_scenes import plane_mesh


def _pile(threads, seed=0):
    numba.set_num_threads(threads)
    rng = np.random.default_rng(seed)
    s = Scene(damping=0.2)
    m = s.add_material(FrictMat(1e6, 0.4, 2000, 30))
    s.add_wall(plane_mesh(3, 3, 0.06, 0.06), m)
    pts = random_positions((-0.025, -0.025, 0.0), (0.025, 0.025, 0.06), 4e-3, 60, seed)
    s.add_spheres(pts, rng.uniform(3.5e-3, 4.5e-3, 60), m)
    s.set_time_step(0.2 * s.rayleigh_time_step())
    rec = s.run(1500)
    return s, rec


def test_parallel_equals_serial_bitwise():
    n0 = numba.get_num_threads()
    try:
        s1, r1 = _pile(1)
        s2, r2 = _pile(max(2, n0))
    finally:
        numba.set_num_threads(n0)
    assert r1.contacts[:, 0].max() > 0
    assert np.array_equal(s1.pos, s2.pos)
    assert np.array_equal(s1.angvel, s2.angvel)
    assert np.array_equal(r1.wall_force_N, r2.wall_force_N)


def _layer(threads):
    """A layer of 4,900 spheres settling on a triangulated floor: over 4,096 sphere-wall slots,
    where the wall totals are summed in fixed chunks."""
    numba.set_num_threads(threads)
    s = Scene(damping=0.2)
    m = s.add_material(FrictMat(1e6, 0.4, 2000, 30))
    s.add_wall(plane_mesh(20, 20, 0.3, 0.3), m)
    g = (np.arange(70) - 34.5) * 4.2e-3
    X, Y = np.meshgrid(g, g, indexing="ij")
    pts = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, 2e-3 - 3e-7)])  # near the static overlap
    s.add_spheres(pts, 2e-3, m)
    s.set_time_step(0.2 * s.rayleigh_time_step())
    return s


def test_chunked_wall_totals_match_the_serial_sum_and_any_thread_count():
    """Above 4,096 slots the wall force is summed in 64 fixed chunks: the same bits on 1 and
    2 threads, and to round-off the serial sum (taken when vertex forces are accumulated)."""
    n0 = numba.get_num_threads()
    try:
        a, b, c = _layer(1), _layer(max(2, n0)), _layer(1)
        ra, rb = a.run(300), b.run(300)
        rc = c.run(300, accumulate_vertex_forces=True)
    finally:
        numba.set_num_threads(n0)
    assert len(a.contact_lists()["wall_slots"]["tri"]) > 4096 and ra.contacts[-1, 1] == 4900
    assert np.array_equal(ra.wall_force_N, rb.wall_force_N) and np.array_equal(ra.wall_torque_Nm, rb.wall_torque_Nm)
    assert np.array_equal(a.pos, c.pos)  # the records do not feed back
    scale = np.abs(rc.wall_force_N).max()
    assert scale > 0
    assert np.abs(ra.wall_force_N - rc.wall_force_N).max() < 1e-12 * scale
    assert np.abs(ra.wall_torque_Nm - rc.wall_torque_Nm).max() < 1e-12 * scale * 0.3
    assert np.array_equal(ra.contacts, rc.contacts)
    # the vertex forces (serial path) sum to the wall force of each step, so to their mean
    assert np.allclose(c.vertex_force_sum.sum(0) / 300, rc.wall_force_N[:, 0].mean(0), rtol=1e-9, atol=1e-12 * scale)


def _pile_with_skin(skin_fraction):
    s = Scene(damping=0.2, skin_fraction=skin_fraction)
    m = s.add_material(FrictMat(1e6, 0.4, 2000, 30))
    s.add_wall(plane_mesh(3, 3, 0.06, 0.06), m)
    pts = random_positions((-0.025, -0.025, 0.0), (0.025, 0.025, 0.12), 4e-3, 150, 3)
    s.add_spheres(pts, np.random.default_rng(3).uniform(3.5e-3, 4.5e-3, 150), m)
    s.set_time_step(0.2 * s.rayleigh_time_step())
    return s, s.run(1500)


def test_trajectory_does_not_depend_on_the_verlet_skin():
    """The lists only say which pairs are tested: while they hold every contact (the
    rebuild criterion's job), a pair not touching adds exact zeros, so a thin skin (many
    rebuilds) and a thick one (few) give the same bits; a list that missed a contact would not."""
    a, ra = _pile_with_skin(0.05)
    b, rb = _pile_with_skin(0.8)
    assert a.n_rebuilds > 3 * b.n_rebuilds and rb.contacts[:, 0].max() >= 8
    assert np.array_equal(a.pos, b.pos) and np.array_equal(a.angvel, b.angvel)
    assert np.array_equal(ra.wall_force_N, rb.wall_force_N) and np.array_equal(ra.contacts, rb.contacts)


@pytest.mark.parametrize("n", [50, 100_000])
def test_lists_go_stale_when_the_two_largest_displacements_reach_the_skin(n):
    """Verlet criterion d_1 + d_2 < skin (and d_1 + d_wall < skin): one fast sphere alone
    does not make the lists stale; a second one that closes the sum does.  ``n`` above
    65,536 takes the chunked parallel search for d_2."""
    from dem import engine
    skin, dt = 1e-4, 1e-6
    disp2 = np.zeros(n)
    xv = np.zeros((3, 3))
    still = np.zeros((3, 3))

    def stale(vv=still, xv_now=xv):
        return engine.lists_stale(disp2.max(), disp2, xv_now, xv, vv, dt, skin)

    disp2[n // 3] = (0.7 * skin) ** 2
    assert not stale()                       # 0.7: the old criterion 2 d_1 < skin would rebuild here
    disp2[n - 1] = (0.29 * skin) ** 2
    assert not stale()
    disp2[1] = (0.31 * skin) ** 2
    assert stale()                           # 0.7 + 0.31
    disp2[1] = disp2[n - 1] = 0.0
    moved = xv.copy()
    moved[2, 0] = 0.2 * skin
    assert not stale(xv_now=moved)           # 0.7 + 0.2
    assert stale(xv_now=moved, vv=np.full((3, 3), 0.11 * skin / dt / math.sqrt(3)))  # + the coming step's travel
    disp2[n // 3] = (0.5 * skin) ** 2
    disp2[0] = (0.5 * skin) ** 2
    assert stale()                           # two spheres at half the skin each


def test_vectorised_pair_law_equals_the_pair_by_pair_law_bitwise():
    """The plain law's vectorised blocks (no dashpot, no rolling friction) and the general
    pair-by-pair law give the same rows to the bit: new, lasting, sliding and ending
    contacts of a pile mid-fall."""
    from dem import engine
    from dem.contact_physics import RESTITUTION, ROLLING
    s = Scene(damping=0.2)
    m = s.add_material(RUBBER)
    s.add_wall(plane_mesh(3, 3, 0.06, 0.06), s.add_material(STEEL))
    pts, _ = grow_pack((-0.015, -0.015, 0.0), (0.015, 0.015, 0.02), 2e-3, 0.55, 1, RUBBER)
    s.add_spheres(pts, 2e-3, m)
    s.set_time_step(0.2 * s.rayleigh_time_step())
    s.run(200)
    v = s.engine_views()
    P, mprop = v.pairs, v.mprop
    assert np.all(mprop[:, RESTITUTION] >= 1.0) and np.all(mprop[:, ROLLING] <= 0.0)
    s.vel[:] += np.random.default_rng(0).normal(0.0, 0.5, s.vel.shape)  # shear the contacts: some slide
    rows = {}
    for general in (None, True):
        c, on, mr = P.c.copy(), P.on.copy(), P.mr.copy()
        W = v.walls
        walls = engine.Walls(W.Xref, W.u, W.du, W.vwall, W.xv.copy(), W.vv.copy(), W.xv_build, W.tris, W.twall,
                             W.mat, W.R, W.t, W.p, W.v, W.w)
        pairs = engine.Pairs(P.i, P.j, mr, on, c, P.start, P.tr_start, P.tr_pair)
        n = engine.phase_pairs(s.dt, v.spheres, mprop, general, pairs, walls)
        rows[general] = (n, c, on)
    (na, ca, oa), (nb, cb, ob) = rows[None], rows[True]
    assert na == nb == int(oa.sum()) > 8 and len(P.j) > 2 * engine.LANES
    assert np.array_equal(ca, cb) and np.array_equal(oa, ob)
    fs = np.linalg.norm(ca[:, 0:3], axis=1)
    assert np.any(np.isclose(fs, np.tan(np.radians(RUBBER.friction_deg)) * ca[:, 6], rtol=1e-12) & (ca[:, 6] > 0))


def test_same_seed_same_result_and_other_seed_differs():
    a, _ = _pile(1, seed=5)
    b, _ = _pile(1, seed=5)
    c, _ = _pile(1, seed=6)
    assert np.array_equal(a.pos, b.pos)
    assert not np.allclose(a.pos, c.pos)


def test_pair_list_matches_brute_force():
    from dem import neighbors
    rng = np.random.default_rng(1)
    pos = rng.uniform(0, 0.1, (300, 3))
    rad = rng.uniform(2e-3, 5e-3, 300)
    skin = 1e-3
    lo, cell, dims = neighbors.grid_for(pos, rad, skin)
    pi, pj, start = neighbors.build_pairs(pos, rad, skin, lo, cell, dims)
    d = np.linalg.norm(pos[:, None] - pos[None], axis=2)
    i, j = np.nonzero(np.triu(d < rad[:, None] + rad[None] + skin, 1))
    assert set(zip(pi.tolist(), pj.tolist())) == set(zip(i.tolist(), j.tolist()))
    assert np.all(np.diff(pi) >= 0) and start[-1] == len(pi)


def test_pair_list_of_a_dense_polydisperse_bed_matches_brute_force_for_any_thread_count():
    """Large spheres among small ones have more neighbours than the scan's fixed-width rows hold
    (those rows are scanned again), and the half-shell scan meets each pair from one side only:
    the list must still be every pair, each row in increasing j, the same for 1 and 2 threads."""
    import numba
    from dem import neighbors
    rng = np.random.default_rng(3)
    pos = rng.uniform(0, 0.03, (2000, 3))
    rad = np.where(rng.random(2000) < 0.02, 4e-3, rng.uniform(0.5e-3, 1.5e-3, 2000))
    skin = 0.3e-3
    lo, cell, dims = neighbors.grid_for(pos, rad, skin)
    d = np.linalg.norm(pos[:, None] - pos[None], axis=2)
    i, j = np.nonzero(np.triu(d < (rad[:, None] + skin) + rad[None], 1))
    lists = []
    for threads in (1, *[min(2, numba.config.NUMBA_NUM_THREADS)] * 40):  # a race shows in one call of ten
        numba.set_num_threads(threads)
        try:
            lists.append(neighbors.build_pairs(pos, rad, skin, lo, cell, dims))
        finally:
            numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    pi, pj, start = lists[0]
    assert np.diff(start).max() > 12  # some rows overflow the scan's fixed width
    np.testing.assert_array_equal(pi, i)  # np.nonzero lists (i, j) in row-major order: rows ascending in j
    np.testing.assert_array_equal(pj, j)
    assert start[-1] == len(pi) and np.array_equal(start, np.searchsorted(pi, np.arange(len(pos) + 1)))
    for other in lists[1:]:
        for a, b in zip(lists[0], other):
            np.testing.assert_array_equal(a, b)


def test_wall_candidates_match_the_exact_distance_test():
    """The wall candidate lists pass over a triangle whose plane is out of reach before the exact
    closest-point test, and skip the spheres of cells without triangles: the lists must be those
    of the exact test alone, for a tilted, curved mesh with a degenerate (zero-area) triangle and
    spheres placed on both sides of it, some just within and just beyond reach."""
    from dem import neighbors
    from dem.contact_geometry import closest_point_triangle
    rng = np.random.default_rng(5)
    g = np.linspace(-0.02, 0.02, 7)
    X, Y = np.meshgrid(g, g, indexing="ij")
    xv = np.column_stack([X.ravel(), Y.ravel(), 0.3 * X.ravel() + 40.0 * X.ravel() * Y.ravel()])
    tris = []
    for a in range(6):
        for b in range(6):
            k = a * 7 + b
            tris += [(k, k + 7, k + 8), (k, k + 8, k + 1)]
    tris.append((0, 1, 2))  # collinear: no plane
    tris = np.array(tris, dtype=np.int64)
    n = 3000
    pos = np.column_stack([rng.uniform(-0.03, 0.03, n), rng.uniform(-0.03, 0.03, n), rng.uniform(-0.012, 0.012, n)])
    rad = rng.uniform(0.5e-3, 1.5e-3, n)
    skin = 0.3e-3
    lo, cell, dims = neighbors.grid_for(pos, rad, skin)
    start, tri = neighbors.build_wall_slots(pos, rad, skin, xv, tris, lo, cell, dims, float(rad.max()) + skin)
    expect, near = [], 0
    for i in range(n):
        row = []
        for t, (a, b, c) in enumerate(tris):
            q = np.array(closest_point_triangle(*pos[i], *xv[a], *xv[b], *xv[c])[:3])
            d2 = float(((pos[i] - q) ** 2).sum())
            rr = rad[i] + skin
            row += [t] if d2 < rr * rr else []
            near += abs(math.sqrt(d2) - rr) < 0.05 * rr
        expect.append(row)
    assert near > 50  # the reach's edge is met on both sides
    assert sum(map(len, expect)) > 200
    assert start[-1] == len(tri)
    for i in range(n):
        assert tri[start[i]:start[i + 1]].tolist() == expect[i], i


def test_kinematic_wall_rotation_is_exact():
    s = Scene()
    m = s.add_material(RUBBER)
    w = s.add_wall(plane_mesh(2, 2, 0.02, 0.02, x0=0.01, y0=-0.01), m, pivot=(0, 0, 0))
    s.add_spheres([[0.5, 0.5, 0.5]], 4e-3, m)  # far away
    s.set_time_step(5e-4)
    x0 = s.wall_vertices(w)
    omega = math.radians(1.0)  # 1 deg/s as the thesis's rotation
    s.set_wall_motion(w, (0, 0, -0.444e-3), (0, 0, omega))
    s.run(2000)
    t = 1.0
    c, sn = math.cos(omega * t), math.sin(omega * t)
    R = np.array([[c, -sn, 0], [sn, c, 0], [0, 0, 1]])
    expect = x0 @ R.T + [0, 0, -0.444e-3 * t]
    assert np.allclose(s.wall_vertices(w), expect, atol=1e-12)


def test_grow_pack_is_reproducible_and_non_overlapping():
    lo, hi = (-0.03, -0.03, 0.0), (0.03, 0.03, 0.025)
    p1, f1 = grow_pack(lo, hi, 4e-3, 0.45, seed=3, material=RUBBER, stages=6, steps_per_stage=300)
    p2, f2 = grow_pack(lo, hi, 4e-3, 0.45, seed=3, material=RUBBER, stages=6, steps_per_stage=300)
    assert np.array_equal(p1, p2) and f1 == pytest.approx(0.45, rel=0.02)
    d = np.linalg.norm(p1[:, None] - p1[None], axis=2) + np.eye(len(p1))
    assert d.min() > 2 * 4e-3 * 0.97  # overlaps below 3 % of a diameter
    assert p1[:, 2].min() > 4e-3 * 0.97 and p1[:, 2].max() < 0.025 - 4e-3 * 0.97


def test_spatial_order_puts_near_spheres_near_in_the_arrays():
    """Spheres near in space come near in the arrays (the gathers' memory locality): a packing
    numbered at random has consecutive spheres a box's width apart, the same spheres in
    Morton order a few diameters; the order is a permutation and keeps ties in order."""
    r = 2e-3
    lo, hi = (-0.03, -0.03, 0.0), (0.03, 0.03, 0.02)
    p, _ = grow_pack(lo, hi, r, 0.45, seed=4, material=RUBBER, stages=3, steps_per_stage=100)
    shuffled = p[np.random.default_rng(0).permutation(len(p))]
    step_random = np.linalg.norm(np.diff(shuffled, axis=0), axis=1)
    o = spatial_order(shuffled, 2 * r)
    assert np.array_equal(np.sort(o), np.arange(len(p)))
    assert np.median(np.linalg.norm(np.diff(shuffled[o], axis=0), axis=1)) < 3 * 2 * r < np.median(step_random)
    assert np.array_equal(spatial_order(np.zeros((5, 3)), 1.0), np.arange(5))


def test_cut_pack_has_no_wall_layer_at_its_faces():
    """randomDensePack's cut (App. H): the kept spheres lie wholly inside the region, and next to
    the floor there is no layer of spheres resting on it, as a packing grown against a wall has."""
    r = 4e-3
    lo, hi = (-0.03, -0.03, 0.0), (0.03, 0.03, 0.025)
    p, f = cut_pack(lo, hi, r, 0.54, seed=2, material=RUBBER)
    q, _ = cut_pack(lo, hi, r, 0.54, seed=2, material=RUBBER)
    assert np.array_equal(p, q) and len(p) > 40
    assert np.all(p >= np.add(lo, r) - 1e-12) and np.all(p <= np.subtract(hi, r) + 1e-12)
    d = np.linalg.norm(p[:, None] - p[None], axis=2) + np.eye(len(p))
    assert d.min() > 2 * r * 0.97
    assert f == pytest.approx(len(p) * 4 / 3 * np.pi * r**3 / (0.06 * 0.06 * 0.025))
    g, _ = grow_pack(lo, hi, r, 0.45, seed=2, material=RUBBER)
    near = lambda x: np.mean(x[:, 2] < 1.15 * r)  # noqa: E731  centres within 0.15 r of touching the floor
    assert near(g) > 0.15 and near(p) < 0.5 * near(g)


def test_packing_file_round_trip_and_errors(tmp_path):
    pos = np.array([[0.0, 0.0, 0.004], [0.01, -0.02, 0.012]])
    save_packing(tmp_path / "p.csv", pos, [0.004, 0.003])
    p, r = load_packing(tmp_path / "p.csv")
    assert np.allclose(p, pos, rtol=1e-8) and np.allclose(r, [0.004, 0.003])
    (tmp_path / "bad.csv").write_text("x_m,y_m,z_m,radius_m\n0,0,0.004,0.004\n0,0,0.01\n")
    with pytest.raises(ValueError, match="line 3: 3 values"):
        load_packing(tmp_path / "bad.csv")
    (tmp_path / "neg.csv").write_text("x_m,y_m,z_m,radius_m\n0,0,0.004,-0.004\n")
    with pytest.raises(ValueError, match="radii must be > 0"):
        load_packing(tmp_path / "neg.csv")
    # the header is required, and columns are read by name
    (tmp_path / "nohead.csv").write_text("0,0,0.004,0.004\n")
    with pytest.raises(ValueError, match="header must name"):
        load_packing(tmp_path / "nohead.csv")
    (tmp_path / "order.csv").write_text("radius_m,z_m,y_m,x_m\n0.004,0.005,0.002,0.001\n")
    p, r = load_packing(tmp_path / "order.csv")
    assert p.tolist() == [[0.001, 0.002, 0.005]] and r.tolist() == [0.004]


def test_bed_top_of_a_square_layer():
    g = (np.arange(10) - 4.5) * 8e-3
    X, Y = np.meshgrid(g, g)
    pos = np.column_stack([X.ravel(), Y.ravel(), np.full(100, 0.01)])
    assert bed_top(pos, np.full(100, 4e-3), (-0.04, -0.04), (0.04, 0.04), margin=0.0) == pytest.approx(0.014)


def test_blown_up_run_is_reported():
    s = Scene()
    m = s.add_material(STEEL)
    s.add_spheres([[0, 0, 0], [np.nan, 0, 0]], 1e-3, m)
    s.dt = 1e-6
    with pytest.raises(FloatingPointError, match="sphere 1"):
        s.run(1)


def test_volume_below_a_plane_cuts_spheres_exactly():
    from dem.packing import volume_below
    v = 4.0 / 3.0 * np.pi
    c = np.array([[0.0, 0.0, 1.0]])
    assert volume_below(c, 1.0, 1.0) == pytest.approx(v / 2)  # a hemisphere
    assert volume_below(c, 1.0, 3.0) == pytest.approx(v)
    assert volume_below(c, 1.0, 0.5) == pytest.approx(np.pi * 0.25 * 2.5 / 3)  # a cap of height 0.5
    assert volume_below(c, 1.0, 0.0) == 0.0


def test_thread_governor_runs_one_thread_while_that_is_faster():
    """The governor's policy on given chunk timings (no clock): two threads at 1000 steps/s,
    then the machine gets busy (two threads at 50, one thread at 400): it probes one thread at
    once and keeps it, probing two threads ever more rarely while they lose; when two threads
    run at 1000 again, a periodic probe moves it back."""
    from dem.jit import ThreadGovernor
    n0 = numba.get_num_threads()
    try:
        g = ThreadGovernor(2, probe_every=5)
        idle = {2: 1000.0, 1: 600.0}
        busy = {2: 50.0, 1: 400.0}
        used, told = [], []
        for i in range(70):
            n = g.choose()
            used.append(n)
            rate = (idle if i < 10 or i >= 35 else busy)[n]
            sw = g.record(n, 2000, 2000 / rate)
            if sw is not None:
                told.append(sw)
        assert used[:3] == [2, 1, 2]                 # the first probe loses: stay on two
        assert used[10] == 2 and used[11] == 1       # busy: the slow-down triggers a probe at once
        assert used[11:35].count(1) >= 21            # one thread kept; two probed 3 times at most
        assert used[-10:].count(2) >= 9              # idle again: back to two
        assert g.describe()["switches"] == 2 and numba.get_num_threads() == used[-1]
        assert told == g.switches and [(a, b) for _, a, b, _, _ in told] == [(2, 1), (1, 2)]
        one = ThreadGovernor(1)
        assert [one.choose() for _ in range(3)] == [1, 1, 1]
    finally:
        numba.set_num_threads(n0)


def test_the_governor_probes_back_within_minutes_when_chunks_are_long():
    """A large bed's chunk lasts a minute: after a passing load moved the run to one thread, the
    probe of two threads comes after ``probe_every_s`` of measured chunks, not 50 chunks (an
    hour); a losing probe doubles that interval, up to 8x."""
    from dem.jit import ThreadGovernor
    n0 = numba.get_num_threads()
    try:
        g = ThreadGovernor(2, probe_every=50, probe_every_s=300.0)
        used = []
        for i in range(40):
            n = g.choose()
            used.append(n)
            rate = {2: 5.0, 1: 30.0}[n] if 2 <= i < 6 else {2: 45.0, 1: 27.0}[n]  # busy for a few chunks
            g.record(n, 2000, 2000 / rate)
        first_back = next(i for i in range(6, 40) if used[i] == 2)
        assert used[1] == 1 and 1 in used[2:6]            # the first probe; the load moves it to one thread
        assert first_back <= 6 + 300 / (2000 / 27) + 1   # back within about 300 s of one-thread chunks
        assert used[-10:].count(2) == 10 and g.describe()["switches"] >= 2
    finally:
        numba.set_num_threads(n0)


def test_a_governed_bed_is_the_same_bed():
    """The bed's growth and settling run chunk by chunk on the thread count a governor picks;
    the kernels give the same bits on any count, so the governed bed is the ungoverned one."""
    from dem.jit import ThreadGovernor
    from dem.packing import GrainSizes, grow_pack_grains, settle
    from dem.scene import Scene
    mat = FrictMat(3e6, 0.48, 1522.0, 38.0)
    n0 = numba.get_num_threads()
    try:
        beds = []
        for gov in (None, ThreadGovernor(numba.config.NUMBA_NUM_THREADS, probe_every=2, min_chunk_s=0.0)):
            numba.set_num_threads(n0)
            pts, radii, _ = grow_pack_grains((0, 0, 0), (0.02, 0.02, 0.012), GrainSizes(radius_m=1.5e-3), 0.5, 3, mat,
                                             stages=3, steps_per_stage=60, governor=gov)
            sc = Scene()
            m = sc.add_material(mat)
            sc.add_spheres(pts, radii, m)
            sc.set_time_step(0.2 * sc.rayleigh_time_step())
            steps = settle(sc, 0.0, 600, chunk=100, governor=gov)
            beds.append((sc.pos.copy(), steps, gov))
        (a, na, _), (b, nb, gov) = beds
        assert na == nb == 600 and np.array_equal(a, b)
        assert sum(gov.chunks.values()) == 4 + 6           # every growth stage and settling chunk
        if numba.config.NUMBA_NUM_THREADS > 1:
            assert set(gov.chunks) == {1, 2}               # both settings ran (the probes)
    finally:
        numba.set_num_threads(n0)


def test_removing_spheres_keeps_the_others_contact_history():
    # two heaps on a floor, settled with rolling friction (shear and rolling history): removing one
    # heap leaves the other moving as if nothing had happened, its history carried, renumbered
    def heap(x0, seed):
        return random_positions((x0 - 0.012, -0.012, 0.002), (x0 + 0.012, 0.012, 0.03), 0.002, 40, seed)

    def scene(pos=None, steps=4000):
        sc = Scene(damping=0.2)
        m = sc.add_material(FrictMat(3e6, 0.48, 2000.0, 38.0, rolling_friction=0.2))
        sc.add_wall(plane_mesh(2, 2, 0.2, 0.2), m, name="floor")
        if pos is None:
            pa, pb = heap(-0.05, 1), heap(0.05, 2)
            pos = np.empty((80, 3))
            pos[0::2], pos[1::2] = pa, pb  # interleaved: the renumbering matters
        sc.add_spheres(pos, 0.002, m)
        sc.set_time_step(0.2 * sc.rayleigh_time_step())
        sc.run(steps)
        return sc

    a, b = scene(), scene()
    assert np.array_equal(a.pos, b.pos)
    gone = np.arange(80) % 2 == 1
    b.remove_spheres(gone)
    a.run(300)
    b.run(300)
    assert b.n_spheres == 40
    np.testing.assert_allclose(b.pos, a.pos[~gone], rtol=0, atol=1e-12)
    np.testing.assert_allclose(b.angvel, a.angvel[~gone], rtol=0, atol=1e-9)
    # the same heap at rest but without its contacts' history (a new scene) moves: the test can tell
    c = scene()
    c.remove_spheres(gone)
    fresh = scene(c.pos.copy(), 0)
    fresh.vel[:], fresh.angvel[:] = c.vel, c.angvel
    fresh.run(300)
    assert np.abs(fresh.pos - a.pos[~gone]).max() > 1e-9


@pytest.mark.parametrize("fibres", [False, True])
def test_the_compile_ahead_helper_compiles_the_signatures_a_run_calls(fibres):
    """The helper (dem.precompile) compiles its kernels for a tiny scene's argument types; a
    first run gains only if those are the types advance calls the kernels with on any scene
    of that kind, so the tiny scene, run a step, must have compiled exactly those."""
    from dem import engine, precompile, precompile_helper
    sc = precompile_helper.tiny_scene(fibres)
    sigs = sc.phase_signatures()
    sc.run(2)
    ahead, own = precompile.SPLIT[fibres]
    assert set(ahead) | set(own) <= set(sigs)
    unseen = [name for name in (*ahead, *own) if sigs[name] not in getattr(engine, name).signatures]
    if unseen and sum(engine.advance.stats.cache_hits.values()):
        # advance came whole from the Numba cache, so the kernels it calls were not typed in this
        # process and the types it passes them cannot be seen here (a cold cache, as CI's, shows them)
        pytest.skip(f"dem.engine.advance was loaded from the Numba cache ({', '.join(unseen)} not typed here): "
                    "the check needs a cold cache")
    for name in (*ahead, *own):
        assert sigs[name] in getattr(engine, name).signatures, name
    # a real scene of the other size compiles no other signature
    if not fibres:
        big = Scene()
        grain = big.add_material(RUBBER)
        steel = big.add_material(STEEL)
        big.add_spheres(random_positions((-0.02, -0.02, 0.005), (0.02, 0.02, 0.04), 0.004, 40, seed=1),
                        np.full(40, 0.004), grain)
        big.add_wall(plane_mesh(), steel, name="floor")
        big.set_time_step(1e-5)
        assert big.phase_signatures()["phase_spheres"] == sigs["phase_spheres"]


def test_the_compile_ahead_helper_starts_only_on_a_cold_cache(monkeypatch):
    from dem import precompile, precompile_helper
    monkeypatch.setenv("STUDSIM_COMPILE_AHEAD", "0")
    assert not precompile.start() and not precompile.helper_running()
    monkeypatch.setenv("STUDSIM_COMPILE_AHEAD", "1")
    monkeypatch.setattr(precompile, "cache_is_cold", lambda fibres=False: False)
    assert not precompile.start() and not precompile.helper_running()
    # a warm cache: a scene that has run finds its kernels there
    monkeypatch.undo()
    precompile_helper.tiny_scene().run(1)
    assert precompile.cache_is_cold() is False
