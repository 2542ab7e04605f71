"""Contact geometry: closest point of a triangle to a sphere centre, with the feature
(face, edge or vertex) it lies on.

Closest-point algorithm: C. Ericson, *Real-Time Collision Detection* (2005), sec. 5.1.5,
with Voronoi-region tests; the region tells which feature the point lies on, so a
sphere touching a mesh where triangles meet gets one contact, not one per triangle
(see :func:`dem.engine.wall_contacts`).

Feature codes: 0 face, 1 edge (a, b), 2 edge (b, c), 3 edge (c, a), 4 vertex a,
5 vertex b, 6 vertex c.
"""
from __future__ import annotations

from .jit import inline

FACE, EDGE_AB, EDGE_BC, EDGE_CA, VERT_A, VERT_B, VERT_C = 0, 1, 2, 3, 4, 5, 6


@inline
def closest_point_triangle(px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz):
    """Closest point q of triangle abc to p.  Returns (qx, qy, qz, feature, wa, wb, wc),
    (wa, wb, wc) the barycentric weights of q (they sum to 1)."""
    abx, aby, abz = bx - ax, by - ay, bz - az
    acx, acy, acz = cx - ax, cy - ay, cz - az
    apx, apy, apz = px - ax, py - ay, pz - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0.0 and d2 <= 0.0:
        return ax, ay, az, VERT_A, 1.0, 0.0, 0.0
    bpx, bpy, bpz = px - bx, py - by, pz - bz
    d3 = abx * bpx + aby * bpy + abz * bpz
    d4 = acx * bpx + acy * bpy + acz * bpz
    if d3 >= 0.0 and d4 <= d3:
        return bx, by, bz, VERT_B, 0.0, 1.0, 0.0
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        v = d1 / (d1 - d3)
        return ax + v * abx, ay + v * aby, az + v * abz, EDGE_AB, 1.0 - v, v, 0.0
    cpx, cpy, cpz = px - cx, py - cy, pz - cz
    d5 = abx * cpx + aby * cpy + abz * cpz
    d6 = acx * cpx + acy * cpy + acz * cpz
    if d6 >= 0.0 and d5 <= d6:
        return cx, cy, cz, VERT_C, 0.0, 0.0, 1.0
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        w = d2 / (d2 - d6)
        return ax + w * acx, ay + w * acy, az + w * acz, EDGE_CA, 1.0 - w, 0.0, w
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return (bx + w * (cx - bx), by + w * (cy - by), bz + w * (cz - bz), EDGE_BC, 0.0, 1.0 - w, w)
    denom = 1.0 / (va + vb + vc)
    v = vb * denom
    w = vc * denom
    return (ax + abx * v + acx * w, ay + aby * v + acy * w, az + abz * v + acz * w, FACE,
            1.0 - v - w, v, w)


@inline
def feature_vertices(feature, ia, ib, ic):
    """Global vertex ids (k0, k1) of a feature; a vertex feature repeats its id, a face gives (-1, -1)."""
    if feature == 1:
        return (min(ia, ib), max(ia, ib))
    if feature == 2:
        return (min(ib, ic), max(ib, ic))
    if feature == 3:
        return (min(ic, ia), max(ic, ia))
    if feature == 4:
        return (ia, ia)
    if feature == 5:
        return (ib, ib)
    if feature == 6:
        return (ic, ic)
    return (-1, -1)


@inline
def closest_segments(p1x, p1y, p1z, q1x, q1y, q1z, p2x, p2y, p2z, q2x, q2y, q2z):
    """Closest points of segments p1 q1 and p2 q2 (Ericson 2005, sec. 5.1.9): (s, t, squared
    distance), the points p1 + s (q1 - p1) and p2 + t (q2 - p2), s and t in [0, 1].  Parallel
    segments give one of the closest pairs."""
    d1x, d1y, d1z = q1x - p1x, q1y - p1y, q1z - p1z
    d2x, d2y, d2z = q2x - p2x, q2y - p2y, q2z - p2z
    rx, ry, rz = p1x - p2x, p1y - p2y, p1z - p2z
    a = d1x * d1x + d1y * d1y + d1z * d1z
    e = d2x * d2x + d2y * d2y + d2z * d2z
    f = d2x * rx + d2y * ry + d2z * rz
    eps = 1e-300
    if a <= eps and e <= eps:
        s = 0.0
        t = 0.0
    elif a <= eps:
        s = 0.0
        t = min(max(f / e, 0.0), 1.0)
    else:
        c = d1x * rx + d1y * ry + d1z * rz
        if e <= eps:
            t = 0.0
            s = min(max(-c / a, 0.0), 1.0)
        else:
            b = d1x * d2x + d1y * d2y + d1z * d2z
            den = a * e - b * b
            s = min(max((b * f - c * e) / den, 0.0), 1.0) if den > 1e-14 * a * e else 0.0
            t = (b * s + f) / e
            if t < 0.0:
                t = 0.0
                s = min(max(-c / a, 0.0), 1.0)
            elif t > 1.0:
                t = 1.0
                s = min(max((b - c) / a, 0.0), 1.0)
    cx, cy, cz = p1x + d1x * s - p2x - d2x * t, p1y + d1y * s - p2y - d2y * t, p1z + d1z * s - p2z - d2z * t
    return s, t, cx * cx + cy * cy + cz * cz


@inline
def closest_segment_triangle(px, py, pz, qx, qy, qz, ax, ay, az, bx, by, bz, cx, cy, cz):
    """Closest points of the segment p q and the triangle abc: (s, x, y, z, wa, wb, wc, d2),
    the point p + s (q - p) of the segment (s in [0, 1]), the triangle's point (x, y, z) with
    its barycentric weights, and their squared distance (0 where the segment pierces the
    triangle: the piercing point).  Candidates (the minimum of two convex sets' distance lies
    on the boundary of one of them unless they intersect): both end points against the
    triangle (:func:`closest_point_triangle`), the segment against each edge
    (:func:`closest_segments`), and the piercing point."""
    # the piercing point (Moller-Trumbore): the segment crosses the triangle's plane inside it
    e1x, e1y, e1z = bx - ax, by - ay, bz - az
    e2x, e2y, e2z = cx - ax, cy - ay, cz - az
    dx, dy, dz = qx - px, qy - py, qz - pz
    hx, hy, hz = dy * e2z - dz * e2y, dz * e2x - dx * e2z, dx * e2y - dy * e2x
    det = e1x * hx + e1y * hy + e1z * hz
    scale = (e1x * e1x + e1y * e1y + e1z * e1z) * (e2x * e2x + e2y * e2y + e2z * e2z) * (dx * dx + dy * dy + dz * dz)
    if det * det > 1e-24 * scale:
        inv = 1.0 / det
        sx, sy, sz = px - ax, py - ay, pz - az
        u = (sx * hx + sy * hy + sz * hz) * inv
        kx, ky, kz = sy * e1z - sz * e1y, sz * e1x - sx * e1z, sx * e1y - sy * e1x
        v = (dx * kx + dy * ky + dz * kz) * inv
        s = (e2x * kx + e2y * ky + e2z * kz) * inv
        if u >= 0.0 and v >= 0.0 and u + v <= 1.0 and 0.0 <= s <= 1.0:
            return s, px + s * dx, py + s * dy, pz + s * dz, 1.0 - u - v, u, v, 0.0
    # the end points against the triangle
    best_s = 0.0
    x, y, z, _, wa, wb, wc = closest_point_triangle(px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz)
    bxx, byy, bzz, bwa, bwb, bwc = x, y, z, wa, wb, wc
    best = (px - x) ** 2 + (py - y) ** 2 + (pz - z) ** 2
    x, y, z, _, wa, wb, wc = closest_point_triangle(qx, qy, qz, ax, ay, az, bx, by, bz, cx, cy, cz)
    d2 = (qx - x) ** 2 + (qy - y) ** 2 + (qz - z) ** 2
    if d2 < best:
        best, best_s = d2, 1.0
        bxx, byy, bzz, bwa, bwb, bwc = x, y, z, wa, wb, wc
    # the segment against each edge (a b, b c, c a)
    for k in range(3):
        if k == 0:
            ux, uy, uz, vx, vy, vz = ax, ay, az, bx, by, bz
        elif k == 1:
            ux, uy, uz, vx, vy, vz = bx, by, bz, cx, cy, cz
        else:
            ux, uy, uz, vx, vy, vz = cx, cy, cz, ax, ay, az
        s, t, d2 = closest_segments(px, py, pz, qx, qy, qz, ux, uy, uz, vx, vy, vz)
        if d2 < best:
            best, best_s = d2, s
            bxx, byy, bzz = ux + t * (vx - ux), uy + t * (vy - uy), uz + t * (vz - uz)
            if k == 0:
                bwa, bwb, bwc = 1.0 - t, t, 0.0
            elif k == 1:
                bwa, bwb, bwc = 0.0, 1.0 - t, t
            else:
                bwa, bwb, bwc = t, 0.0, 1.0 - t
    return best_s, bxx, byy, bzz, bwa, bwb, bwc, best


@inline
def segment_beyond_triangle(px, py, pz, qx, qy, qz, ax, ay, az, bx, by, bz, cx, cy, cz, r):
    """True where the segment p q (a point where p = q) is certainly farther than r from the
    triangle abc: the boxes of the two, the segment's grown by r, do not meet, or both end
    points lie on one side of the triangle's plane farther than r from it.  A cheap test
    that lets the exact closest points (:func:`closest_point_triangle`,
    :func:`closest_segment_triangle`) skip the candidates a contact of range r cannot reach.
    False means "maybe within r".  The test is conservative by a relative 1e-9 on r (and
    never rejects a degenerate triangle), so rounding cannot reject a triangle within r."""
    rr = r * (1.0 + 1e-9)
    if min(ax, bx, cx) > max(px, qx) + rr or max(ax, bx, cx) < min(px, qx) - rr:
        return True
    if min(ay, by, cy) > max(py, qy) + rr or max(ay, by, cy) < min(py, qy) - rr:
        return True
    if min(az, bz, cz) > max(pz, qz) + rr or max(az, bz, cz) < min(pz, qz) - rr:
        return True
    e1x, e1y, e1z = bx - ax, by - ay, bz - az
    e2x, e2y, e2z = cx - ax, cy - ay, cz - az
    nx, ny, nz = e1y * e2z - e1z * e2y, e1z * e2x - e1x * e2z, e1x * e2y - e1y * e2x
    da = (px - ax) * nx + (py - ay) * ny + (pz - az) * nz
    db = (qx - ax) * nx + (qy - ay) * ny + (qz - az) * nz
    lim = rr * rr * (nx * nx + ny * ny + nz * nz)
    return da * db > 0.0 and da * da > lim and db * db > lim
