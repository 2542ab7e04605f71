"""Case configuration: package defaults -> case file -> ``--set key=value``.

Strict: every key must exist in the defaults (:file:`studsim/defaults.toml`) with a
value of the same type; unknown keys and bad values raise :class:`UserError` with one
line that names the file, the key and the value.
"""
from __future__ import annotations

import copy
import difflib
import math
import tomllib
from importlib.resources import files
from pathlib import Path

from geometry.studs import SHAPES

from .errors import UserError

CHOICES = {
    "studs.shape": SHAPES,
    "studs.mesh_unit": ("mm", "cm", "m", "in"),
    "studs.mesh_tip": ("auto", "-z", "+z"),
    "protocol.kind": ("rotation", "push", "angle-of-repose"),
    "protocol.push_direction": ("two-stud", "three-stud"),
    "protocol.start": ("bed-top", "light-contact", "height"),
    "protocol.approach": ("lowered", "placed"),
    "bed.packing": ("cut", "grow", "file"),
    "bed.size_distribution": ("monodisperse", "table-3.1", "sieve"),
    "bed.level_by": ("probe", "surface"),
    "grass.mode": ("none", "rigid", "flexible"),
    "grass.wall_contact": ("segments", "nodes"),
    "coupling.scheme": ("none", "rigid", "explicit", "implicit"),
    "coupling.fallback": ("none", "implicit"),
    "fem.order": (1, 2),
    "fem.backend": ("auto", "pardiso", "superlu"),
}
POSITIVE = {
    "young_Pa", "poisson", "density_kg_m3", "radius_m", "box_inside_m", "box_wall_height_m",
    "fill_height_m", "packing_fraction", "ring_radius_m", "mesh_size_m", "curvature_points",
    "lower_speed_m_s", "rotation_deg", "rotation_rate_deg_s", "push_speed_m_s", "push_travel_m",
    "fast_factor", "time_scale", "time_step_factor", "settle_ke_per_sphere_J", "wall_travel_fraction",
    "skin_fraction", "sample_rate_hz", "filter_cutoff_hz", "filter_order", "checkpoint_interval_s",
    "settle_steps_max", "chunk_steps", "pile_height_m", "outlet_radius_m", "funnel_top_radius_m",
    "funnel_height_m", "spheres", "floor_size_m", "max_steps",
    "n_sub", "fallback_steps", "relaxation", "tolerance", "max_iterations", "max_displacement_m",
    "foot_thickness_m", "height_m", "spacing_x_m", "spacing_y_m", "segments", "poisson_continuum", "max_substeps", "mass_scaling",
}
NON_NEGATIVE = {"facets", "tip_mesh_size_m", "field_interval_s", "lower_depth_m", "friction_deg", "rolling_friction", "damping", "threads",
                "settle_steps_min", "slope_split_s", "level_top_m", "fines_mass_scaling_radius_m", "fine_zone_radius_m", "seed", "max_memory_GiB", "infill_gap_m", "turn_deg"}
RANGES = {"lean_deg": (0.0, 45.0), "poisson_continuum": (0.0, 0.4999), "damping": (0.0, 1.0), "packing_fraction": (0.0, 0.74),
          "restitution": (1e-6, 1.0),  # 0 would be an infinite dashpot (log 0 in its coefficient)
          "friction_deg": (0.0, 89.9), "time_step_factor": (0.0, 1.0),
          # no engineering material is stiffer than diamond (1.2e12 Pa) or denser than osmium x mass scaling
          "young_Pa": (1.0, 1e13), "density_kg_m3": (0.1, 1e8),
          "poisson": (0.0, 1.0),  # DEM: Yade's ks/kn (a shear stiffness above the normal one is not a contact law)
          # Butterworth orders above 5 lose accuracy in the short-series (transfer-function) filter
          "filter_order": (1, 5),
          "seed": (0, 2**32 - 1),  # numpy's seed range
          # a wall faster than this is no longer a stud in turf (a 35 mm reach at 1e6 deg/s moves at 611 m/s)
          "lower_speed_m_s": (0.0, 1000.0), "push_speed_m_s": (0.0, 1000.0), "rotation_rate_deg_s": (0.0, 1e6),
          "turn_deg": (0.0, 360.0), "time_scale": (1e-3, 1e4),
          "time_scale_lower": (0.0, 1e4), "time_scale_rotate": (0.0, 1e4),  # 0: protocol.time_scale
          # a 4096-gon's area is the circle's to 4e-7; more sides only fill the memory (the wall's
          # triangles and each sphere's contact slots with them)
          "facets": (0, 4096),
          "coarse_graining": (1e-3, 1e3), "outer_coarse_graining": (1.0, 1e3), "rolling_friction": (0.0, 1.0), "mass_scaling": (1.0, 1e6),
          # a stud-test box is a few hundred mm: a 100 m wall is meshed by gmsh at the bed's mesh size
          # for hours before any grain moves
          "box_wall_height_m": (0.0, 2.0)}


def defaults() -> dict:
    return tomllib.loads(files("studsim").joinpath("defaults.toml").read_text())


def _flatten(d, prefix=""):
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def _empty_tables(d, prefix=""):
    for k, v in d.items():
        if isinstance(v, dict):
            if not v:
                yield f"{prefix}{k}"
            yield from _empty_tables(v, f"{prefix}{k}.")


def _set(d, dotted, value):
    parts = dotted.split(".")
    for p in parts[:-1]:
        d = d[p]
    d[parts[-1]] = value


def _coerce(src, key, value, default):
    """Value of ``key`` in the type of its default; UserError otherwise."""
    if isinstance(default, bool):
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false"):
            return value.lower() == "true"
        raise UserError(f"{src}: key '{key}' = {value!r}: expected true or false")
    if isinstance(default, int):
        if isinstance(value, bool):
            raise UserError(f"{src}: key '{key}' = {value!r}: expected an integer")
        if isinstance(value, int):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        if isinstance(value, str):
            raise UserError(f"{src}: key '{key}' = {value!r}: expected an integer, got a string (write numbers "
                            "without quotes)")
        raise UserError(f"{src}: key '{key}' = {value!r}: expected an integer")
    if isinstance(default, float):
        if isinstance(value, bool):
            raise UserError(f"{src}: key '{key}' = {value!r}: expected a number")
        if isinstance(value, (int, float)):
            v = float(value)
        elif isinstance(value, str):
            raise UserError(f"{src}: key '{key}' = {value!r}: expected a number, got a string (write numbers "
                            "without quotes)")
        else:
            raise UserError(f"{src}: key '{key}' = {value!r}: expected a number")
        if not math.isfinite(v):
            raise UserError(f"{src}: key '{key}' = {value!r}: expected a finite number")
        return v
    if isinstance(default, str):
        if not isinstance(value, str):
            raise UserError(f"{src}: key '{key}' = {value!r}: expected a string")
        return value
    if isinstance(default, list):  # studs.layout: rows of 2 or 3 numbers; the sieve table: numbers
        return _coerce_numbers(src, key, value) if key in NUMBER_LISTS else _coerce_rows(src, key, value)
    raise UserError(f"{src}: key '{key}': unsupported value {value!r}")  # pragma: no cover


NUMBER_LISTS = {"bed.sieve_openings_mm", "bed.sieve_retained"}


def _coerce_numbers(src, key, value):
    """A list of finite numbers as floats."""
    if not (isinstance(value, list) and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                            and math.isfinite(x) for x in value)):
        raise UserError(f"{src}: key '{key}' = {value!r}: expected a list of finite numbers")
    return [float(x) for x in value]


def _coerce_rows(src, key, value):
    """A list of [x_m, y_m] or [x_m, y_m, turn_deg] rows as [[x, y, turn], ...] floats."""
    want = "a list of [x_m, y_m] or [x_m, y_m, turn_deg] rows"
    if not isinstance(value, list):
        raise UserError(f"{src}: key '{key}' = {value!r}: expected {want}")
    rows = []
    for k, row in enumerate(value, 1):
        if not (isinstance(row, list) and len(row) in (2, 3)
                and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in row)):
            raise UserError(f"{src}: key '{key}' row {k} = {row!r}: expected [x_m, y_m] or [x_m, y_m, turn_deg]")
        r = [float(x) for x in row] + ([0.0] if len(row) == 2 else [])
        if not all(math.isfinite(x) for x in r):
            raise UserError(f"{src}: key '{key}' row {k} = {row!r}: expected finite numbers")
        rows.append(r)
    return rows


def _check_value(src, key, v):
    leaf = key.split(".")[-1]
    if key in CHOICES and v not in CHOICES[key]:
        raise UserError(f"{src}: key '{key}' = {v!r}: choose one of {', '.join(CHOICES[key])}")
    if leaf in POSITIVE and not v > 0:
        raise UserError(f"{src}: key '{key}' = {v!r}: must be > 0")
    if leaf in NON_NEGATIVE and v < 0:
        raise UserError(f"{src}: key '{key}' = {v!r}: must be >= 0")
    if leaf in RANGES:
        lo, hi = RANGES[leaf]
        if not lo <= v <= hi:
            raise UserError(f"{src}: key '{key}' = {v!r}: must lie in [{lo:g}, {hi:g}]")
    if key.startswith("material_pairs.") and leaf.endswith("_friction_deg") and not (v == -1 or 0 <= v <= 89.9):
        raise UserError(f"{src}: key '{key}' = {v!r}: must lie in [0, 89.9], or be -1 (the smaller of the two "
                        f"materials' angles)")


def _unknown(src, key, known, what="key"):
    near = difflib.get_close_matches(key, known, n=1)
    hint = f" (did you mean '{near[0]}'?)" if near else ""
    return UserError(f"{src}: unknown {what} '{key}'{hint}")


def merge(base: dict, overrides: dict, src: str) -> dict:
    """``base`` updated with the flat or nested ``overrides``, checked against ``base``'s types.
    Every section and key must exist in ``base`` (a misspelled ``[materials.infil]`` is an
    error, not a new material)."""
    out = copy.deepcopy(base)
    flat_base = _flatten(base)
    if isinstance(overrides, dict):
        for key in _empty_tables(overrides):  # a section with no keys: still a name to check
            if not any(k.startswith(key + ".") for k in flat_base):
                raise _unknown(src, key, sorted({k.rsplit(".", 1)[0] for k in flat_base}), "section")
    for key, value in _flatten(overrides).items() if isinstance(overrides, dict) else overrides:
        if key not in flat_base:
            raise _unknown(src, key, list(flat_base))
        default = flat_base[key]
        v = _coerce(src, key, value, default)
        _check_value(src, key, v)
        _set(out, key, v)
    return out


def parse_set(items) -> list[tuple[str, str]]:
    """``["a.b=1", ...]`` -> [("a.b", value)], value parsed as TOML when it parses, else a
    string; a dict ({"a.b": 1} or nested) gives its items as they are."""
    if isinstance(items, dict):
        return list(_flatten(items).items())
    out = []
    for it in items or []:
        if "=" not in it:
            raise UserError(f"--set: expected key=value, got {it!r}")
        k, v = it.split("=", 1)
        k, v = k.strip(), v.strip()
        try:
            val = tomllib.loads(f"x = {v}")["x"]
        except tomllib.TOMLDecodeError:
            val = v
        out.append((k, val))
    return out


def read_toml(path: Path, what: str) -> dict:
    """The TOML file ``path`` (a ``what``: case file, sweep file) as a dict; one-line errors."""
    if not path.exists():
        raise UserError(f"{path}: no such {what}")
    if not path.is_file():
        raise UserError(f"{path}: is not a file (a {what} is a TOML file)")
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as e:
        raise UserError(f"{path}: not UTF-8 text (byte {e.start}: {e.object[e.start:e.start + 1]!r}); "
                        f"save the {what} as UTF-8") from None
    except OSError as e:
        raise UserError(f"{path}: cannot read the {what} ({e.strerror})") from None
    except tomllib.TOMLDecodeError as e:
        raise UserError(f"{path}: not valid TOML: {e}") from None


def load_case(case_dir: str | Path, sets=None) -> tuple[dict, Path]:
    """Resolved config of ``case_dir`` (its case.toml over the package defaults, then ``sets``)."""
    case_dir = Path(case_dir)
    path = case_dir / "case.toml" if case_dir.is_dir() else case_dir
    data = read_toml(path, "case file")
    data.pop("description", None)
    cfg = merge(defaults(), data, str(path))
    overrides = parse_set(sets)
    cfg = merge(cfg, overrides, "--set")
    validate(cfg, str(path))
    from_set = {k for k, _ in overrides}
    _resolve_packing_file(cfg, path, from_set)
    resolve_stud_files(cfg, path, from_set)
    return cfg, path


def _find_file(value: str, key: str, case_base: Path, from_set, src: str) -> Path:
    """The file a path-valued key names: an absolute path as it is; a relative one against
    the case folder, or, when the key came from ``--set`` (or an override), against the
    folder the user is in first, then the case folder.  One line naming what was tried."""
    f = Path(value)
    if f.is_absolute():
        tried = [f]
    elif key in from_set:
        tried = [Path.cwd() / f, case_base / f]
    else:
        tried = [case_base / f]
    for t in tried:
        if t.is_file():
            return t
    how = " (from --set: relative to the folder you are in, then to the case folder)" if key in from_set else ""
    raise UserError(f"{src}: key '{key}' = {value!r}{how}: no such file (tried {', '.join(str(t) for t in tried)})")


def _resolve_packing_file(cfg: dict, path: Path, from_set=()):
    """``bed.packing = "file"``: the file (:func:`_find_file`) must exist and read."""
    b = cfg["bed"]
    if b["packing"] != "file":
        return
    where = f"{path}: key 'bed.packing_file' = {b['packing_file']!r}"
    if not b["packing_file"]:
        raise UserError(f"{path}: key 'bed.packing' = 'file' needs bed.packing_file")
    p = _find_file(b["packing_file"], "bed.packing_file", path.parent, from_set, str(path))
    from dem.packing import load_packing, packing_defects
    try:
        pos, r = load_packing(p)
    except UnicodeDecodeError:
        raise UserError(f"{where}: not UTF-8 text") from None
    except (OSError, ValueError) as e:
        raise UserError(f"{where}: {e}") from None
    bad = packing_defects(pos, r, b["box_inside_m"], b["box_wall_height_m"])
    if bad:
        raise UserError(f"{where}: {bad}")
    b["packing_file"] = str(p.resolve())


def resolve_stud_files(cfg: dict, path: Path | None, from_set=()):
    """``studs.mesh_file`` and ``studs.layout_file`` (:func:`_find_file`: relative to the case
    folder, or from ``--set`` to the folder the user is in first): the stud file must give a
    stud (:func:`geometry.stud_files.load_stud`), the layout file's rows become
    ``studs.layout``; both are then absolute paths."""
    st = cfg["studs"]
    base = path.parent if path is not None else Path.cwd()
    src = str(path) if path is not None else "config"
    if st["layout_file"]:
        f = _find_file(st["layout_file"], "studs.layout_file", base, from_set, src)
        rows = _coerce_rows(f"{src}: key 'studs.layout_file' = {st['layout_file']!r}", "studs.layout",
                            read_layout(f, src))
        if st["layout"] and st["layout"] != rows:  # (a config resolved before holds the file's rows)
            raise UserError(f"{src}: key 'studs.layout_file' = {st['layout_file']!r}: give studs.layout or "
                            "studs.layout_file, not both")
        st["layout"] = rows
        st["layout_file"] = str(f.resolve())
        validate(cfg, src)
    if st["mesh_file"]:
        if st["shape"] != defaults()["studs"]["shape"]:
            from .io.log import logger
            logger.warning(f"{src}: key 'studs.shape' = {st['shape']!r} is not used: studs.mesh_file = "
                           f"{st['mesh_file']!r} gives the stud")
        where = f"{src}: key 'studs.mesh_file' = {st['mesh_file']!r}"
        f = _find_file(st["mesh_file"], "studs.mesh_file", base, from_set, src)
        from geometry.stud_files import StudFileError, load_stud
        try:
            load_stud(f, st["mesh_unit"], st["mesh_tip"], st["mesh_size_m"])
        except StudFileError as e:
            raise UserError(f"{where}: {e}") from None
        st["mesh_file"] = str(f.resolve())


def read_layout(f: Path, src: str) -> list:
    """Rows [x_m, y_m(, turn_deg)] of a layout CSV with a header naming its columns."""
    where = f"{src}: key 'studs.layout_file' = {str(f)!r}"
    if not f.is_file():
        raise UserError(f"{where}: no such file")
    try:
        lines = [ln.strip() for ln in f.read_text(encoding="utf-8").splitlines()
                 if ln.strip() and not ln.strip().startswith("#")]
    except (OSError, UnicodeDecodeError) as e:
        raise UserError(f"{where}: does not read ({e})") from None
    if not lines:
        raise UserError(f"{where}: empty")
    head = [h.strip() for h in lines[0].split(",")]
    if head not in (["x_m", "y_m"], ["x_m", "y_m", "turn_deg"]):
        raise UserError(f"{where}: the header must be x_m,y_m or x_m,y_m,turn_deg (got {lines[0]!r})")
    rows = []
    for k, ln in enumerate(lines[1:], 2):
        try:
            rows.append([float(x) for x in ln.split(",")])
        except ValueError:
            raise UserError(f"{where}: row {k}: not numbers: {ln!r}") from None
        if len(rows[-1]) != len(head):
            raise UserError(f"{where}: row {k}: {len(rows[-1])} values, the header names {len(head)}")
    return rows


def stud_reach_m(cfg) -> float:
    """How far the studs reach from the rotation axis, at most [m] (the layout's farthest axis
    or the ring, plus 20 mm for the stud itself)."""
    st = cfg["studs"]
    if st["layout"]:
        return max(math.hypot(r[0], r[1]) for r in st["layout"]) + 0.02
    return st["ring_radius_m"] + 0.02


def validate(cfg: dict, src: str):
    """Cross-key checks that need more than one value."""
    b, p, st = cfg["bed"], cfg["protocol"], cfg["studs"]
    from .specs import grains, radius_bounds
    gs = grains(cfg, src)
    r_max = radius_bounds(cfg, src)[1]
    if r_max * 2 >= b["fill_height_m"]:
        what = f"'bed.radius_m' = {b['radius_m']}" if gs.monodisperse else \
            f"'bed.size_distribution' = {b['size_distribution']!r} (largest grain {2e3 * gs.r_max:.3g} mm)"
        if gs.r_max * 2 < b["fill_height_m"]:  # the graded bed's outer grains
            what = f"'bed.outer_coarse_graining' = {b['outer_coarse_graining']} (largest grain {2e3 * r_max:.3g} mm)"
        raise UserError(f"{src}: key {what}: a sphere does not fit in the fill height {b['fill_height_m']} m")
    if not gs.monodisperse and b["packing"] == "file":
        raise UserError(f"{src}: key 'bed.size_distribution' = {b['size_distribution']!r}: "
                        "a packing file gives its own radii; use \"monodisperse\"")
    if b["level_top_m"] > 0 and b["level_top_m"] + 2 * r_max > b["fill_height_m"]:
        raise UserError(f"{src}: key 'bed.level_top_m' = {b['level_top_m']}: a bed levelled to it needs a fill at "
                        f"least one grain ({2e3 * r_max:.3g} mm) above it to strike off (bed.fill_height_m = "
                        f"{b['fill_height_m']})")
    if p["lower_depth_m"] >= b["fill_height_m"]:
        raise UserError(f"{src}: key 'protocol.lower_depth_m' = {p['lower_depth_m']}: the stud would go deeper "
                        f"than the bed (fill height {b['fill_height_m']} m)")
    if p["start"] == "height" and p["kind"] != "angle-of-repose" and p["lower_depth_m"] >= p["start_height_m"]:
        raise UserError(f"{src}: key 'protocol.lower_depth_m' = {p['lower_depth_m']}: the tips would end at or below "
                        f"the floor (they start at protocol.start_height_m = {p['start_height_m']} m)")
    if p["approach"] == "placed" and p["start"] != "height":
        raise UserError(f"{src}: key 'protocol.approach' = 'placed': only a start at a height has an approach to "
                        f"skip (protocol.start = {p['start']!r} starts the studs on the bed)")
    reach = stud_reach_m(cfg)
    if p["kind"] == "push" and p["push_travel_m"] + reach > b["box_inside_m"] / 2:
        raise UserError(f"{src}: key 'protocol.push_travel_m' = {p['push_travel_m']}: the studs would leave "
                        f"the box (half width {b['box_inside_m'] / 2:.4g} m)")
    for part in ("stud", "sole", "foot"):
        nu = cfg["fem"][part]["poisson"]
        if not nu < 0.5:
            raise UserError(f"{src}: key 'fem.{part}.poisson' = {nu!r}: a continuum Poisson ratio must be < 0.5")
    if cfg["coupling"]["scheme"] != "none" and cfg["protocol"]["kind"] == "angle-of-repose":
        raise UserError(f"{src}: key 'coupling.scheme' = {cfg['coupling']['scheme']!r}: the angle-of-repose "
                        "test has no studs to couple")
    if 0 < st["facets"] < 3:
        raise UserError(f"{src}: key 'studs.facets' = {st['facets']}: a faceted stud needs at least 3 sides "
                        "(0: gmsh meshes)")
    g = cfg["grass"]
    floor = g["height_m"] + g["infill_gap_m"] if g["mode"] != "none" else 0.0
    if p["kind"] != "angle-of-repose" and b["box_wall_height_m"] < floor + b["fill_height_m"]:
        raise UserError(f"{src}: key 'bed.box_wall_height_m' = {b['box_wall_height_m']}: the box walls must reach "
                        f"the top of the fill region ({(floor + b['fill_height_m']) * 1e3:.4g} mm), or the "
                        "spheres above them are lost")
    if not st["layout"] and st["ring_radius_m"] + 0.02 > b["box_inside_m"] / 2:
        raise UserError(f"{src}: key 'studs.ring_radius_m' = {st['ring_radius_m']}: the bracket does not fit in the box")
    for k, (x, y, _) in enumerate(st["layout"], 1):
        if max(abs(x), abs(y)) + 0.015 > b["box_inside_m"] / 2:
            raise UserError(f"{src}: key 'studs.layout' row {k} = [{x}, {y}]: the stud does not fit in the box "
                            f"(half width {b['box_inside_m'] / 2:.4g} m, less 15 mm for the stud)")
    if cfg["coupling"]["scheme"] != "none" and (st["layout"] or st["layout_file"] or st["mesh_file"]):
        raise UserError(f"{src}: key 'coupling.scheme' = {cfg['coupling']['scheme']!r}: the FEM assembly is the "
                        "reference bracket's three built-in studs; studs.mesh_file and studs.layout run with the "
                        "rigid bracket (coupling.scheme = \"none\")")


def to_toml(cfg: dict) -> str:
    """Resolved config as TOML text."""
    lines = []

    def emit(d, prefix):
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict)}
        if scalars:
            lines.append(f"[{prefix}]")
            for k, v in scalars.items():
                lines.append(f"{k} = {toml_value(v)}")
            lines.append("")
        for k, v in d.items():
            if isinstance(v, dict):
                emit(v, f"{prefix}.{k}" if prefix else k)

    emit(cfg, "")
    return "\n".join(lines)


def toml_value(v):
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, float):
        return repr(v)
    return str(v)


# ------------------------------------------------------------------ the keys' reference
_SECTION_NOTES = {
    "materials": "DEM materials (Yade FrictMat; `poisson` is Yade's ks/kn ratio, not a continuum Poisson ratio): "
                 "`infill`, `steel` (studs, bracket, box) and `fibre` (grass); other section names are errors.",
    "material_pairs": "a pair's own friction angle, for contacts between the two materials named: a measured "
                      "friction is a property of the two surfaces, not of either material.",
}


def _sections() -> list[tuple[str, str, list[tuple[str, str, str]]]]:
    """(section, section comment, [(key, default as written, comment)]) of defaults.toml."""
    text = files("studsim").joinpath("defaults.toml").read_text()
    out = []
    for raw in text.splitlines():
        line = raw.strip()
        if line.startswith("[") and "]" in line:
            out.append((line[1:line.index("]")], line.split("#", 1)[1].strip() if "#" in line else "", []))
        elif line.startswith("#"):
            rows = out[-1][2] if out else None
            if rows and raw.startswith(" "):  # a comment continued
                k, d, c = rows[-1]
                rows[-1] = (k, d, f"{c} {line[1:].strip()}")
        elif "=" in line and out:
            body, _, comment = line.partition("#")
            key, _, value = body.partition("=")
            out[-1][2].append((key.strip(), value.strip(), comment.strip()))
    return out


def key_rows() -> list[tuple[str, str, str, str]]:
    """(dotted key, default, what the check accepts, source / meaning) of every key
    (``studsim config show``)."""
    flat = _flatten(defaults())
    return [(f"{sec}.{k}", d, _accepted(f"{sec}.{k}", flat[f"{sec}.{k}"]).replace("`", ""), c)
            for sec, _, rows in _sections() for k, d, c in rows]


def keys_markdown() -> str:
    """docs/case-keys.md: every key of :file:`defaults.toml` with its default, its comment
    (source or reason) and what the strict check accepts, section by section.  Generated so
    that it cannot go stale (``python docs/make_case_keys.py``; a test compares)."""
    flat = _flatten(defaults())
    out = ["# Case keys", "",
           "Every key a case file (`cases/<name>/case.toml`) or `--set key=value` may set, with its default, "
           "its source or reason, and what the strict check accepts.  Generated from `studsim/defaults.toml` by "
           "`python docs/make_case_keys.py`; do not edit by hand (`studsim config show [KEY]` prints the same).", "",
           "Values parse as TOML (`--set studs.shape=\\\"hex\\\"`); units are in the names (SI).  Unknown keys, "
           "values of another type and values outside the accepted range stop the run with one line naming the "
           "file, the key and the value (exit code 2).", ""]
    noted = set()
    for section, note, rows in _sections():
        out.extend([f"## `[{section}]`", ""])
        top = section.split(".")[0]
        general = _SECTION_NOTES.get(top, "") if top not in noted else ""
        noted.add(top)
        extra = " ".join(x for x in (general, note) if x)
        if extra:
            out.extend([extra, ""])
        out.extend(["| key | default | accepted | source / meaning |", "|---|---|---|---|"])
        for key, default, comment in rows:
            acc = _accepted(f"{section}.{key}", flat[f"{section}.{key}"])
            out.append(f"| `{key}` | `{default}` | {acc} | {comment.replace('|', '/')} |")
        out.append("")
    return "\n".join(out).rstrip() + "\n"


def _accepted(key: str, default) -> str:
    leaf = key.split(".")[-1]
    if key in CHOICES:
        return ", ".join(f"`{c}`" for c in CHOICES[key])
    kind = {bool: "true / false", int: "integer", float: "number", str: "text",
            list: "rows [x_m, y_m, turn_deg]" if leaf == "layout" else "list of numbers"}[type(default)]
    if leaf in RANGES:
        lo, hi = RANGES[leaf]
        return f"{kind} in [{lo:g}, {hi:g}]"
    if leaf in POSITIVE:
        return f"{kind} > 0"
    if leaf in NON_NEGATIVE:
        return f"{kind} >= 0"
    return kind
