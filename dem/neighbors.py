"""Neighbour search in O(N): a uniform cell grid, Verlet lists with a skin.

* Sphere pairs: a half list (i < j) in CSR order by i, of every pair closer than
  r_i + r_j + skin, found by a half-shell scan (each pair of neighbouring cells looked at once).
* Sphere-wall candidates: triangles are binned into the same grid by their bounding
  box grown by (r_max + skin), so a sphere looks only in its own cell; a candidate
  is kept when its exact distance to the sphere centre is below r + skin.

Lists are rebuilt by the caller when the two largest sphere displacements since the last
build add up to the skin (or the largest plus a wall vertex's; ``engine.lists_stale``: a
pair closes by at most the sum of its two displacements, so this is exact, and it lets
the lists live up to twice as long as "one sphere moved half the skin"); contact
history is carried over by matching (i, j) / (i, triangle) within each sphere's own
segment (:func:`carry_history`), so no per-step hashing is needed.

Every parallel loop writes only its own rows; counts are turned into offsets by a
serial prefix sum, and the pairs of the half-shell scan are filed under their lower id by a
serial pass, so the lists are the same for any thread count.
"""
from __future__ import annotations

import math

import numpy as np

from .contact_geometry import closest_point_triangle
from .jit import inline, kernel, prange


def grid_for(pos, radius, skin, max_cells_per_dim=256):
    """Cell grid over the spheres: (lo (3,), cell size [m], dims (3,) int64).

    Raises FloatingPointError naming a sphere whose position is not finite (a blown-up run)."""
    lo, hi, bad = _bounds(pos)
    if bad >= 0:
        raise FloatingPointError(f"sphere {bad} has a non-finite position {pos[bad].tolist()}: the run blew up "
                                 f"(time step too large for the contact stiffness, or a wall moving too fast)")
    lo = lo - 1e-9
    hi = hi + 1e-9
    rng = 2.0 * float(radius.max()) + skin
    ext = hi - lo
    cell = max(rng, float(ext.max()) / max_cells_per_dim)
    dims = np.maximum(1, np.floor(ext / cell).astype(np.int64) + 1)
    return lo.astype(np.float64), cell, dims


@kernel
def _bounds(pos):
    """(min (3,), max (3,), first sphere with a non-finite coordinate or -1); (0, 0, -1) for none."""
    lo = np.zeros(3)
    hi = np.zeros(3)
    bad = -1
    for i in range(pos.shape[0]):
        for d in range(3):
            x = pos[i, d]
            if not math.isfinite(x):
                if bad < 0:
                    bad = i
                continue
            if i == 0 or x < lo[d]:
                lo[d] = x
            if i == 0 or x > hi[d]:
                hi[d] = x
    return lo, hi, bad


@kernel(parallel=True)
def _cell_of(pos, lo, cell, dims):
    n = pos.shape[0]
    c = np.empty(n, dtype=np.int64)
    for i in prange(n):
        ix = min(max(int((pos[i, 0] - lo[0]) / cell), 0), dims[0] - 1)
        iy = min(max(int((pos[i, 1] - lo[1]) / cell), 0), dims[1] - 1)
        iz = min(max(int((pos[i, 2] - lo[2]) / cell), 0), dims[2] - 1)
        c[i] = (iz * dims[1] + iy) * dims[0] + ix
    return c


@kernel
def _counting_sort(keys, n_keys):
    """CSR of items by key: (start (n_keys + 1,), items) with items in increasing id order."""
    n = keys.shape[0]
    start = np.zeros(n_keys + 1, dtype=np.int64)
    for i in range(n):
        start[keys[i] + 1] += 1
    for k in range(n_keys):
        start[k + 1] += start[k]
    fill = start[:-1].copy()
    items = np.empty(n, dtype=np.int64)
    for i in range(n):
        k = keys[i]
        items[fill[k]] = i
        fill[k] += 1
    return start, items


@kernel
def _prefix(counts):
    n = counts.shape[0]
    s = np.zeros(n + 1, dtype=np.int64)
    for i in range(n):
        s[i + 1] = s[i] + counts[i]
    return s


@kernel
def _forward_pairs(a, ix, iy, iz, skin, cstart, citems, sx, dims, nr, out, k0, cap):
    """Neighbours of the sphere at cell slot ``a`` (cell (ix, iy, iz)) in the forward half of its
    neighbourhood: the later slots of its own cell, the cells after it in its row, the rows after
    its own in its plane, and every row of the (up to ``nr``) planes above.  So each pair of the
    full (2 nr + 1)^3 neighbourhood is met once, from its earlier cell slot.  Reads the
    cell-ordered copy ``sx`` (x, y, z, r at each slot); writes the partner's cell slot (its id
    is ``citems`` of it) for the first ``cap`` from ``out[k0]`` (the rest at ``out[k0 + cap]``);
    returns their count.

    A pair is kept when closer than its reach as the lower id sees it, (r_lo + skin) + r_hi: the
    same bits from either side, so the list does not depend on which sphere found the pair.  The
    loop tests the reach in an order of its own, (min r + skin) + max r, which needs neither id
    and differs from it by an ulp at most; a distance within 1e-12 of the reach (relative) is
    decided by the ids' order.  Branch-free otherwise (the accept test is a coin toss, so a
    branch on it would be mispredicted half the time): every candidate is written at the next
    free place, and the count advances by the test."""
    i = citems[a]
    px, py, pz, r_i = sx[a, 0], sx[a, 1], sx[a, 2], sx[a, 3]
    x0 = max(ix - nr, 0)
    x1 = min(ix + nr, dims[0] - 1)
    k = 0
    for dz in range(0, nr + 1):
        z = iz + dz
        if z >= dims[2]:
            break
        for dy in range(-nr if dz > 0 else 0, nr + 1):
            y = iy + dy
            if y < 0 or y >= dims[1]:
                continue
            row = (z * dims[1] + y) * dims[0]
            # the cells x0..x1 of one row are contiguous in the cell order; in the own row,
            # only what follows this slot
            b0 = a + 1 if dz == 0 and dy == 0 else cstart[row + x0]
            for b in range(b0, cstart[row + x1 + 1]):
                ddx = sx[b, 0] - px
                ddy = sx[b, 1] - py
                ddz = sx[b, 2] - pz
                r_j = sx[b, 3]
                rr = (min(r_i, r_j) + skin) + max(r_i, r_j)
                d2 = ddx * ddx + ddy * ddy + ddz * ddz
                hit = d2 < rr * rr
                if abs(d2 - rr * rr) < 1e-12 * (rr * rr):
                    j = citems[b]
                    rr = (r_i + skin) + r_j if i < j else (r_j + skin) + r_i
                    hit = d2 < rr * rr
                out[k0 + k if k < cap else k0 + cap] = b
                k += 1 if hit else 0
    return k


@kernel(parallel=True)
def build_pairs(pos, radius, skin, lo, cell, dims):
    """Half Verlet list: (pair_i, pair_j, start) with i < j and |x_i - x_j| < r_i + r_j + skin,
    CSR by i (start (n+1,)), each sphere's neighbours in increasing j.

    A half-shell scan: each sphere looks only at the forward half of its neighbourhood
    (:func:`_forward_pairs`), cell by cell over a copy of the positions in cell order, into a
    fixed-width row per cell slot (slots that overflow it are scanned again into rows of their
    size).  Each pair found is then filed under its lower id by a serial counting pass (so the
    lists are the same for any thread count), and each row is put in increasing j."""
    n = pos.shape[0]
    rmax = 0.0
    for i in range(n):
        rmax = max(rmax, radius[i])
    nr = max(1, int(math.ceil((2.0 * rmax + skin) / cell * (1.0 - 1e-12))))  # cells to look across
    cid = _cell_of(pos, lo, cell, dims)
    ncell = dims[0] * dims[1] * dims[2]
    cstart, citems = _counting_sort(cid, ncell)
    sx = np.empty((n, 4))
    for a in prange(n):
        i = citems[a]
        sx[a, 0] = pos[i, 0]
        sx[a, 1] = pos[i, 1]
        sx[a, 2] = pos[i, 2]
        sx[a, 3] = radius[i]
    cap = 12
    buf = np.empty(n * (cap + 1), dtype=np.int64)  # each slot: cap places + its spare
    found = np.zeros(n, dtype=np.int64)
    for q in prange(dims[1] * dims[2]):  # row by row of cells: no divisions to find a cell's place
        # the loop index is int64 where Numba types the kernel and uint64 in the function it
        # outlines for the threads: cast, so that each called kernel compiles for one signature
        zy = np.int64(q)
        iz = zy // dims[1]
        iy = zy - iz * dims[1]
        for ix in range(dims[0]):
            c = zy * dims[0] + ix
            for a in range(cstart[c], cstart[c + 1]):
                found[a] = _forward_pairs(a, ix, iy, iz, skin, cstart, citems, sx, dims, nr, buf, a * (cap + 1),
                                          np.int64(cap))
    big_start = np.zeros(n + 1, dtype=np.int64)
    for a in range(n):  # each overflowing slot's row: its pairs and its own spare place
        big_start[a + 1] = big_start[a] + (found[a] + 1 if found[a] > cap else 0)
    big = np.empty(big_start[n], dtype=np.int64)
    for q in prange(n):
        a = np.int64(q)  # one signature of _forward_pairs (see above)
        if found[a] > cap:
            c = cid[citems[a]]
            iz = c // (dims[0] * dims[1])
            iy = (c // dims[0]) % dims[1]
            _forward_pairs(a, c % dims[0], iy, iz, skin, cstart, citems, sx, dims, nr, big, big_start[a], found[a])
    deg = np.zeros(n, dtype=np.int64)
    for a in range(n):
        i = citems[a]
        for x in range(found[a]):
            j = citems[buf[a * (cap + 1) + x] if found[a] <= cap else big[big_start[a] + x]]
            deg[min(i, j)] += 1
    start = _prefix(deg)
    fill = start[:-1].copy()
    pair_j = np.empty(start[n], dtype=np.int64)
    for a in range(n):
        i = citems[a]
        for x in range(found[a]):
            j = citems[buf[a * (cap + 1) + x] if found[a] <= cap else big[big_start[a] + x]]
            r = min(i, j)
            pair_j[fill[r]] = max(i, j)
            fill[r] += 1
    pair_i = np.empty(start[n], dtype=np.int64)
    for i in prange(n):
        a, b = start[i], start[i + 1]
        # canonical order (increasing j), in place: the rows are short
        for x in range(a + 1, b):
            v = pair_j[x]
            y = x - 1
            while y >= a and pair_j[y] > v:
                pair_j[y + 1] = pair_j[y]
                y -= 1
            pair_j[y + 1] = v
        for x in range(a, b):
            pair_i[x] = i
    return pair_i, pair_j, start


@kernel
def build_transpose(n, pair_j):
    """For the force gather: for each sphere j, the pairs (i, j) with i < j in which it is
    the second sphere, in increasing pair index: (start (n+1,), pair ids).  (Its pairs as
    the first sphere are its own CSR range of the half list.)"""
    m = pair_j.shape[0]
    deg = np.zeros(n, dtype=np.int64)
    for k in range(m):
        deg[pair_j[k]] += 1
    start = _prefix(deg)
    fill = start[:-1].copy()
    tr = np.empty(m, dtype=np.int64)
    for k in range(m):
        j = pair_j[k]
        tr[fill[j]] = k
        fill[j] += 1
    return start, tr


@kernel(parallel=True)
def build_wall_slots(pos, radius, skin, xv, tris, lo, cell, dims, reach):
    """Sphere-triangle candidates: (slot_start (n+1,), slot_tri), CSR by sphere, triangles
    in increasing index order, kept when the triangle is closer than r + skin."""
    n = pos.shape[0]
    nt = tris.shape[0]
    ncell = dims[0] * dims[1] * dims[2]
    # bin triangles by grown bounding box (serial: counts then fill)
    tcount = np.zeros(ncell + 1, dtype=np.int64)
    lohi = np.empty((nt, 6), dtype=np.int64)
    for t in range(nt):
        for d in range(3):
            mn = min(xv[tris[t, 0], d], xv[tris[t, 1], d], xv[tris[t, 2], d]) - reach
            mx = max(xv[tris[t, 0], d], xv[tris[t, 1], d], xv[tris[t, 2], d]) + reach
            a = int(math.floor((mn - lo[d]) / cell))
            b = int(math.floor((mx - lo[d]) / cell))
            lohi[t, d] = max(a, 0)
            lohi[t, 3 + d] = min(b, dims[d] - 1)
        for z in range(lohi[t, 2], lohi[t, 5] + 1):
            for y in range(lohi[t, 1], lohi[t, 4] + 1):
                for x in range(lohi[t, 0], lohi[t, 3] + 1):
                    tcount[(z * dims[1] + y) * dims[0] + x + 1] += 1
    for c in range(ncell):
        tcount[c + 1] += tcount[c]
    fill = tcount[:-1].copy()
    titems = np.empty(tcount[ncell], dtype=np.int64)
    for t in range(nt):
        for z in range(lohi[t, 2], lohi[t, 5] + 1):
            for y in range(lohi[t, 1], lohi[t, 4] + 1):
                for x in range(lohi[t, 0], lohi[t, 3] + 1):
                    c = (z * dims[1] + y) * dims[0] + x
                    titems[fill[c]] = t
                    fill[c] += 1
    plane = np.zeros((nt, 4))  # unit normal and offset (zero for a degenerate triangle: never rejected)
    for t in range(nt):
        ia, ib, ic = tris[t, 0], tris[t, 1], tris[t, 2]
        ux, uy, uz = xv[ib, 0] - xv[ia, 0], xv[ib, 1] - xv[ia, 1], xv[ib, 2] - xv[ia, 2]
        vx, vy, vz = xv[ic, 0] - xv[ia, 0], xv[ic, 1] - xv[ia, 1], xv[ic, 2] - xv[ia, 2]
        nx, ny, nz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
        nl = math.sqrt(nx * nx + ny * ny + nz * nz)
        if nl > 1e-30 * (ux * ux + uy * uy + uz * uz + vx * vx + vy * vy + vz * vz):
            plane[t, 0], plane[t, 1], plane[t, 2] = nx / nl, ny / nl, nz / nl
            plane[t, 3] = plane[t, 0] * xv[ia, 0] + plane[t, 1] * xv[ia, 1] + plane[t, 2] * xv[ia, 2]
    cid = _cell_of(pos, lo, cell, dims)
    counts = np.zeros(n, dtype=np.int64)
    cap = 8  # one scan into a fixed-width buffer; a row that overflows it is scanned again
    buf = np.empty(n * cap, dtype=np.int64)
    # a byte per cell saying whether it holds a triangle: most spheres lie in cells without one,
    # and this small array stays in cache where the cell offsets (8 bytes a cell) would not
    has_tri = np.zeros(ncell, dtype=np.uint8)
    for c in range(ncell):
        has_tri[c] = 1 if tcount[c + 1] > tcount[c] else 0
    for q in prange(n):
        i = np.int64(q)  # one signature of _scan_tris (see build_pairs)
        counts[i] = _scan_tris(i, pos, radius, skin, xv, tris, plane, cid, tcount, titems, buf, i * cap,
                               np.int64(cap)) if has_tri[cid[i]] else 0
    start = _prefix(counts)
    slot_tri = np.empty(start[n], dtype=np.int64)
    for q in prange(n):
        i = np.int64(q)
        c = counts[i]
        if c <= cap:
            for x in range(c):
                slot_tri[start[i] + x] = buf[i * cap + x]
        else:
            _scan_tris(i, pos, radius, skin, xv, tris, plane, cid, tcount, titems, slot_tri, start[i], c)
    return start, slot_tri


@kernel
def _scan_tris(i, pos, radius, skin, xv, tris, plane, cid, tcount, titems, out, k0, cap):
    """Triangles of sphere i's cell closer than r + skin: the first ``cap`` written from
    out[k0]; returns their count.  A triangle whose plane (``plane``: unit normal, offset) lies
    farther than r + skin is passed over before the exact closest point: a triangle is never
    closer than its plane, and the margin of 1e-9 (relative) keeps every triangle the exact
    test would keep, so the lists are those of the exact test alone."""
    c = cid[i]
    k = k0
    rr = radius[i] + skin
    px, py, pz = pos[i, 0], pos[i, 1], pos[i, 2]
    for a in range(tcount[c], tcount[c + 1]):
        t = titems[a]
        if abs(plane[t, 0] * px + plane[t, 1] * py + plane[t, 2] * pz - plane[t, 3]) > rr * (1.0 + 1e-9):
            continue
        ia, ib, ic = tris[t, 0], tris[t, 1], tris[t, 2]
        qx, qy, qz, f, wa, wb, wc = closest_point_triangle(
            px, py, pz, xv[ia, 0], xv[ia, 1], xv[ia, 2], xv[ib, 0], xv[ib, 1], xv[ib, 2],
            xv[ic, 0], xv[ic, 1], xv[ic, 2])
        dx, dy, dz = px - qx, py - qy, pz - qz
        if dx * dx + dy * dy + dz * dz < rr * rr:
            if k - k0 < cap:
                out[k] = t
            k += 1
    return k - k0


@inline
def _merge_step(o, ob, old_key, old_on, key):
    """One step of the merge walk along an old row (slots o..ob, increasing keys) for the next
    new key: (the walk's new position, the old slot holding ``key`` in contact or -1)."""
    while o < ob and old_key[o] < key:
        o += 1
    return o, (o if o < ob and old_key[o] == key and old_on[o] else -1)


@kernel(parallel=True)
def carry_history(n, new_start, new_key, old_start, old_key, old_fs, old_mr, old_n, old_on, fs, mr, nn, on,
                  rolling=True):
    """Contact history of a new list from the old one (sphere-wall slots): both lists are CSR
    by sphere with increasing keys (the triangle) in each row, so a row is matched by one merge
    walk, and a new slot whose key the old row held in contact takes that slot's history.
    Written into the first len(new_key) rows of (fs, mr, nn, on), which must not share memory
    with the old arrays: every such row is written once (copied or zeroed), as it is matched.
    Without ``rolling`` the rolling moments (all zero) are not copied: the new ``mr`` is zeroed."""
    for i in prange(n):
        o = old_start[i]
        for k in range(new_start[i], new_start[i + 1]):
            o, src = _merge_step(o, old_start[i + 1], old_key, old_on, new_key[k])
            for d in range(3):
                fs[k, d] = old_fs[src, d] if src >= 0 else 0.0
                nn[k, d] = old_n[src, d] if src >= 0 else 0.0
                mr[k, d] = old_mr[src, d] if src >= 0 and rolling else 0.0
            on[k] = 1 if src >= 0 else 0


@kernel(parallel=True)
def carry_pair_history(n, new_start, new_key, old_start, old_key, old_pc, old_mr, old_on, pc, mr, on, rolling=True):
    """:func:`carry_history` for the sphere pairs (the key: the partner sphere j), whose history
    lives in the row pc = (shear force (3), normal (3), normal force, overlap) of the engine's
    pair kernel: the shear force and normal carry over (the other two are rewritten by the next
    step before they are read).  Written into the first len(new_key) rows of (pc, mr, on), which
    must not share memory with the old arrays; every such row is written once."""
    for i in prange(n):
        o = old_start[i]
        for k in range(new_start[i], new_start[i + 1]):
            o, src = _merge_step(o, old_start[i + 1], old_key, old_on, new_key[k])
            for d in range(6):
                pc[k, d] = old_pc[src, d] if src >= 0 else 0.0
            pc[k, 6] = 0.0
            pc[k, 7] = 0.0
            for d in range(3):
                mr[k, d] = old_mr[src, d] if src >= 0 and rolling else 0.0
            on[k] = 1 if src >= 0 else 0
