"""Geometry of the stud-turf pipeline: the six studs of the thesis's Appendix A, the
reference bracket, the rigid box and the deformable stud-sole-foot assembly.

Pure builders: parameters in (SI units, z up), gmsh OCC model with named physical
groups, numpy/meshio meshes out (:mod:`geometry.mesh`).
"""
from .studs import SHAPES, HEIGHT_M, stud_dims, reference_volume_m3  # noqa: F401
from .mesh import SurfaceMesh, VolumeMesh  # noqa: F401
