"""The installed version of studsim (``studsim.__version__``), in a module of its own so that
the modules which stamp it on their outputs import it without importing the package (and
what the package imports)."""
from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as _version

try:
    __version__ = _version("studsim")
except PackageNotFoundError:  # running from a source tree without install
    __version__ = "0.0.0+src"
