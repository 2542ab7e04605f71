"""Tables of finished runs: one row per run folder, with the summary's metrics and the
config keys whose values differ between the runs (what makes the runs different).

``studsim.table(folders)`` returns the columns as a dict of lists (``pandas.DataFrame(t)``);
``studsim table RUN...`` prints the main columns and writes them all to a CSV.  The same
"what differs" decides the labels of ``studsim plot``, which refuses to pool runs whose
protocols differ (:func:`protocol_difference`).
"""
from __future__ import annotations

import json
import tomllib
from pathlib import Path

from .config import defaults
from .errors import UserError

#: config keys that make two runs a different protocol (their curves or metrics do not pool)
PROTOCOL_KEYS = ("protocol.kind", "protocol.push_direction", "protocol.lower_depth_m", "protocol.lower_speed_m_s",
                 "protocol.rotation_deg", "protocol.rotation_rate_deg_s", "protocol.push_speed_m_s",
                 "protocol.push_travel_m", "protocol.start", "protocol.start_height_m", "protocol.fast",
                 "protocol.fast_factor", "protocol.time_scale", "protocol.time_scale_lower",
                 "protocol.time_scale_rotate")
#: config keys that never label a run (bookkeeping)
_QUIET = ("solver.threads", "solver.chunk_steps", "record.checkpoint_interval_s", "record.plots",
          "record.field_interval_s", "record.contact_network", "studs.layout_file")


def flatten(d, prefix=""):
    """A nested dict as one level, keys joined with dots ({"a": {"b": 1}} -> {"a.b": 1})."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def read_run(folder) -> tuple[dict, dict]:
    """(summary, flat resolved config) of a finished run folder."""
    folder = Path(folder)
    s = folder / "summary.json"
    if not s.is_file():
        raise UserError(f"{folder}: no summary.json (not a finished run folder)")
    from .io.outputs import read_summary
    summary = read_summary(s)
    c = folder / "config.resolved.toml"
    # a key added after the run was made has its default's meaning there (a new key never changes old runs)
    cfg = {**flatten(defaults()), **flatten(tomllib.loads(c.read_text()))} if c.is_file() else {}
    return summary, cfg


def differing_keys(configs: list[dict]) -> list[str]:
    """The config keys whose values are not the same in every run, in config order."""
    keys = list(dict.fromkeys(k for c in configs for k in c))
    return [k for k in keys if k not in _QUIET and len({json.dumps(c.get(k)) for c in configs}) > 1]


def protocol_difference(configs: list[dict], names: list[str]) -> str | None:
    """A line naming the first protocol key that differs between runs, or None."""
    known = [(n, c) for n, c in zip(names, configs) if c]  # runs without a config.resolved.toml: unknown
    names, configs = [n for n, _ in known], [c for _, c in known]
    for k in PROTOCOL_KEYS:
        vals = {json.dumps(c.get(k)) for c in configs}
        if len(vals) > 1:
            which = ", ".join(f"{n}: {c.get(k)!r}" for n, c in zip(names, configs))
            return f"the runs differ in '{k}' ({which}); they are different protocols"
    return None


def labels(folders, configs: list[dict]) -> list[str]:
    """A label per run from what differs between the runs (``studs.shape=hex, solver.seed=2``),
    the folder name when nothing does."""
    keys = differing_keys(configs)
    out = []
    for f, c in zip(folders, configs):
        parts = [f"{k.split('.')[-1] if k.count('.') else k}={_short(c.get(k))}" for k in keys[:3]]
        out.append(", ".join(parts) if parts else Path(f).name)
    return out


def design_labels(summaries: list[dict], configs: list[dict]) -> list[str]:
    """A label per run naming its design and what else differs, never the seed: runs that
    share a label are seeds of one design ('3 round studs on the 20 mm ring', 'hex ... ,
    time_scale=3').  The stud design in words (:func:`design_words`), the other differing
    keys as ``name=value`` (a file as its name)."""
    keys = [k for k in differing_keys(configs) if k != "solver.seed"]
    other = [k for k in keys if not k.startswith("studs.")]
    out = []
    for s, c in zip(summaries, configs):
        parts = [design_words(s)] + [f"{k.split('.')[-1]}={_short(c.get(k))}" for k in other[:3]]
        out.append(", ".join(parts))
    return out


def _short(v):
    if isinstance(v, str) and "/" in v:
        return Path(v).name
    if isinstance(v, float):
        return f"{v:g}"
    return v


def table(folders) -> dict[str, list]:
    """The columns of a table of finished runs: ``run`` (the folder), the differing config
    keys, then every scalar of the summaries (nested blocks as ``block.key``; lists left out)."""
    return run_table(folders)[0]


def expand_ensembles(folders) -> list[Path]:
    """The run folders: an ensemble folder (``ensemble.json``, no ``summary.json``: ``studsim run
    CASE --seeds ... --out E``) stands for its seeds' runs, in its order."""
    out = []
    for f in folders:
        f = Path(f)
        e = f / "ensemble.json"
        if not (f / "summary.json").is_file() and e.is_file():
            try:
                runs = json.loads(e.read_text())["runs"]
            except (OSError, ValueError, KeyError, TypeError):
                raise UserError(f"{e}: does not read as an ensemble's record; run the ensemble again") from None
            # the runs as the ensemble recorded them, or beside it (a copied or moved ensemble folder)
            out += [Path(r) if Path(r).is_dir() else f / Path(r).name for r in runs]
        else:
            out.append(f)
    return out


def run_table(folders) -> tuple[dict[str, list], list[str]]:
    """(:func:`table`'s columns, the differing config keys among them); an ensemble folder
    stands for its seeds' runs."""
    folders = expand_ensembles(folders)
    if not folders:
        raise UserError("studsim table: give at least one run folder")
    read = [read_run(f) for f in folders]
    configs = [c for _, c in read]
    keys = differing_keys(configs)
    rows = []
    for f, (s, c) in zip(folders, read):
        row = {"run": str(f)}
        row.update({k: c.get(k) for k in keys})
        for k, v in flatten(s).items():
            if not isinstance(v, list) and k not in row:
                row[k] = v
        rows.append(row)
    cols = list(dict.fromkeys(k for r in rows for k in r))
    return {k: [r.get(k) for r in rows] for k in cols}, keys


def main_columns(t: dict, keys: list[str]) -> list[str]:
    """What ``studsim table`` prints: the run, what differs, the headline metrics."""
    lead = ["run", *keys]
    metrics = [k for k in ("average_torque_Nmm", "maximum_torque_Nmm", "average_force_N", "maximum_force_N",
                           "start_torque_Nmm", "lowering_end_force_up_N", "studs.volume_mm3", "spheres",
                           "wall_time_s") if k in t and any(v is not None for v in t[k])]
    return list(dict.fromkeys(lead + metrics))


def format_table(t: dict, cols: list[str]) -> str:
    """The columns as aligned text."""
    def cell(v):
        if v is None:
            return "-"
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)
    body = [[cell(v) for v in t[c]] for c in cols]
    widths = [max(len(c), *(len(x) for x in col)) for c, col in zip(cols, body)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(cols, widths))]
    for i in range(len(t["run"])):
        lines.append("  ".join(body[j][i].ljust(widths[j]) for j in range(len(cols))))
    return "\n".join(lines)


def design_words(s: dict) -> str:
    """The stud design of a run's summary in a few words: '3 round studs on the 20 mm ring',
    '4 file:my-stud studs in a layout'."""
    st = s.get("studs") or {}
    n = st.get("count", "?")
    where = (f"on the {st['ring_radius_m'] * 1e3:g} mm ring" if st.get("ring_radius_m") else "in a layout")
    return f"{n} {s.get('shape', '?')} stud{'s' if n != 1 else ''} {where}"
