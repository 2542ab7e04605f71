"""Seed ensembles: a DEM run is chaotic, so a figure worth reporting is the mean over seeds
with its standard error, and a difference between two settings is reported with the
standard error of the difference.

``studsim run CASE --seeds 1-5`` (``studsim.ensemble(case, overrides, seeds, out)``) runs the
case once per seed into ``OUT/seed<k>/`` (each a run folder; a seed already finished there
with the same configuration is read, not run again) and writes ``OUT/ensemble.json`` and
``OUT/ensemble.csv``: for every numeric metric of the summaries its mean, standard deviation
(n - 1), standard error (sd / sqrt n), n and the per-seed values, and ``OUT/ensemble.png``.
``studsim compare A B`` (:func:`compare`) states the difference of two ensembles' means
with its standard error (sqrt(se_a^2 + se_b^2)), whether it exceeds 2 SE, and Welch's t-test.
"""
from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import UserError
from ..io.log import logger
from ..io.outputs import atomic_savefig, atomic_write_json, write_csv_rows

#: summary keys that are bookkeeping, not metrics of the physics
_NOT_METRICS = {"seed", "threads", "settle_steps", "steps", "simulated_s", "spheres_lost"}
#: what the printed line of an ensemble leads with
HEADLINE = ("average_torque_Nmm", "maximum_torque_Nmm", "average_force_N", "maximum_force_N", "start_torque_Nmm",
            "lowering_end_force_up_N", "angle_of_repose_deg")


#: the most seeds an ensemble takes, and the largest seed (the generators take 32-bit seeds)
MAX_SEEDS = 10000
MAX_SEED = 2**32 - 1


def parse_seeds(text: str) -> list[int]:
    """``"1-5"``, ``"1,3,7"``, ``"1-3,8"`` -> the seeds, in order, without repeats."""
    seeds = []
    for part in str(text).split(","):
        part = part.strip()
        m = re.fullmatch(r"(\d+)(?:-(\d+))?", part)
        if not m:
            raise UserError(f"--seeds {text!r}: expected seeds such as 1-5 or 1,3,7")
        a, b = int(m.group(1)), int(m.group(2) or m.group(1))
        if b < a:
            raise UserError(f"--seeds {text!r}: the range {part} runs backwards")
        if b > MAX_SEED:
            raise UserError(f"--seeds {text!r}: seed {b} is above {MAX_SEED} (a seed is a 32-bit number)")
        if len(seeds) + (b - a + 1) > MAX_SEEDS:
            raise UserError(f"--seeds {text!r}: more than {MAX_SEEDS} seeds; an ensemble of that many runs is a "
                            "sweep (studsim sweep), which resumes and can be sliced")
        seeds.extend(range(a, b + 1))
    seeds = list(dict.fromkeys(seeds))
    if len(seeds) < 2:
        raise UserError(f"--seeds {text!r}: an ensemble needs at least 2 seeds")
    return seeds


def stats(values) -> dict:
    """mean, sd (n - 1), se, n of the finite values; the values themselves."""
    v = np.array([x for x in values if x is not None and np.isfinite(x)], dtype=float)
    n = len(v)
    sd = float(v.std(ddof=1)) if n > 1 else float("nan")
    return {"mean": float(v.mean()) if n else float("nan"), "sd": sd,
            "se": sd / math.sqrt(n) if n > 1 else float("nan"), "n": n, "values": [float(x) for x in values]}


def metric_stats(summaries: list[dict]) -> dict:
    """{metric: :func:`stats`} over every numeric top-level summary key (and ``studs.*``)."""
    keys = []
    for s in summaries:
        for k, v in s.items():
            if k not in _NOT_METRICS and isinstance(v, (int, float)) and not isinstance(v, bool) and k not in keys:
                keys.append(k)
    return {k: stats([s.get(k) if isinstance(s.get(k), (int, float)) else float("nan") for s in summaries])
            for k in keys}


@dataclass
class Ensemble:
    """What an ensemble left: ``seeds``, ``results`` (:class:`studsim.runner.Result` per seed),
    ``stats`` ({metric: mean, sd, se, n, values}), ``out``."""

    seeds: list
    results: list
    stats: dict
    out: Path
    paths: dict = field(default_factory=dict)

    def line(self) -> str:
        parts = [f"{k} = {self.stats[k]['mean']:.4g} +- {self.stats[k]['se']:.2g}" for k in HEADLINE
                 if k in self.stats and np.isfinite(self.stats[k]["mean"])][:2]
        return f"{', '.join(parts)} (mean +- SE of {len(self.seeds)} seeds)"


def _check_folder(out: Path):
    """The ensemble folder holds only its seeds' runs and its own files (nothing else is touched)."""
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: is a file, not a folder")
    if not out.exists():
        return
    own = re.compile(r"seed\d+(\.partial|\.old|\.lock)?$|ensemble\.(json|csv|png)(\.tmp(\.\w+)?)?$")
    foreign = sorted(p.name for p in out.iterdir() if not own.fullmatch(p.name))
    if foreign:
        raise UserError(f"{out}: holds files that are not an ensemble's ({', '.join(foreign[:4])}); choose a new "
                        "or empty folder")


def run_ensemble(case, overrides=None, seeds=(1, 2, 3, 4, 5), out=None, force=False, progress=True) -> Ensemble:
    """Run ``case`` once per seed (see the module); returns the :class:`Ensemble`."""
    from ..config import to_toml
    from ..runner import load_run, resolve, run
    seeds = list(seeds)
    if len(seeds) < 2:
        raise UserError("an ensemble needs at least 2 seeds")
    cfg0, path = resolve(case, overrides)
    if out is None:
        if path is None:
            raise UserError("studsim.ensemble: a config dict needs out=FOLDER")
        out = path.parent / "ensemble"
    out = Path(out)
    _check_folder(out)
    out.mkdir(parents=True, exist_ok=True)
    results = []
    for k, seed in enumerate(seeds):
        sets = _with_seed(overrides, seed)
        folder = out / f"seed{seed}"
        cfg, _ = resolve(case, sets)
        done = folder / "summary.json"
        if not force and done.is_file() and (folder / "config.resolved.toml").is_file() and \
                (folder / "config.resolved.toml").read_text() == to_toml(cfg):
            logger.info(f"seed {seed} ({k + 1} of {len(seeds)}): finished before, read from {folder}")
            results.append(load_run(folder))
            continue
        logger.info(f"seed {seed} ({k + 1} of {len(seeds)}) -> {folder}")
        results.append(run(case, sets, folder, force=True, progress=progress))
    st = metric_stats([r.summary for r in results])
    ens = Ensemble(seeds, results, st, out)
    ens.paths = _write(ens, cfg0)
    return ens


def _with_seed(overrides, seed):
    if isinstance(overrides, dict):
        return {**overrides, "solver.seed": seed}
    return [*(overrides or []), f"solver.seed={seed}"]


def _write(ens: Ensemble, cfg) -> dict:
    rows = {"metric": [], "mean": [], "sd": [], "se": [], "n": []}
    for s in ens.seeds:
        rows[f"seed{s}"] = []
    for k, v in ens.stats.items():
        rows["metric"].append(k)
        for c in ("mean", "sd", "se", "n"):
            rows[c].append(v[c])
        for s, x in zip(ens.seeds, v["values"]):
            rows[f"seed{s}"].append(x)
    paths = {"ensemble.csv": ens.out / "ensemble.csv", "ensemble.json": ens.out / "ensemble.json"}
    write_csv_rows(paths["ensemble.csv"], rows)
    atomic_write_json(paths["ensemble.json"], {
        "case": str(ens.results[0].summary.get("case")), "seeds": ens.seeds,
        "runs": [str(r.out) for r in ens.results], "metrics": ens.stats,
        "note": "mean, sd (n - 1), se = sd / sqrt(n) over the seeds; a chaotic run is one sample"})
    key = next((k for k in HEADLINE if k in ens.stats), None)
    if key:
        paths["ensemble.png"] = ens.out / "ensemble.png"
        _figure(ens, key, paths["ensemble.png"])
    return paths


def mean_pm_se(mean: float, se: float) -> str:
    """'69 ± 20', '210 ± 110', '0.4923 ± 0.0004': the mean to the SE's two significant digits."""
    if not (np.isfinite(se) and se > 0):
        return f"{mean:.4g}"
    digits = max(0, 1 - int(np.floor(np.log10(se))))
    return f"{mean:.{digits}f} ± {se:.{digits}f}"


def _label(key: str) -> str:
    """A metric's name with its unit as an axis says it: 'average torque [N mm]'."""
    for suffix, unit in (("_Nmm", " [N mm]"), ("_N", " [N]"), ("_deg", " [deg]"), ("_mm", " [mm]")):
        if key.endswith(suffix):
            return key[: -len(suffix)].replace("_", " ") + unit
    return key.replace("_", " ")


def _figure(ens: Ensemble, key: str, path: Path):
    """The headline metric and its maximum, seed by seed, each with the mean and its SE band;
    the title names the design, the case and the seeds; zero is on the axis."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from ..tables import design_words
    keys = [key] + [k for k in (key.replace("average", "maximum"),) if k != key and k in ens.stats]
    fig, axes = plt.subplots(1, len(keys), figsize=(4.2 * len(keys), 3.8), squeeze=False)
    for ax, k in zip(axes[0], keys):
        st = ens.stats[k]
        x = np.arange(len(ens.seeds))
        ax.axhspan(st["mean"] - st["se"], st["mean"] + st["se"], color="C1", alpha=0.2, zorder=1,
                   label=f"mean ± SE: {mean_pm_se(st['mean'], st['se'])}")
        ax.axhline(st["mean"], color="C1", zorder=2)
        ax.plot(x, st["values"], "o", color="C0", zorder=3, label=f"{len(ens.seeds)} seeds")
        start = ens.stats.get("start_torque_Nmm")
        if start is not None:  # the seeds whose lowering left a jam (it sets their maximum)
            from .shapes import JAM_THRESHOLD_NMM
            for xi, (v, t0) in enumerate(zip(st["values"], start["values"])):
                if t0 is not None and np.isfinite(t0) and abs(t0) > JAM_THRESHOLD_NMM and np.isfinite(v):
                    ax.annotate(f"jammed start\n({t0:+.0f} N mm)", (xi, v), xytext=(6, -4),
                                textcoords="offset points", fontsize=7, va="top")
        ax.axhline(0.0, color="0.3", lw=0.8, zorder=0)
        lo, hi = min(0.0, min(st["values"])), max(0.0, max(st["values"]))
        pad = 0.08 * (hi - lo or 1.0)
        ax.set_ylim(lo - pad, hi + 4.0 * pad)
        ax.set_xticks(x, [str(s) for s in ens.seeds])
        ax.set_xlabel("seed")
        ax.set_ylabel(_label(k))
        ax.legend(fontsize=8, loc="upper center", ncol=2, framealpha=0.9)
        ax.grid(alpha=0.3)
    s0 = ens.results[0].summary
    case = Path(str(s0.get("case") or "")).parent.name or "config"
    fig.suptitle(f"{design_words(s0)}, {case} (seed ensemble, mean ± SE)", fontsize=10)
    fig.tight_layout()
    atomic_savefig(fig, path)


def load_ensemble(folder) -> dict:
    """An ensemble folder's ``ensemble.json``."""
    p = Path(folder) / "ensemble.json"
    if not p.is_file():
        raise UserError(f"{folder}: no ensemble.json (run studsim run CASE --seeds ... --out {folder})")
    return json.loads(p.read_text())


def compare(a, b, metrics=None) -> dict:
    """{metric: difference b - a of the means, its SE, whether |diff| > 2 SE, Welch's p}
    for the metrics both ensembles have (default: the headline ones).  ``a``, ``b``: ensemble
    folders, :class:`Ensemble` objects (``studsim.ensemble``) or their ``stats`` dicts."""
    from scipy import stats as sps
    def metrics_of(x):
        if isinstance(x, Ensemble):  # what studsim.ensemble returns
            return x.stats
        return x if isinstance(x, dict) else load_ensemble(x)["metrics"]
    A, B = (metrics_of(x) for x in (a, b))
    keys = [k for k in (metrics or HEADLINE) if k in A and k in B]
    out = {}
    for k in keys:
        sa, sb = A[k], B[k]
        d = sb["mean"] - sa["mean"]
        se = math.hypot(sa["se"], sb["se"])
        va = [x for x in sa["values"] if x is not None and np.isfinite(x)]
        vb = [x for x in sb["values"] if x is not None and np.isfinite(x)]
        p = float(sps.ttest_ind(va, vb, equal_var=False).pvalue) if len(va) > 1 and len(vb) > 1 else float("nan")
        out[k] = {"a_mean": sa["mean"], "a_se": sa["se"], "b_mean": sb["mean"], "b_se": sb["se"], "difference": d,
                  "difference_se": se, "exceeds_2se": bool(abs(d) > 2 * se), "welch_p": p,
                  "relative_percent": 100 * d / sa["mean"] if sa["mean"] else float("nan")}
    return out
