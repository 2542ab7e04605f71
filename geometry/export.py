"""Write geometry meshes through meshio (.msh, .vtu, .stl), atomically."""
from __future__ import annotations

import os
from pathlib import Path

import meshio
import numpy as np

from .mesh import SurfaceMesh, VolumeMesh


def _atomic_write(mesh: meshio.Mesh, path: Path, **kw):
    tmp = path.with_name(path.stem + ".part" + path.suffix)
    meshio.write(tmp, mesh, **kw)
    os.replace(tmp, path)


def _gmsh_tags(mesh: meshio.Mesh, ids_per_block):
    mesh.cell_data["gmsh:physical"] = [np.asarray(i, dtype=np.int32) for i in ids_per_block]
    mesh.cell_data["gmsh:geometrical"] = [np.asarray(i, dtype=np.int32) for i in ids_per_block]
    return mesh


def write_surface(m: SurfaceMesh, stem: Path, formats=("msh", "vtu", "stl")) -> list[Path]:
    """Write a surface mesh as ``stem.<fmt>``; returns the paths written."""
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    out = []
    for fmt in formats:
        p = stem.with_suffix("." + fmt)
        if fmt == "stl":
            mm = meshio.Mesh(m.points, [("triangle", m.triangles)])
            _atomic_write(mm, p, binary=True)
        elif fmt == "msh":
            mm = _gmsh_tags(meshio.Mesh(m.points, [("triangle", m.triangles)]), [m.part + 1])
            _atomic_write(mm, p, file_format="gmsh22", binary=False)
        else:
            _atomic_write(m.to_meshio(), p)
        out.append(p)
    return out


def write_volume(v: VolumeMesh, stem: Path, formats=("msh", "vtu")) -> list[Path]:
    """Write the tet mesh (with region ids) and its boundary groups as triangle blocks.

    In the .msh file the physical tags are region id + 1 for tetrahedra and
    100 + k for the k-th boundary group (in ``v.surfaces`` order).
    """
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    out = []
    names = list(v.surfaces)
    for fmt in formats:
        p = stem.with_suffix("." + fmt)
        if fmt == "msh":
            cells = [("tetra", v.tets)] + [("triangle", v.surfaces[n]) for n in names]
            ids = [v.region + 1] + [np.full(len(v.surfaces[n]), 100 + k) for k, n in enumerate(names)]
            mm = _gmsh_tags(meshio.Mesh(v.points, cells), ids)
            mm.field_data = {n: np.array([100 + k, 2]) for k, n in enumerate(names)}
            mm.field_data.update({name: np.array([rid + 1, 3]) for rid, name in v.region_names.items()})
            _atomic_write(mm, p, file_format="gmsh22", binary=False)
        else:
            _atomic_write(v.to_meshio(), p)
        out.append(p)
    return out
