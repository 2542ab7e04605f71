"""Parameter sweeps on Dask distributed: ``studsim sweep studies/<name>/sweep.toml``.

A sweep is many independent case runs.  Each run is one task on ``dask.distributed``
(a ``LocalCluster`` of worker processes by default, an existing scheduler when an address
is given, so the same sweep scales to a cluster without code changes).

The sweep file (TOML; paths relative to it)::

    description = "..."
    base = "../../cases/infill-rotation"     # the case every run starts from
    seeds = [1, 2, 3]               # or: repeats = 10  (seeds 1..10)
    set = ["protocol.fast=true"]    # overrides common to every run (as --set)
    analysis = "shapes"             # shapes | calibration | particle-size | independence | grain-size | table
    order = "seed"                  # seed: every configuration at the first seed, then the next;
                                    # listed: each variant's seeds in the order listed (cheap ones first)
    archive = "results"             # optional: a folder (kept in version control) that keeps each finished
                                    # run's summary, so that a fresh clone resumes without the outputs
    reuse = ["../grain-size"]       # optional (needs archive): sweeps whose archived runs stand for this
                                    # one's where the seed and the resolved configuration are the same

    [grid]                          # the cartesian product of these values (TOML values)
    "studs.shape" = ["round", "square"]

    [[variant]]                     # optional named variants: each its own base and/or set
    name = "rotation"
    base = "../../cases/infill-rotation"
    set = ["protocol.rotation_deg=30"]

    [calibration]                   # analysis = "calibration" (grid over the infill density)
    target_average_torque_Nmm = 127.0
    target_maximum_torque_Nmm = 250.0

Runs are variants x grid x seeds.  Each writes its own case output under
``OUT/runs/<run id>/`` (the rigid or coupled case outputs, atomic as any run).  After every
finished run the table is rewritten (atomically): ``OUT/sweep.csv`` (one row per run:
variant, parameters, seed, status, error, the summary metrics) and ``OUT/sweep.json`` (the
rows and the analysis), with figures (``sweep.png``; per analysis, see below).

Resumable: a run whose folder holds a ``summary.json`` and a ``sweep_run.json`` with the
same parameters is not run again (nor one whose two files are in the sweep's ``archive``
folder: a long study spread over machines or clones keeps its finished runs there, a few kB
each, and commits them), and a run that was killed part-way continues from its
last checkpoint (``<run>.partial/checkpoint.npz``, written every
``record.checkpoint_interval_s``) when that was written with the same configuration
(its row says ``resumed``); a checkpoint that is damaged or does not fit is dropped and the
run started afresh (its row says why, under ``restarted``).  A run that fails (a bad override, an exception in
the run, a worker that died) is recorded with its error (``status = failed``) and the
others go on; the next start retries it.  Progress: one bar of runs, with done, running
and failed counts and an ETA.

Analyses:

- ``shapes``: per variant (protocol) and stud shape, mean and standard deviation of the
  average and maximum torque or force over the seeds, percent difference to round, the
  ranking (``shapes_<variant>.png``, the thesis's Figs 4.5-4.10, 4.16, 4.17).
- ``calibration``: the thesis's two-density calibration (App. D) from the seed means
  (``calibration.png``; as ``studsim calibrate``, each evaluation a task).
- ``particle-size``: torque and wall time against the sphere radius, with a power-law fit
  of wall time and its extrapolation to the radii not run (``particle_size.png``).
- ``grain-size``: one variant per grain set; per set the torques, the start torque and the
  fraction of runs that start jammed, a pinch measure, the seed spread and the cost, against
  the grain sets' median diameter (:mod:`studsim.studies.grain_size`; ``grain_size.md``,
  ``grain_size.png``).
- ``independence``: each value of one grid key as an ensemble against a reference value,
  with the differences and their standard errors, and the cheapest value that stays within
  2 SE (:mod:`studsim.studies.independence`; ``independence.md``, ``independence_<variant>.png``).
"""
from __future__ import annotations

import itertools
import json
import math
import os
import threading
import time
from pathlib import Path

from ..config import load_case, read_toml, toml_value
from ..errors import UserError, stop_in_chain
from ..io.outputs import atomic_write_json, atomic_write_text
from ..io.progress import Progress, describe_progress, read_progress
from ..io.rundir import staging_of
from .rows import mean_std, metric_key

#: a sweep file's ``analysis`` -> the module that analyses its runs (None: the generic table).
#: Each such module has ``analyse_sweep(sw, rows, out) -> dict`` and ``RESULT_KEY`` (its place in
#: sweep.json's ``analysis``); optionally ``check_sweep(path, data, grid)`` (its requirements of
#: the sweep file, checked on loading; what it returns is kept as ``sw[SWEEP_TABLE]``) and
#: ``SWEEP_TABLE`` (the name of its own table in the sweep file).  A new study registers here;
#: the machinery below knows no study by name.
ANALYSES = {"table": None, "shapes": ".shapes", "calibration": ".calibrate", "particle-size": ".particle_size",
            "independence": ".independence", "grain-size": ".grain_size"}
SWEEP_KEYS = {"description", "base", "seeds", "repeats", "set", "analysis", "grid", "variant", "archive", "order",
              "reuse"}
ORDERS = ("seed", "listed")
MAX_SWEEP_RUNS = 10000  # as an ensemble's seeds (studies/ensemble.py)
ARCHIVED = ("summary.json", "sweep_run.json")  # what the archive keeps of a finished run
VARIANT_KEYS = {"name", "base", "set"}
METRICS = ("kind", "shape", "push_direction", "average_torque_Nmm", "maximum_torque_Nmm", "average_force_N",
           "maximum_force_N", "average_until_s", "time_of_maximum_s", "start_torque_Nmm", "initial_slope_Nmm_per_s",
           "descending_slope_Nmm_per_s", "angle_of_maximum_deg", "initial_slope_Nmm_per_deg",
           "descending_slope_Nmm_per_deg", "torque_drift_second_half_Nmm", "lowering_final_force_up_N", "lowering_end_force_up_N", "inertial_number", "bed_packing_fraction",
           "bed_top_m", "pinched_spheres", "pinch_max_overlap_fraction", "spheres", "spheres_lost",
           "packing_fraction", "steps", "simulated_s", "wall_time_s", "threads")

# a coupled run's figures (``summary["coupling"]``, :meth:`coupling.staggered.StaggeredDriver.finish`) as
# the table's columns: the largest and the mean tip deflection [mm] (the stud's give), the largest force
# [N] and moment about the axis [N mm] on the foot proxy's top (the load into the leg), how often the
# explicit scheme fell back and how many coupling steps ran implicitly
COUPLED_METRICS = {"max_tip_deflection_mm": "max_tip_deflection_mm",
                   "average_tip_deflection_mm": "average_tip_deflection_mm",
                   "max_foot_force_N": "max_foot_force_N", "max_foot_moment_z_Nmm": "max_foot_moment_z_Nmm",
                   "fallbacks": "coupling_fallbacks", "implicit_steps": "coupling_implicit_steps"}

# ------------------------------------------------------------------ the sweep file
def analysis_module(name: str):
    """The module of analysis ``name`` (:data:`ANALYSES`), or None for the generic table."""
    import importlib
    mod = ANALYSES[name]
    return None if mod is None else importlib.import_module(mod, __package__)


def _sweep_tables() -> set:
    """The study tables a sweep file may hold (each analysis module's ``SWEEP_TABLE``)."""
    mods = [analysis_module(a) for a in ANALYSES]
    return {m.SWEEP_TABLE for m in mods if m is not None and hasattr(m, "SWEEP_TABLE")}


def _sets(src, key, v):
    if v is None:
        return []
    if isinstance(v, dict):
        return [f"{k}={toml_value(x)}" for k, x in v.items()]
    if not isinstance(v, list) or not all(isinstance(x, str) and "=" in x for x in v):
        raise UserError(f"{src}: '{key}' = {v!r}: expected a list of \"key=value\" strings or a table")
    return list(v)


def load_sweep(path: str | Path) -> dict:
    """Parse and check a sweep file; the list of runs (variant, grid point, seed) included."""
    path = Path(path)
    if not path.exists() and "cases" in path.parts:
        # the studies' sweeps lived in cases/ beside the runnable cases; they are in studies/ now
        i = len(path.parts) - 1 - path.parts[::-1].index("cases")
        moved = Path(*path.parts[:i], "studies", *path.parts[i + 1:])
        if moved.exists():
            raise UserError(f"{path}: the studies' sweeps moved from cases/ to studies/: this one is {moved}")
    if path.is_dir():
        path = path / "sweep.toml"
    data = read_toml(path, "sweep file")
    known = SWEEP_KEYS | _sweep_tables()
    for k in data:
        if k not in known:
            raise UserError(f"{path}: unknown key '{k}' (known: {', '.join(sorted(known))})")
    analysis = data.get("analysis", "table")
    if analysis not in ANALYSES:
        raise UserError(f"{path}: 'analysis' = {analysis!r}: expected one of {', '.join(ANALYSES)}")
    if "seeds" in data and "repeats" in data:
        raise UserError(f"{path}: give 'seeds' or 'repeats', not both")
    if "repeats" in data:
        n = data["repeats"]
        if not isinstance(n, int) or n < 1:
            raise UserError(f"{path}: 'repeats' = {n!r}: must be a positive integer")
        seeds = list(range(1, n + 1))
    else:
        seeds = data.get("seeds", [1])
        if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) for s in seeds):
            raise UserError(f"{path}: 'seeds' = {seeds!r}: must be a list of integers")
        if len(set(seeds)) != len(seeds):
            raise UserError(f"{path}: 'seeds' = {seeds!r}: repeated seed")
    grid = data.get("grid", {})
    if not isinstance(grid, dict):
        raise UserError(f"{path}: 'grid' must be a table of key = [values]")
    for k, v in grid.items():
        if not isinstance(v, list) or not v:
            raise UserError(f"{path}: 'grid.{k}' = {v!r}: must be a non-empty list of values")
    common = _sets(path, "set", data.get("set"))
    base = data.get("base")
    variants = data.get("variant", [])
    if not isinstance(variants, list):
        raise UserError(f"{path}: 'variant' must be an array of tables ([[variant]])")
    if not variants:
        if base is None:
            raise UserError(f"{path}: 'base' missing: the case the runs start from")
        variants = [{"name": "", "base": base}]
    out_variants = []
    names = set()
    for i, v in enumerate(variants):
        for k in v:
            if k not in VARIANT_KEYS:
                raise UserError(f"{path}: unknown key 'variant[{i}].{k}' (known: {', '.join(sorted(VARIANT_KEYS))})")
        name = str(v.get("name", f"v{i}"))
        if name in names:
            raise UserError(f"{path}: 'variant[{i}].name' = {name!r}: repeated")
        names.add(name)
        b = v.get("base", base)
        if b is None:
            raise UserError(f"{path}: 'variant[{i}].base' missing and no top-level 'base'")
        bpath = (path.parent / b).resolve()
        if not (bpath / "case.toml").exists() and not bpath.is_file():
            raise UserError(f"{path}: 'base' = {b!r}: no case.toml at {bpath}")
        out_variants.append({"name": name, "base": str(bpath), "base_rel": os.path.relpath(bpath, path.parent),
                             "set": _sets(path, f"variant[{i}].set", v.get("set"))})
    mod = analysis_module(analysis)
    study = {}  # what the analysis's own check of the sweep file keeps (its table's settings)
    if mod is not None and hasattr(mod, "check_sweep"):
        kept = mod.check_sweep(path, data, grid)
        if hasattr(mod, "SWEEP_TABLE"):
            study[mod.SWEEP_TABLE] = kept
    order = data.get("order", "seed")
    if order not in ORDERS:
        raise UserError(f"{path}: 'order' = {order!r}: expected one of {', '.join(ORDERS)}")
    archive = data.get("archive")
    if archive is not None:
        if not isinstance(archive, str) or not archive.strip():
            raise UserError(f"{path}: 'archive' = {archive!r}: expected a folder name (relative to the sweep file)")
        archive = (path.parent / archive).resolve()
        if archive.exists() and not archive.is_dir():
            raise UserError(f"{path}: 'archive' = {data['archive']!r}: {archive} is not a folder")
    reuse = data.get("reuse", [])
    if not (isinstance(reuse, list) and all(isinstance(x, str) and x.strip() for x in reuse)):
        raise UserError(f"{path}: 'reuse' = {reuse!r}: expected a list of sweep folders (relative to the sweep file)")
    if reuse and archive is None:
        raise UserError(f"{path}: 'reuse' = {reuse!r} needs 'archive' (the reused runs are copied into it)")
    reuse_files = []
    for x in reuse:
        f = (path.parent / x).resolve()
        f = f / "sweep.toml" if f.is_dir() else f
        if not f.is_file():
            raise UserError(f"{path}: 'reuse' = {x!r}: no sweep file at {f}")
        reuse_files.append(f)
    keys = list(grid)
    n_runs = len(out_variants) * math.prod(len(grid[k]) for k in keys) * len(seeds)
    if n_runs > MAX_SWEEP_RUNS:
        raise UserError(f"{path}: {n_runs} runs ({len(out_variants)} variant(s) x {math.prod(len(grid[k]) for k in keys)} "
                        f"grid point(s) x {len(seeds)} seed(s)); more than {MAX_SWEEP_RUNS} runs is a typo, not a study")
    runs = []
    for v in out_variants:
        for combo in itertools.product(*[grid[k] for k in keys]):
            params = dict(zip(keys, combo))
            for seed in seeds:
                rid = "__".join([x for x in [v["name"]] if x] + [f"{k.split('.')[-1]}={_short(val)}"
                                                                  for k, val in params.items()] + [f"seed{seed}"])
                sets = [*common, *v["set"], *[f"{k}={toml_value(val)}" for k, val in params.items()],
                        f"solver.seed={seed}"]
                runs.append({"run_id": rid, "variant": v["name"], "base": v["base"], "base_rel": v["base_rel"],
                             "params": params, "seed": seed, "sets": sets})
    ids = [r["run_id"] for r in runs]
    for rid in ids:
        # each run is a folder under runs/ and the archive: one plain name, never a path out of them
        if "/" in rid or "\\" in rid or "\0" in rid or rid.startswith("."):
            raise UserError(f"{path}: run name {rid!r} (from a variant name or grid value) is not a plain folder name: "
                            "no '/', '\\' or leading '.'")
    if len(set(ids)) != len(ids):
        raise UserError(f"{path}: two runs get the same name; give the grid values distinct short forms")
    return {"path": path, "description": data.get("description", ""), "analysis": analysis, "grid_keys": keys,
            "seeds": seeds, "variants": out_variants, "runs": runs, **study,
            "archive": archive, "order": order, "reuse": reuse_files}


def _short(v):
    if isinstance(v, float):
        return f"{v:g}"
    return str(v).replace("/", "_").replace(" ", "")


# ------------------------------------------------------------------ one run (a Dask task)
def run_one(run: dict, out_dir: str, threads: int) -> dict:
    """Run one case of the sweep into ``out_dir``; returns its table row (a failure is a row; only
    a stop, Ctrl-C or SIGTERM, raises: it stops the sweep, and the run keeps its checkpoint)."""
    t0 = time.perf_counter()
    row = _row_head(run)
    try:
        from ..runner import resolve
        from ..runner import run as run_case
        sets = list(run["sets"])
        cfg, _ = resolve(run["base"], sets)
        if cfg["solver"]["threads"] == 0:  # the sweep's share of the cores
            sets.append(f"solver.threads={int(threads)}")
            cfg, _ = resolve(run["base"], sets)
        out = Path(out_dir)
        if _can_resume(out, cfg):
            # a killed sweep: this run left a checkpoint with the same configuration
            row["resumed"] = True
            try:
                summary = run_case(run["base"], sets, out, resume=True, progress=False).summary
            except UserError as e:  # a damaged checkpoint, or one that does not fit after all: start again
                row["resumed"] = False
                row["restarted"] = str(e)[:300]
                summary = run_case(run["base"], sets, out, force=True, progress=False).summary
        else:
            summary = run_case(run["base"], sets, out, force=True, progress=False).summary
        atomic_write_json(Path(out_dir) / "sweep_run.json",
                          {**_marker(run), "summary_sha256": summary_sha256(Path(out_dir) / "summary.json"),
                           "physics": physics_record(cfg)})
        row.update(status="done", error="", **summary_metrics(summary))
    except BaseException as e:  # a failing run is recorded, the sweep goes on
        stop = stop_in_chain(e)  # a stop (Ctrl-C, SIGTERM) stops the sweep: the run keeps its checkpoint
        if stop is e:
            raise
        if stop is not None:
            raise stop from None
        msg = str(e).splitlines()[0] if str(e) else ""
        row.update(status="failed", error=f"{type(e).__name__}: {msg}"[:500])
    row["task_s"] = time.perf_counter() - t0
    return row


def next_run(queue: list, running_keys, key_of, cached) -> int:
    """The index in ``queue`` of the run to start next: the first whose bed (``key_of(run)``,
    None for none) no running run is building (``running_keys``: the running runs' bed keys;
    ``cached(key)``: the bed is in the cache already), else the first.  Two runs that need one
    bed wait for each other (:mod:`studsim.bed_cache` holds a lock while one builds it), so
    starting the second beside the first would idle a core; a run on another bed keeps it
    busy, and the order stays seed by seed but for that swap."""
    building = {k for k in running_keys if k is not None and not cached(k)}
    for i, r in enumerate(queue):
        if key_of(r) not in building:
            return i
    return 0


def _bed_key(run: dict) -> str | None:
    """The bed cache's key of a run's bed (:func:`studsim.bed_cache.key`), None where it has no
    cached bed (the cache off, a repose heap) or its configuration does not resolve here."""
    from .. import bed_cache
    from ..runner import resolve
    try:
        cfg, case_path = resolve(run["base"], list(run["sets"]))
        if not bed_cache.enabled(cfg) or cfg["protocol"]["kind"] == "angle-of-repose":
            return None
        return bed_cache.key(cfg, Path(case_path).parent if case_path else None)
    except Exception:  # the run reports its own error when it runs
        return None


def _can_resume(out: Path, cfg: dict) -> bool:
    """Whether the run into ``out`` left a checkpoint (``<out>.partial/``) written with this
    very configuration."""
    from ..config import to_toml
    staging = staging_of(out)
    try:
        return (staging / "checkpoint.npz").is_file() and \
            (staging / "config.resolved.toml").read_text() == to_toml(cfg)
    except OSError:
        return False


def summary_metrics(summary: dict) -> dict:
    """A run's table columns from its ``summary.json``: the METRICS, the angle of repose of a
    funnel run, the grain set's median diameter and smallest radius [mm], and the fibre
    node-substeps of a run with flexible grass (the free nodes, tufts x segments, x the fibre
    sub-steps a step x the steps: the grass's share of the work, which particle-steps do not
    count), and a coupled run's :data:`COUPLED_METRICS`."""
    m = {k: summary.get(k) for k in METRICS}
    gr = summary.get("grass") or {}
    if gr.get("tufts") and gr.get("segments_per_tuft") and gr.get("substeps_per_step") and summary.get("steps"):
        m["fibre_node_substeps"] = (float(gr["tufts"]) * float(gr["segments_per_tuft"])
                                    * float(gr["substeps_per_step"]) * float(summary["steps"]))
    cp = summary.get("coupling") or {}
    for src, col in COUPLED_METRICS.items():  # a coupled run's own figures: the stud's give, the foot's load
        if cp.get(src) is not None:
            m[col] = cp[src]
    if "angle_of_repose_deg" in summary:
        m["angle_of_repose_deg"] = summary["angle_of_repose_deg"]
    low = ((summary.get("motion") or {}).get("phases") or {}).get("lower") or {}
    if low.get("depth_m") is not None and summary.get("bed_top_m") is not None:
        # where the lowering left the tips: below the levelled top, and above the floor (the
        # bed's depth under them)
        m["bed_top_mm"] = summary["bed_top_m"] * 1e3
        m["tip_depth_mm"] = low["depth_m"] * 1e3
        m["tip_above_floor_mm"] = (summary["bed_top_m"] - low["depth_m"]) * 1e3
    g = summary.get("grains") or {}
    if g.get("d50_m") is not None:
        m["grain_d50_mm"] = g["d50_m"] * 1e3
        m["grain_r_min_mm"] = g["radius_min_m"] * 1e3
        m["grain_distribution"] = g.get("distribution")
    return m


def _marker(run):
    return {"run_id": run["run_id"], "variant": run["variant"], "base": run["base"], "base_rel": run.get("base_rel"),
            "params": run["params"], "seed": run["seed"], "sets": run["sets"]}


def summary_sha256(path: Path) -> str:
    """SHA-256 of a run's summary.json as written: the sweep marker's check that the summary
    an archive or a run folder holds is the one the run wrote."""
    import hashlib
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def physics_record(cfg: dict) -> dict:
    """The run's physics as a flat {dotted key: value} (:func:`physics_of`, without
    ``solver.threads``: a run is the same to the bit on any thread count), kept in its sweep
    marker so that a later start can tell whether the base case still resolves to it."""
    from ..tables import flatten
    out = flatten(physics_of(cfg))
    out.pop("solver.threads", None)
    for k, v in out.items():  # a file by its content: the same run in another clone has another path
        if k.endswith("_file") and v and Path(v).is_file():
            out[k] = "sha256:" + summary_sha256(Path(v))
    return json.loads(json.dumps(out, default=str))  # as the marker's JSON reads it back


def physics_changes(recorded: dict, cfg: dict) -> list[str]:
    """The keys whose value in ``cfg`` differs from a marker's :func:`physics_record`.  A key the
    record lacks is one added to the defaults since the run; it is not a change (a new key's
    default keeps the behaviour from before it)."""
    now = physics_record(cfg)
    return [k for k, v in now.items() if k in recorded and recorded[k] != v]


def _row_head(run):
    return {"run_id": run["run_id"], "variant": run["variant"], **run["params"], "seed": run["seed"]}


def finished_row(run: dict, out_dir: Path):
    """The row of a run that finished in an earlier start, or None (not run, or other parameters)."""
    s, m = out_dir / "summary.json", out_dir / "sweep_run.json"
    if not (s.exists() and m.exists()):
        return None
    try:
        marker = json.loads(m.read_text())
        summary = json.loads(s.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    want = marker.get("summary_sha256")
    if want is not None and summary_sha256(s) != want:
        # edited or damaged since the run wrote it: not a finished run's result; it runs again
        from ..io.log import logger
        logger.warning(f"{s}: not the summary its run wrote (its SHA-256 does not match {m.name}); running it again")
        return None
    # the base case as the sweep file names it: the same run in another clone of the project
    # (another absolute path) is still the same run
    if marker.get("sets") != run["sets"] or (marker.get("base") != run["base"]
                                             and (marker.get("base_rel") is None
                                                  or marker.get("base_rel") != run.get("base_rel"))):
        return None
    if marker.get("physics") is not None:
        # the base case edited since (a density, a grain size): the run is not this configuration's
        try:
            changed = physics_changes(marker["physics"], load_case(run["base"], run["sets"])[0])
        except UserError:
            changed = None  # the run's own check refuses it when it runs
        if changed:
            from ..io.log import logger
            logger.warning(f"{out_dir}: run with other physics than {run['base']} now gives (" + ", ".join(
                f"{k} = {marker['physics'][k]!r}" for k in changed[:3]) + (", ..." if len(changed) > 3 else "")
                + "): running it again")
            return None
    row = _row_head(run)
    row.update(status="done", error="", **summary_metrics(summary))
    if row.get("start_torque_Nmm") is None and summary.get("kind") == "rotation":
        row["start_torque_Nmm"] = start_torque_from_timeseries(out_dir)
    row["task_s"] = 0.0
    return row


#: record keys that choose which extra files a run writes, not its physics nor its summary's figures
#: (the engine's results do not depend on them: a field frame ends a chunk, and a run is the same
#: to the bit in any chunking): a run that differs from another only in them is the same run
OUTPUT_ONLY_KEYS = ("field_interval_s", "contact_network", "checkpoint_interval_s", "plots")


def physics_of(cfg: dict) -> dict:
    """``cfg`` without :data:`OUTPUT_ONLY_KEYS` (what decides whether two runs are the same run)."""
    return {**cfg, "record": {k: v for k, v in cfg["record"].items() if k not in OUTPUT_ONLY_KEYS}}


def _reuse(run: dict, sw: dict, log=print, copy: bool = True):
    """The row of ``run`` taken from the archive of a sweep in ``reuse``: a finished run there
    with the same seed and the same resolved configuration but for the :data:`OUTPUT_ONLY_KEYS`
    (the same run, under another name, with a value the base case already has, or with other
    field frames), copied into this sweep's archive with its source in
    the marker's ``archived_from``; None when there is none.  ``copy`` False: nothing is
    written, and the source's own row says that there is one."""
    cfg = None
    for f in sw["reuse"]:
        other = load_sweep(f)
        for src in other["runs"]:
            if src["seed"] != run["seed"] or other["archive"] is None:
                continue
            d = other["archive"] / src["run_id"]
            if finished_row(src, d) is None:
                continue
            if cfg is None:
                cfg = physics_of(load_case(run["base"], run["sets"])[0])
            if physics_of(load_case(src["base"], src["sets"])[0]) != cfg:
                continue
            if not copy:
                return finished_row(src, d)
            dest = sw["archive"] / run["run_id"]
            dest.mkdir(parents=True, exist_ok=True)
            atomic_write_text(dest / "summary.json", (d / "summary.json").read_text())
            rel = os.path.relpath(d, sw["path"].parent)
            src_marker = json.loads((d / "sweep_run.json").read_text()) if (d / "sweep_run.json").is_file() else {}
            atomic_write_text(dest / "sweep_run.json", json.dumps(
                {**_marker(run), "archived_from": f"{rel} (the same resolved configuration)",
                 **{k: src_marker[k] for k in ("summary_sha256", "physics") if k in src_marker}},
                indent=2) + "\n")
            log(f"{run['run_id']}: reused from {rel}")
            return finished_row(run, dest)
    return None


def _archive_copy_is_ours(dest: Path) -> bool:
    """Whether the archive folder ``dest`` may be written: absent or empty, or an archive copy
    (nothing but :data:`ARCHIVED` files, its ``sweep_run.json`` naming the run that folder is
    named after; a damaged or edited copy of it is still the sweep's to replace)."""
    if not os.path.lexists(dest):
        return True
    if dest.is_symlink() or not dest.is_dir():
        return False
    names = {p.name for p in dest.iterdir()}
    if not names:
        return True
    if not names <= set(ARCHIVED) | {f"{n}.tmp" for n in ARCHIVED} or "sweep_run.json" not in names:
        return False
    try:
        return json.loads((dest / "sweep_run.json").read_text()).get("run_id") == dest.name
    except (OSError, ValueError, AttributeError):
        return True  # a truncated marker beside only the archive's own files: a damaged copy of its own


def archive_run(run_dir: Path, dest: Path) -> bool:
    """Copy a finished run's summary and sweep marker into the sweep's archive folder (atomic
    writes: a kill leaves the old copy or the new one).  A folder there that is not provably an
    archive copy (a user's folder of that name, a summary.json without its sweep marker) is
    left as it is, with a warning: returns False."""
    if not _archive_copy_is_ours(dest):
        from ..io.log import logger
        logger.warning(f"{dest}: not an archive copy studsim wrote (files of its own, or no sweep_run.json naming "
                       f"{dest.name}); left as it is, and the run is not archived there")
        return False
    dest.mkdir(parents=True, exist_ok=True)
    for name in ARCHIVED:
        atomic_write_text(dest / name, (Path(run_dir) / name).read_text())
    return True


def start_torque_from_timeseries(out_dir: Path):
    """The torque on the studs at the start of a rotation run's rotation [N·mm]: the filtered
    resisting torque of the first row of its last phase in ``timeseries.csv`` (what
    ``start_torque_Nmm`` holds in the summaries; for runs whose summary lacks the key); None
    without one."""
    import numpy as np
    try:
        ts = np.genfromtxt(Path(out_dir) / "timeseries.csv", delimiter=",", names=True)
        rot = ts[ts["phase"] == ts["phase"].max()]
        col = "resisting_torque_filtered_Nmm" if "resisting_torque_filtered_Nmm" in ts.dtype.names else \
            "resisting_filtered"  # runs written before the unit-named columns
        return float(rot[col][0])
    except (OSError, ValueError, IndexError):
        return None


# ------------------------------------------------------------------ the sweep
def plan_sweep(sweep_file, out=None, workers=None, threads_per_run=None, force=False) -> dict:
    """What a sweep would run and cost, without running or writing anything (``studsim sweep
    --dry-run``): the runs not finished yet (in its output, its archive or a reused study's),
    each run's preflight prediction (:func:`studsim.runner.plan`, with the sweep's threads per
    run), and the totals: {"runs", "finished", "todo": [(run id, plan)], "particle_steps",
    "core_s" (the predicted wall times summed, where known), "unpredicted" (runs without a
    rate), "workers", "wall_s" (core_s over the workers: the runs spread evenly)}."""
    from ..runner import plan
    sw = load_sweep(sweep_file)
    out = Path(os.path.abspath(out)) if out else sw["path"].parent / "output"
    check_configs(sw)
    ncpu = os.cpu_count() or 1
    n_workers = int(workers) if workers else ncpu
    tpr = int(threads_per_run) if threads_per_run else max(1, ncpu // n_workers)
    todo, finished = [], 0
    for r in sw["runs"]:
        if _done_row(r, sw, out, force, log=print, write=False) is not None:
            finished += 1
            continue
        sets = list(r["sets"])
        if load_case(r["base"], sets)[0]["solver"]["threads"] == 0:  # the sweep's share, as run_one sets it
            sets.append(f"solver.threads={tpr}")
        todo.append((r["run_id"], plan(r["base"], sets)))
    known = [p["wall_s"] for _, p in todo if p["wall_s"] is not None]
    core_s = float(sum(known))
    n_workers = max(1, min(n_workers, len(todo))) if todo else n_workers
    return {"runs": len(sw["runs"]), "finished": finished, "todo": todo,
            "particle_steps": float(sum(p["particle_steps"] for _, p in todo)), "core_s": core_s,
            "unpredicted": len(todo) - len(known), "workers": n_workers, "threads_per_run": tpr,
            "wall_s": core_s / n_workers}


def run_sweep(sweep_file, out=None, scheduler=None, workers=None, threads_per_run=None, force=False,
              progress=True, limit=None, log=print) -> dict:
    """Run (or resume) a sweep; returns {"rows", "analysis", "ran"} (``ran``: run ids run now).

    ``limit``: run at most this many new runs, then stop as if interrupted (for tests and
    for slicing a long sweep)."""
    sw = load_sweep(sweep_file)
    out = Path(os.path.abspath(out)) if out else sw["path"].parent / "output"
    from ..io.rundir import RunLock
    check_configs(sw)
    claim_sweep_folder(out, sw["path"])
    lock = RunLock(out).acquire()  # one sweep at a time per folder (a second is refused, naming the first)
    try:
        return _run_sweep(sw, out, scheduler, workers, threads_per_run, force, progress, limit, log)
    finally:
        lock.release()


#: the file that makes a folder a sweep's own
SWEEP_MARKER = ".studsim-sweep.json"
_SWEEP_FILE_SUFFIXES = (".csv", ".json", ".md", ".png", ".tmp")


def claim_sweep_folder(out: Path, sweep_path: Path):
    """Make ``out`` the sweep's folder, or refuse it: it must be absent, empty, a sweep's folder
    (its marker :data:`SWEEP_MARKER`), or an older version's sweep folder (a ``runs/`` folder
    beside only the tables and figures a sweep writes).  A folder of the user's, even one that
    holds a ``sweep.csv``, is refused before anything is written, naming what is there."""
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise UserError(f"{out}: is not a folder; choose another --out")
    entries = sorted(out.iterdir()) if out.is_dir() else []
    mark = out / SWEEP_MARKER
    if entries:
        try:
            m = json.loads(mark.read_text()) if mark.is_file() else None
        except (OSError, ValueError):
            m = None
        ours = isinstance(m, dict) and m.get("tool") == "studsim" and m.get("kind") == "sweep"
        legacy = (out / "runs").is_dir() and all(
            (e.is_dir() and not e.is_symlink() and e.name == "runs")
            or (e.is_file() and e.name.endswith(_SWEEP_FILE_SUFFIXES)) for e in entries)
        if not (ours or legacy):
            names = [e.name + ("/" if e.is_dir() else "") for e in entries]
            listing = ", ".join(names[:4]) + (f" and {len(names) - 4} more" if len(names) > 4 else "")
            raise UserError(f"{out}: holds files that studsim did not write ({listing}); choose a new or empty "
                            "folder as the sweep's --out")
        if ours:
            return
    try:
        (out / "runs").mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"{out}: cannot create the folder ({e.strerror})") from None
    atomic_write_json(mark, {"tool": "studsim", "kind": "sweep", "sweep": str(sweep_path),
                             "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")})


def check_configs(sw):
    """Every run's configuration, checked before the sweep takes its folder: a bad override (a
    grid value, a variant's ``set``) is bad input, refused in one line naming the run, the key
    and the value, before any run starts.  (A run that fails while it runs is recorded in
    ``sweep.csv`` and the others go on.)"""
    first, n_bad = None, 0
    for r in sw["runs"]:
        try:
            load_case(r["base"], r["sets"])
        except UserError as e:
            n_bad += 1
            first = first or (r, e)
    if first is not None:
        r, e = first
        raise UserError(f"{sw['path']}: run {r['run_id']}: {e}"
                        + (f" ({n_bad - 1} more run(s) refused likewise)" if n_bad > 1 else "") + "; no run was started")


def _done_row(r, sw, out, force, log, write: bool = True):
    """The row of a run finished before (in the sweep's output, its archive, or a reused
    study's archive), None when it has to run; ``write``: repair the archive's copy and copy a
    reused run in (False: look only, as the dry run does)."""
    if force:
        return None
    d = out / "runs" / r["run_id"]
    row = finished_row(r, d)
    if write and row is not None and sw["archive"] is not None and finished_row(r, sw["archive"] / r["run_id"]) is None:
        # the archive's copy is missing, truncated or edited while the run's own folder holds it whole
        if archive_run(d, sw["archive"] / r["run_id"]):
            log(f"{r['run_id']}: archived again from {d} (the archive's copy was missing or damaged)")
    if row is None and sw["archive"] is not None:
        row = finished_row(r, sw["archive"] / r["run_id"])
    if row is None and sw["reuse"]:
        row = _reuse(r, sw, log, copy=write)
    return row


def _run_sweep(sw, out, scheduler, workers, threads_per_run, force, progress, limit, log) -> dict:
    rows = {}
    todo = []
    for r in sw["runs"]:
        row = _done_row(r, sw, out, force, log)
        if row is not None:
            rows[r["run_id"]] = row
            continue
        todo.append(r)
    # seed by seed: every configuration at the first seed, then at the next, so that a sweep
    # stopped part-way (or cut by ``limit``) holds whole seed sets across its grid
    seeds = list(dict.fromkeys(r["seed"] for r in sw["runs"]))
    if sw["order"] == "seed":
        todo.sort(key=lambda r: seeds.index(r["seed"]))  # (stable: the listed order within a seed)
    if limit is not None:
        todo = todo[:limit]
    n_fail0 = sum(1 for x in rows.values() if x["status"] == "failed")
    log(f"{sw['path']}: {len(sw['runs'])} runs, {len(rows) - n_fail0} finished before, {n_fail0} failed "
        f"before starting, {len(todo)} to run -> {out}")
    ran = []
    if todo:
        ran = _dispatch(sw, out, todo, rows, scheduler, workers, threads_per_run, progress)
    return {"rows": _ordered(sw, rows), "analysis": write_tables(sw, out, rows), "ran": ran, "out": out}


def _dispatch(sw, out, todo, rows, scheduler, workers, threads_per_run, progress):
    from dask.distributed import Client, LocalCluster, as_completed
    ncpu = os.cpu_count() or 1
    cluster = None
    if scheduler:
        client = Client(scheduler)
        nthreads = sum(client.nthreads().values()) or 1
    else:
        n = int(workers) if workers else max(1, min(len(todo), ncpu))
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                               silence_logs=40)
        client = Client(cluster)
        nthreads = n
    tpr = int(threads_per_run) if threads_per_run else max(1, ncpu // nthreads) if not scheduler else 1
    ran = []
    bar = Progress(len(todo), progress, unit="run", smoothing=0.0)
    stop_tick = threading.Event()
    try:
        # in the order of ``todo``: no more tasks in flight than the cluster has threads, the
        # next one submitted as one finishes (Dask's priorities alone let a later task start
        # first once the first few are placed on workers)
        queue = list(todo)
        futs = {}

        running = {}  # run id -> its staging folder, while it runs
        counts = {"done": 0, "failed": 0}

        def status():
            # the running runs' own progress (their staging folders' progress files): a run can take hours
            parts = [f"{rid} {describe_progress(read_progress(st))}" for rid, st in list(running.items())]
            bar.status(f"done {counts['done'] - counts['failed']}, running {len(running)}"
                       + (f" ({'; '.join(parts)})" if parts else "") + f", failed {counts['failed']}")

        keys = {}

        def bed_key(run):
            if run["run_id"] not in keys:
                keys[run["run_id"]] = _bed_key(run)
            return keys[run["run_id"]]

        def pick():
            from .. import bed_cache
            started = [bed_key(x) for x in futs.values() if x["run_id"] in running]
            return queue.pop(next_run(queue, started, bed_key,
                                      lambda k: (bed_cache.folder() / f"bed-{k}.npz").is_file()))

        def submit():
            r = pick()
            f = client.submit(run_one, r, str(out / "runs" / r["run_id"]), tpr, key=f"run-{r['run_id']}", pure=False)
            futs[f] = r
            running[r["run_id"]] = staging_of(out / "runs" / r["run_id"])
            return f

        pending = as_completed([submit() for _ in range(min(nthreads, len(queue)))])
        status()
        threading.Thread(target=_tick, args=(status, stop_tick), daemon=True).start()
        for fut in pending:
            r = futs[fut]
            running.pop(r["run_id"], None)
            if queue:
                pending.add(submit())
            try:
                row = fut.result()
            except Exception as e:  # the worker died (killed, out of memory)
                row = {**_row_head(r), "status": "failed", "error": f"{type(e).__name__}: {e}"[:500], "task_s": 0.0}
            rows[r["run_id"]] = row
            ran.append(r["run_id"])
            if row["status"] == "done" and sw["archive"] is not None:
                archive_run(out / "runs" / r["run_id"], sw["archive"] / r["run_id"])
            counts["done"] += 1
            counts["failed"] += row["status"] == "failed"
            write_tables(sw, out, rows)
            status()
            bar.update(1)
    finally:
        stop_tick.set()
        bar.close()
        client.close()
        if cluster is not None:
            cluster.close()
    return ran


#: how often a sweep's bar reads its running runs' progress [s]
TICK_S = 5.0


def _tick(status, stop):
    while not stop.wait(TICK_S):
        try:
            status()
        except Exception:  # a status line must never end the sweep
            pass


def _ordered(sw, rows):
    return [rows[r["run_id"]] for r in sw["runs"] if r["run_id"] in rows]


def write_tables(sw, out: Path, rows: dict):
    """``out/sweep.csv``, ``out/sweep.json`` and the sweep's analysis from ``rows`` (run id ->
    row), in the sweep file's order; returns the analysis."""
    ordered = _ordered(sw, rows)
    cols = ["run_id", "variant", *sw["grid_keys"], "seed", "status", "error", *METRICS, "task_s"]
    extra = sorted({k for r in ordered for k in r} - set(cols))
    cols += extra
    lines = [",".join(cols)]
    for r in ordered:
        lines.append(",".join(_csv(r.get(c)) for c in cols))
    atomic_write_text(out / "sweep.csv", "\n".join(lines) + "\n")
    analysis = analyse(sw, ordered, out)
    atomic_write_json(out / "sweep.json", {"sweep": str(sw["path"]), "description": sw["description"],
                                           "analysis_kind": sw["analysis"], "runs": ordered,
                                           "analysis": analysis})
    return analysis


def _csv(v):
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    s = str(v)
    if any(c in s for c in ',"\n'):
        s = '"' + s.replace('"', '""') + '"'
    return s


# ------------------------------------------------------------------ analyses
def analyse(sw, rows, out: Path) -> dict:
    ok = [r for r in rows if r["status"] == "done"]
    res = {"runs": len(rows), "done": len(ok), "failed": len(rows) - len(ok)}
    if not ok:
        return res
    try:
        mod = analysis_module(sw["analysis"])
        if mod is None:
            res["groups"] = group_table(sw, ok)
        else:
            res[mod.RESULT_KEY] = mod.analyse_sweep(sw, ok, out)
    except (ValueError, ZeroDivisionError, KeyError) as e:  # too few runs yet for the analysis
        res["note"] = f"analysis incomplete: {type(e).__name__}: {e}"
    return res


def group_table(sw, rows):
    """Mean and spread over the seeds of each (variant, grid point)."""
    groups = {}
    for r in rows:
        key = (r["variant"], *[json.dumps(r.get(k)) for k in sw["grid_keys"]])
        groups.setdefault(key, []).append(r)
    out = []
    for key, rs in groups.items():
        mk = metric_key(rs)
        g = {"variant": key[0], **{k: rs[0].get(k) for k in sw["grid_keys"]}, "n": len(rs)}
        for m in ("average", "maximum"):
            st = mean_std([r.get(f"{m}_{mk}") for r in rs])
            g[f"{m}_{mk}_mean"], g[f"{m}_{mk}_std"] = st["mean"], st["std"]
        g["wall_time_s_mean"] = mean_std([r.get("wall_time_s") for r in rs])["mean"]
        out.append(g)
    return out
