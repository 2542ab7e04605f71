"""The one entry point of a run: :func:`run` resolves a case, picks what runs it and returns
a :class:`Result`.  Every caller (``studsim run``, sweeps, convergence studies, the
calibration, the validation scripts) comes through here, so a case kind is dispatched in
one place:

- ``protocol.kind = "angle-of-repose"``: the funnel test (:mod:`studsim.repose_run`);
- any other kind (rotation, push): the stud protocol (:mod:`studsim.stud_run`) with the
  stud wall of :func:`make_driver`: ``coupling.scheme = "none"`` the kinematic bracket
  (:class:`coupling.driver.KinematicDriver`), ``rigid`` / ``explicit`` / ``implicit`` the
  FEM assembly through the staggered loop (:class:`coupling.staggered.StaggeredDriver`).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .config import load_case, merge, parse_set, resolve_stud_files, validate
from .costs import describe, predict, record, workload
from .errors import UserError


@dataclass
class Result:
    """What a run left: ``summary`` (summary.json as a dict), ``out`` (the output folder),
    ``paths`` (output name -> file), and :meth:`table` (the time series)."""

    summary: dict
    out: Path
    paths: dict = field(default_factory=dict)
    _table: dict | None = field(default=None, repr=False)

    def __repr__(self) -> str:
        s = self.summary
        head = ", ".join(f"{k}={s[k]:.4g}" for k in ("average_torque_Nmm", "maximum_torque_Nmm", "average_force_N",
                                                      "maximum_force_N", "angle_of_repose_deg")
                         if isinstance(s.get(k), (int, float)))
        return f"Result({self.out}: {s.get('kind', '?')}, seed {s.get('seed', '?')}{', ' + head if head else ''})"

    def table(self) -> dict:
        """timeseries.csv as {column name: array}, units in the names (``pandas.DataFrame(r.table())``)."""
        if self._table is None:
            path = self.paths.get("timeseries.csv")
            if path is None:
                self._table = {}
            else:
                data = np.genfromtxt(path, delimiter=",", names=True, dtype=None, encoding="utf-8")
                self._table = {n: np.atleast_1d(data[n]) for n in data.dtype.names}
        return self._table


def load_run(folder) -> Result:
    """A finished run's :class:`Result` from its output folder."""
    folder = Path(folder)
    s = folder / "summary.json"
    if not s.is_file():
        raise UserError(f"{folder}: no summary.json (not a finished run folder)")
    paths = {p.name: p for p in sorted(folder.iterdir()) if p.is_file()}
    from .io.outputs import read_summary
    return Result(read_summary(s), folder, paths)


def resolve(case, overrides=None) -> tuple[dict, Path | None]:
    """(config, case file) of ``case`` (a case folder, a case.toml, or a config dict
    already resolved) with ``overrides`` ({"studs.shape": "hex"} or ["studs.shape=hex"])."""
    if isinstance(case, dict):
        cfg = merge(case, parse_set(overrides), "overrides")
        validate(cfg, "overrides")
        resolve_stud_files(cfg, None)
        return cfg, None
    return load_case(case, overrides)


def case_kind(cfg) -> str:
    """``repose`` or ``studs``: which protocol runs the case."""
    return "repose" if cfg["protocol"]["kind"] == "angle-of-repose" else "studs"


def _warn(message: str):
    from .io.log import logger
    logger.warning(message)


def make_driver(cfg, log=_warn):
    """The stud wall's driver for ``coupling.scheme``: the kinematic bracket (``none``) or the
    FEM assembly in the staggered loop (``rigid``, ``explicit``, ``implicit``).  ``log``: where
    its one-line messages go (fallbacks, the loop gain; by default the run's log, run.log, and
    the console)."""
    from geometry.builders import LayoutError, bracket_surface

    from .specs import bracket_spec
    if cfg["coupling"]["scheme"] == "none":
        from coupling.driver import KinematicDriver
        try:
            return KinematicDriver(bracket_surface(bracket_spec(cfg)))
        except LayoutError as e:
            raise UserError(f"key 'studs.layout' = {cfg['studs']['layout']}: {e}") from None
    from coupling.staggered import StaggeredDriver
    from geometry.builders import assembly_volume

    from .specs import assembly_spec, coupling_settings, fem_materials
    from .io.log import logger
    t0 = time.perf_counter()
    # a minute or two that would otherwise pass without a word: the assembly's gmsh mesh, the
    # FEM model and the studs' surface compliance (cached in ~/.cache/studsim after a first run)
    logger.info("setting up the FEM of the studs, sole and foot proxy: meshing the assembly (gmsh), then the "
                "studs' surface compliance (a minute or more the first time for a mesh; cached after)")
    vm = assembly_volume(assembly_spec(cfg))
    mesh_s = time.perf_counter() - t0
    f = cfg["fem"]
    d = StaggeredDriver(coupling_settings(cfg), vm, fem_materials(cfg), fem_order=f["order"],
                        fem_backend=f["backend"], mesh_s=mesh_s, log=log)
    logger.info(f"FEM ready: {len(vm.points)} nodes, {len(vm.tets)} tetrahedra; meshed in {mesh_s:.1f} s, model and "
                f"compliance {d.fem_setup_s:.1f} s" + (" (the compliance from the cache)" if getattr(
                    d, "compliance_cached", False) else ""))
    return d


def _plan(cfg, path) -> dict:
    """The preflight's refusals (:func:`studsim.preflight.check`), then what the run will cost
    (:func:`studsim.costs.predict`)."""
    from .preflight import check
    radii = None
    if cfg["bed"]["packing"] == "file" and cfg["protocol"]["kind"] != "angle-of-repose":
        from dem.packing import load_packing
        radii = load_packing(cfg["bed"]["packing_file"])[1]
    fig = check(cfg, str(path) if path else "overrides", radii)
    import os
    from .preflight import expected_kept_spheres
    threads = int(cfg["solver"]["threads"]) or (os.cpu_count() or 1)
    spheres = len(radii) if radii is not None else expected_kept_spheres(cfg)
    return predict(spheres, fig["steps"], threads, workload(cfg))


def plan(case, overrides=None) -> dict:
    """What ``run(case, overrides)`` would cost, without running it (``studsim run --dry-run``):
    {particle_steps, particle_steps_per_s, wall_s, basis}; bad input is refused as by run."""
    cfg, path = resolve(case, overrides)
    return _plan(cfg, path)


def run(case, overrides=None, out=None, force: bool = False, resume: bool = False, progress: bool = True,
        driver=None, stop_after_steps: int | None = None) -> Result | None:
    """Run a case and return its :class:`Result`.

    ``case``: a case folder, its case.toml, or a resolved config dict; ``overrides``: keys
    to change, as a dict ({"studs.shape": "hex", "solver.seed": 2}) or ``--set`` strings;
    ``out``: the output folder (default ``<case>/output``); ``force``: replace an earlier
    run's outputs; ``resume``: continue a killed run from its checkpoint; ``progress``: a
    progress bar.  ``driver`` (a stud wall driver made by :func:`make_driver`, to inspect
    it afterwards) and ``stop_after_steps`` (stop and leave a checkpoint, as a kill would;
    returns None) are for tests."""
    cfg, path = resolve(case, overrides)
    predicted = _plan(cfg, path)
    if out is None:
        if path is None:
            raise UserError("studsim.run: a config dict needs out=FOLDER")
        out = path.parent / "output"
    from .io.rundir import check_out
    out = check_out(out)
    if case_kind(cfg) == "repose":
        if resume:
            raise UserError(f"{path}: --resume is for the stud cases; rerun the angle-of-repose case")
        from .repose_run import run_repose
        summary = run_repose(cfg, out, path, force=force, progress=progress)
    else:
        from .stud_run import run_stud_case
        if driver is None:
            driver = make_driver(cfg)
        from .io.log import logger
        logger.info(f"this run: {describe(predicted)}")
        summary = run_stud_case(cfg, out, driver, path, force=force, resume=resume, progress=progress,
                                stop_after_steps=stop_after_steps, predicted=predicted)
        if summary is None:
            return None
        if not resume:  # a resumed run's wall time covers only part of it
            record(summary["spheres"] + summary.get("spheres_removed_at_start", 0), summary["threads"],
                   summary["cost"]["particle_steps"], summary["wall_time_s"], workload(cfg))
    return load_run(out) if (out / "summary.json").is_file() else Result(summary, out)
