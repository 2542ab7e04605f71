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
