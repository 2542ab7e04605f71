"""studsim: football studs in artificial turf, DEM infill + FEM studs, after the thesis of
J. Rittenhouse (WMU 2018).

The application package: the command line (:mod:`studsim.cli`), the case config
(:mod:`studsim.config`, defaults in ``defaults.toml``), the one run entry point
(:func:`run`, :mod:`studsim.runner`), the studies (:mod:`studsim.studies`) and the
outputs (:mod:`studsim.io`).  The physics lives in the libraries beside it:
:mod:`geometry`, :mod:`dem`, :mod:`fem` and :mod:`coupling`.

    >>> import studsim
    >>> r = studsim.run("cases/infill-rotation", overrides={"solver.seed": 2}, out="runs/seed2")
    >>> r.summary["average_torque_Nmm"], r.table()["torque_z_Nmm"]
"""
from .version import __version__  # noqa: F401


def run(case, overrides=None, out=None, **kw):
    """Run a case; see :func:`studsim.runner.run`."""
    from .runner import run as _run
    return _run(case, overrides, out, **kw)


def _take_doc(wrapper, module: str, name: str):
    """``help(studsim.run)`` shows the full docstring of the function it calls."""
    import importlib
    try:
        wrapper.__doc__ = getattr(importlib.import_module(module, __name__), name).__doc__
    except Exception:  # pragma: no cover - the short docstring stays
        pass


def load_run(folder):
    """A finished run's :class:`studsim.runner.Result`."""
    from .runner import load_run as _load
    return _load(folder)


def table(folders) -> dict:
    """A table of finished runs (a dict of columns: ``pandas.DataFrame(studsim.table(folders))``):
    the run folder, the config keys that differ between the runs, every scalar of their
    summaries; see :func:`studsim.tables.table`."""
    from .tables import table as _table
    return _table(folders)


def ensemble(case, overrides=None, seeds=(1, 2, 3, 4, 5), out=None, **kw):
    """Run a case once per seed and return the :class:`studsim.studies.ensemble.Ensemble`
    (``stats``: mean, sd, se, n and the per-seed values of every metric)."""
    from .studies.ensemble import run_ensemble
    return run_ensemble(case, overrides, seeds, out, **kw)


def compare(a, b, metrics=None) -> dict:
    """The difference of two ensembles' means with its standard error (folders or ``stats``)."""
    from .studies.ensemble import compare as _compare
    return _compare(a, b, metrics)


_take_doc(run, ".runner", "run")

__all__ = ["run", "load_run", "table", "ensemble", "compare", "__version__"]
