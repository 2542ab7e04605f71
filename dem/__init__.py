"""Numba discrete element model of rubber infill: spheres and triangle-mesh walls."""
