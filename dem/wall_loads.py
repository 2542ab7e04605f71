"""One point force on a wall, booked: the wall's force and torque record and, on request,
the wall-vertex forces (in the wall's body frame, split by barycentric weights so that force
and moment are conserved).  Shared by the sphere-wall and fibre-wall contacts."""
from __future__ import annotations

from .jit import inline


@inline
def add_wall_load(step, w, t, fx, fy, fz, qx, qy, qz, wa, wb, wc, tris, wall_p, wall_R, rec_force, rec_torque,
                  vertex_force, accumulate_vertex):
    """Force (fx, fy, fz) [N] on wall w at the point q of its triangle t (weights wa, wb, wc)."""
    rx, ry, rz = qx - wall_p[w, 0], qy - wall_p[w, 1], qz - wall_p[w, 2]
    rec_force[step, w, 0] += fx
    rec_force[step, w, 1] += fy
    rec_force[step, w, 2] += fz
    rec_torque[step, w, 0] += ry * fz - rz * fy
    rec_torque[step, w, 1] += rz * fx - rx * fz
    rec_torque[step, w, 2] += rx * fy - ry * fx
    if accumulate_vertex and t >= 0:
        bx = wall_R[w, 0, 0] * fx + wall_R[w, 1, 0] * fy + wall_R[w, 2, 0] * fz
        by = wall_R[w, 0, 1] * fx + wall_R[w, 1, 1] * fy + wall_R[w, 2, 1] * fz
        bz = wall_R[w, 0, 2] * fx + wall_R[w, 1, 2] * fy + wall_R[w, 2, 2] * fz
        for c in range(3):
            wgt = wa if c == 0 else (wb if c == 1 else wc)
            vtx = tris[t, c]
            vertex_force[vtx, 0] += wgt * bx
            vertex_force[vtx, 1] += wgt * by
            vertex_force[vtx, 2] += wgt * bz
