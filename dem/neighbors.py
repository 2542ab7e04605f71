"""Neighbour search in O(N): a uniform cell grid, Verlet lists with a skin.

* Sphere pairs: a half list (i < j) in CSR order by i, of every pair closer than
  r_i + r_j + skin.
* Sphere-wall candidates: triangles are binned into the same grid by their bounding
  box grown by (r_max + skin), so a sphere looks only in its own cell; a candidate
  is kept when its exact distance to the sphere centre is below r + skin.

Lists are rebuilt by the caller when a sphere has moved more than half the skin
(or a sphere plus a wall vertex more than the skin) since the last build; contact
history is carried over by matching (i, j) / (i, triangle) within each sphere's own
segment (:func:`carry_history`), so no per-step hashing is needed.

Every parallel loop writes only its own rows; counts are turned into offsets by a
serial prefix sum, so the lists are the same for any thread count.
"""
from __future__ import annotations

import math

import numpy as np

from .contact_geometry import closest_point_triangle
from .jit import kernel, prange


def grid_for(pos, radius, skin, max_cells_per_dim=256):
    """Cell grid over the spheres: (lo (3,), cell size [m], dims (3,) int64).

    Raises FloatingPointError naming a sphere whose position is not finite (a blown-up run)."""
    bad = ~np.isfinite(pos).all(axis=1)
    if bad.any():
        i = int(np.nonzero(bad)[0][0])
        raise FloatingPointError(f"sphere {i} has a non-finite position {pos[i].tolist()}: the run blew up "
                                 f"(time step too large for the contact stiffness, or a wall moving too fast)")
    lo = pos.min(axis=0) - 1e-9
    hi = pos.max(axis=0) + 1e-9
    rng = 2.0 * float(radius.max()) + skin
    ext = hi - lo
    cell = max(rng, float(ext.max()) / max_cells_per_dim)
    dims = np.maximum(1, np.floor(ext / cell).astype(np.int64) + 1)
    return lo.astype(np.float64), cell, dims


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
def _scan_pairs(i, pos, radius, skin, cid, cstart, citems, dims, out_j, k0, write):
    """Neighbours j > i of sphere i in the 27 cells around it; writes them from out_j[k0]
    when ``write``; returns their count."""
    c = cid[i]
    ix = c % dims[0]
    iy = (c // dims[0]) % dims[1]
    iz = c // (dims[0] * dims[1])
    k = k0
    for dz in range(-1, 2):
        z = iz + dz
        if z < 0 or z >= dims[2]:
            continue
        for dy in range(-1, 2):
            y = iy + dy
            if y < 0 or y >= dims[1]:
                continue
            for dx in range(-1, 2):
                x = ix + dx
                if x < 0 or x >= dims[0]:
                    continue
                cc = (z * dims[1] + y) * dims[0] + x
                for a in range(cstart[cc], cstart[cc + 1]):
                    j = citems[a]
                    if j <= i:
                        continue
                    ddx = pos[j, 0] - pos[i, 0]
                    ddy = pos[j, 1] - pos[i, 1]
                    ddz = pos[j, 2] - pos[i, 2]
                    rr = radius[i] + radius[j] + skin
                    if ddx * ddx + ddy * ddy + ddz * ddz < rr * rr:
                        if write:
                            out_j[k] = j
                        k += 1
    return k - k0


@kernel(parallel=True)
def build_pairs(pos, radius, skin, lo, cell, dims):
    """Half Verlet list: (pair_i, pair_j, start) with i < j and |x_i - x_j| < r_i + r_j + skin,
    CSR by i (start (n+1,)), each sphere's neighbours in increasing j."""
    n = pos.shape[0]
    cid = _cell_of(pos, lo, cell, dims)
    ncell = dims[0] * dims[1] * dims[2]
    cstart, citems = _counting_sort(cid, ncell)
    counts = np.zeros(n, dtype=np.int64)
    dummy = np.empty(1, dtype=np.int64)
    for i in prange(n):
        counts[i] = _scan_pairs(i, pos, radius, skin, cid, cstart, citems, dims, dummy, 0, False)
    start = _prefix(counts)
    pair_i = np.empty(start[n], dtype=np.int64)
    pair_j = np.empty(start[n], dtype=np.int64)
    for i in prange(n):
        a, b = start[i], start[i + 1]
        _scan_pairs(i, pos, radius, skin, cid, cstart, citems, dims, pair_j, a, True)
        # canonical order (increasing j), in place: the segments are short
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
def build_adjacency(n, pair_i, pair_j):
    """For the force gather: each sphere's pairs, with its role (0: it is i, 1: it is j)."""
    m = pair_i.shape[0]
    deg = np.zeros(n, dtype=np.int64)
    for k in range(m):
        deg[pair_i[k]] += 1
        deg[pair_j[k]] += 1
    start = _prefix(deg)
    fill = start[:-1].copy()
    adj_pair = np.empty(2 * m, dtype=np.int64)
    adj_role = np.empty(2 * m, dtype=np.int8)
    for k in range(m):
        i = pair_i[k]
        adj_pair[fill[i]] = k
        adj_role[fill[i]] = 0
        fill[i] += 1
        j = pair_j[k]
        adj_pair[fill[j]] = k
        adj_role[fill[j]] = 1
        fill[j] += 1
    return start, adj_pair, adj_role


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
    cid = _cell_of(pos, lo, cell, dims)
    counts = np.zeros(n, dtype=np.int64)
    dummy = np.empty(1, dtype=np.int64)
    for i in prange(n):
        counts[i] = _scan_tris(i, pos, radius, skin, xv, tris, cid, tcount, titems, dummy, 0, False)
    start = _prefix(counts)
    slot_tri = np.empty(start[n], dtype=np.int64)
    for i in prange(n):
        _scan_tris(i, pos, radius, skin, xv, tris, cid, tcount, titems, slot_tri, start[i], True)
    return start, slot_tri


@kernel
def _scan_tris(i, pos, radius, skin, xv, tris, cid, tcount, titems, out, k0, write):
    c = cid[i]
    k = k0
    rr = radius[i] + skin
    px, py, pz = pos[i, 0], pos[i, 1], pos[i, 2]
    for a in range(tcount[c], tcount[c + 1]):
        t = titems[a]
        ia, ib, ic = tris[t, 0], tris[t, 1], tris[t, 2]
        qx, qy, qz, f, wa, wb, wc = closest_point_triangle(
            px, py, pz, xv[ia, 0], xv[ia, 1], xv[ia, 2], xv[ib, 0], xv[ib, 1], xv[ib, 2],
            xv[ic, 0], xv[ic, 1], xv[ic, 2])
        dx, dy, dz = px - qx, py - qy, pz - qz
        if dx * dx + dy * dy + dz * dz < rr * rr:
            if write:
                out[k] = t
            k += 1
    return k - k0


@kernel(parallel=True)
def carry_history(n, new_start, new_key, old_start, old_key, old_fs, old_mr, old_n, old_on):
    """Contact history of a new list from the old one, matched per sphere by key (the partner
    sphere j for pairs, the triangle for sphere-wall slots); both lists are CSR by sphere."""
    m = new_key.shape[0]
    fs = np.zeros((m, 3))
    mr = np.zeros((m, 3))
    nn = np.zeros((m, 3))
    on = np.zeros(m, dtype=np.uint8)
    for i in prange(n):
        oa, ob = old_start[i], old_start[i + 1]
        for k in range(new_start[i], new_start[i + 1]):
            key = new_key[k]
            for o in range(oa, ob):
                if old_key[o] == key:
                    if old_on[o]:
                        for d in range(3):
                            fs[k, d] = old_fs[o, d]
                            mr[k, d] = old_mr[o, d]
                            nn[k, d] = old_n[o, d]
                        on[k] = 1
                    break
    return fs, mr, nn, on
