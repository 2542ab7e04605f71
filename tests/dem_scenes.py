"""Small scenes for the DEM physics tests."""
import math

import numpy as np

from geometry.mesh import SurfaceMesh


def plane_mesh(nx=4, ny=4, lx=0.1, ly=0.1, x0=None, y0=None, alternate=True) -> SurfaceMesh:
    """A triangulated rectangle in z = 0 (normals +z), split squares, diagonals alternating."""
    x0 = -lx / 2 if x0 is None else x0
    y0 = -ly / 2 if y0 is None else y0
    xs = np.linspace(x0, x0 + lx, nx + 1)
    ys = np.linspace(y0, y0 + ly, ny + 1)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    pts = np.column_stack([X.ravel(), Y.ravel(), np.zeros(X.size)])
    tris = []
    for i in range(nx):
        for j in range(ny):
            a = i * (ny + 1) + j
            b, c = a + 1, a + ny + 1
            d = c + 1
            if alternate and (i + j) % 2:
                tris += [[a, c, b], [b, c, d]]
            else:
                tris += [[a, c, d], [a, d, b]]
    return SurfaceMesh(pts, np.array(tris))


def rot_y(theta):
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]])


def closed_box_mesh(L=0.1) -> SurfaceMesh:
    """Six faces of a cube [-L/2, L/2]^3, two triangles each, normals inward."""
    h = L / 2
    p = np.array([[-h, -h, -h], [h, -h, -h], [h, h, -h], [-h, h, -h],
                  [-h, -h, h], [h, -h, h], [h, h, h], [-h, h, h]])
    out = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                    [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]])
    return SurfaceMesh(p, out[:, ::-1].copy())
