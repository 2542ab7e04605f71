"""Orchestration: case files, the command line and (later) the staggered DEM-FEM loop."""
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("studsim")
except PackageNotFoundError:  # running from a source tree without install
    __version__ = "0.0.0+src"
