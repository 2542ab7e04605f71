"""The ``studsim`` command line: ``run``, ``sweep``, ``convergence``, ``calibrate``,
``geometry``, ``plot``, ``render``, ``lab`` (``studsim -h``).

Each sub-command exits 2 with one line on bad input (file, key, value), 3 with one line
when the run itself fails, 130 when interrupted.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from coupling.staggered import CouplingDivergence

from .errors import Terminated, UserError, stop_in_chain
from .io.outputs import atomic_savefig, atomic_write_json


def _positive(name):
    def conv(s):
        try:
            v = float(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {s!r}") from None
        if not v > 0:
            raise argparse.ArgumentTypeError(f"{name} must be > 0, got {s!r}")
        return v
    return conv


def cmd_geometry(args) -> int:
    from geometry import builders
    from geometry.export import write_surface, write_volume
    from geometry.mesh import enclosed_volume

    from .config import defaults, merge
    from .specs import assembly_spec, bracket_spec
    out = Path(args.out)
    # the case keys' defaults (defaults.toml), changed by the options given
    given = {"studs.shape": args.shape, "studs.turn_deg": args.turn_deg, "studs.include_plate": args.plate or None,
             "studs.facets": 0 if args.mesh_size_mm is not None else None,
             "studs.ring_radius_m": _mm(args.ring_radius_mm), "studs.mesh_size_m": _mm(args.mesh_size_mm),
             "fem.mesh_size_m": _mm(args.assembly_mesh_size_mm)}
    from .config import parse_set, resolve_stud_files, validate
    cfg = merge(defaults(), [(k, v) for k, v in given.items() if v is not None], "studsim geometry")
    cfg = merge(cfg, parse_set(args.set), "--set")  # any case key, in the case keys' units (SI)
    validate(cfg, "studsim geometry")
    resolve_stud_files(cfg, None)
    try:
        bracket = builders.bracket_surface(bracket_spec(cfg))
    except builders.LayoutError as e:
        raise UserError(f"studsim geometry: key 'studs.layout': {e}") from None
    # a stud file names the outputs by its own name, not the built-in shape it replaces
    design = (f"file-{Path(cfg['studs']['mesh_file']).stem}" if cfg["studs"]["mesh_file"] else cfg["studs"]["shape"])
    from .io import owned
    assembly = not args.no_assembly and not (cfg["studs"]["mesh_file"] or cfg["studs"]["layout"])
    stems = [(f"bracket_{design}", ("msh", "vtu", "stl")), ("box", ("msh", "vtu", "stl"))]
    if assembly:
        stems += [(f"assembly_{cfg['studs']['shape']}", ("msh", "vtu")),
                  (f"assembly_{cfg['studs']['shape']}_contact", ("stl", "vtu"))]
    owned.claim([out / f"{s}.{x}" for s, xs in stems for x in xs] + [out / f"geometry_{design}.json"])
    written = write_surface(bracket, out / f"bracket_{design}")
    box = builders.box_surface(cfg["bed"]["box_inside_m"], cfg["bed"]["box_wall_height_m"])
    written += write_surface(box, out / "box")
    info = {"shape": design, "ring_radius_mm": cfg["studs"]["ring_radius_m"] * 1e3,
            "bracket_triangles": int(len(bracket.triangles)),
            "stud_volumes_mm3": [enclosed_volume(*_part(bracket, k)) * 1e9 for k in range(len(bracket.part_names))
                                 if bracket.part_names[k].startswith("stud_")]}
    # the FEM assembly is the reference bracket's built-in studs (docs/running.md)
    if assembly:
        asm = builders.assembly_volume(assembly_spec(cfg))
        written += write_volume(asm, out / f"assembly_{cfg['studs']['shape']}")
        written += write_surface(asm.surface_mesh("contact"), out / f"assembly_{cfg['studs']['shape']}_contact",
                                 formats=("stl", "vtu"))
        info.update(assembly_nodes=int(len(asm.points)), assembly_tets=int(len(asm.tets)),
                    assembly_volume_mm3=asm.region_volume_m3() * 1e9)
    atomic_write_json(out / f"geometry_{design}.json", info)
    owned.record([*written, out / f"geometry_{design}.json"])
    for p in written:
        print(p)
    return 0


def _say_if_empty_case(case, sets):
    """A case file that sets no key runs the package defaults (the thesis's rotation, some
    minutes): said before the run, not discovered after it."""
    from .config import read_toml
    p = Path(case)
    p = p / "case.toml" if p.is_dir() else p
    if p.name == "case.toml" and p.is_file() and not sets:
        try:
            empty = not read_toml(p, "case file")
        except UserError:
            return  # the run itself says what is wrong with it
        if empty:
            print(f"studsim: {p} sets no key: this runs the package defaults (studsim/defaults.toml: the "
                  "thesis's round-stud rotation in its 212 mm box)", file=sys.stderr)


def cmd_run(args) -> int:
    from .runner import run
    from .tables import design_words
    _say_if_empty_case(args.case, args.set)
    if args.dry_run:
        from .costs import describe
        from .runner import plan
        print(f"{args.case}: {describe(plan(args.case, args.set))}")
        return 0
    if args.seeds is not None:
        from .studies.ensemble import parse_seeds, run_ensemble
        if args.resume:
            raise UserError("--seeds with --resume: an ensemble reads its finished seeds and reruns the others "
                            "by itself; run it again without --resume")
        e = run_ensemble(args.case, args.set, parse_seeds(args.seeds), args.out, force=args.force,
                         progress=not args.quiet)
        print(f"{args.case}: {e.line()} -> {e.out / 'ensemble.csv'}")
        return 0
    r = run(args.case, args.set, args.out, force=args.force, resume=args.resume, progress=not args.quiet)
    s, out, path = r.summary, r.out, r.summary["case"]
    if s["kind"] == "angle-of-repose":
        print(f"{path}: angle of repose {s['angle_of_repose_deg']:.2f} deg by the lab's tangent lines (pile "
              f"{s['pile_height_m'] * 1e3:.1f} mm high, base {s['base_diameter_m'] * 1e3:.1f} mm), flank "
              f"{s['flank_angle_deg']:.2f} deg; lab 37.2-38.8 deg -> {out}"
              + repose_remark(s))
        return 0
    key = "average_torque_Nmm" if s["kind"] == "rotation" else "average_force_N"
    mkey = key.replace("average", "maximum")
    print(f"{path}: {key} = {s[key]:.4g}, {mkey} = {s[mkey]:.4g} ({design_words(s)}; seed {s['seed']}; "
          f"{s['spheres']} spheres, {s['steps']} steps, {s['wall_time_s']:.1f} s) -> {out}")
    from .runner import resolve
    from .studies.case_ensemble import remark
    said = remark(args.case, resolve(args.case, args.set)[0])
    if said:
        print(f"{path}: one seed of a chaotic run; {said}")
    return 0



def cmd_convergence(args) -> int:
    from .studies.convergence import parse_seeds, run_study
    run_study(args.case, args.vary, args.set, args.out, force=args.force, progress=not args.quiet,
              seeds=parse_seeds(args.seeds))
    return 0


def cmd_render(args) -> int:
    from .io.render import render_output
    try:
        w, h = (int(x) for x in args.size.split(","))
    except ValueError:
        raise UserError(f"--size {args.size!r}: expected W,H in pixels") from None
    from .io.progress import Progress
    bar = Progress(0, True, unit="frame", desc="render")

    current = []

    def progress(preset, done, total):
        if bar.bar is not None:
            if current != [preset]:  # a new preset: the bar starts again over its frames
                current[:] = [preset]
                bar.bar.reset(total=total)
                bar.phase(preset)
            bar.update_to(done)
    try:
        files = render_output(Path(args.output), args.preset, args.frames or None, (w, h), not args.no_gif,
                              progress=progress, all_frames=args.all_frames)
    finally:
        bar.close()
    print(f"{len(files)} files in {Path(args.output) / 'render'}")
    return 0


def cmd_plot(args) -> int:
    import csv
    from .io.plots import shape_table, shapes_figure, timeseries_figure
    from .tables import expand_ensembles
    from .io import owned
    from .io.outputs import atomic_path
    runs = expand_ensembles(args.runs)  # an ensemble folder stands for its seeds' runs
    out = Path(args.out)
    rows, _ = shape_table(runs)
    files = [out / "timeseries.png"] + ([out / "shapes.png", out / "shapes.csv"] if len(rows) > 1 else [])
    owned.claim(files)
    out.mkdir(parents=True, exist_ok=True)
    timeseries_figure(runs, args.reference, out / "timeseries.png")
    print(out / "timeseries.png")
    if len(rows) > 1:
        shapes_figure(runs, out / "shapes.png")
        with atomic_path(out / "shapes.csv") as tmp, open(tmp, "w", newline="") as fh:
            cols = [k for k in rows[0] if not k.endswith("_values")]  # the seeds' values: the runs' own tables
            w = csv.DictWriter(fh, fieldnames=cols, extrasaction="ignore")
            w.writeheader()
            w.writerows(rows)
        print(out / "shapes.png")
    owned.record(files)
    return 0


def cmd_compare(args) -> int:
    from .io import owned
    from .studies.ensemble import compare
    if args.out:
        owned.claim([Path(args.out)])
    if args.plot:
        owned.claim([Path(args.plot)], "--plot")
    res = compare(args.a, args.b)
    if not res:
        raise UserError(f"{args.a}, {args.b}: no metric in common")
    for k, v in res.items():
        verdict = "exceeds" if v["exceeds_2se"] else "is within"
        print(f"{k}: {v['a_mean']:.4g} +- {v['a_se']:.2g} -> {v['b_mean']:.4g} +- {v['b_se']:.2g}; difference "
              f"{v['difference']:+.4g} +- {v['difference_se']:.2g} ({v['relative_percent']:+.1f} %), {verdict} 2 SE, "
              f"Welch p = {v['welch_p']:.3g}")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(Path(args.out), res)
        owned.record([Path(args.out)])
    if args.plot:
        from .io.plots import compare_figure
        Path(args.plot).parent.mkdir(parents=True, exist_ok=True)
        compare_figure(args.a, args.b, res, Path(args.plot))
        owned.record([Path(args.plot)])
        print(args.plot)
    return 0


def cmd_table(args) -> int:
    from .io import owned
    from .io.outputs import write_csv_rows
    from .tables import format_table, main_columns, run_table
    if args.out:
        owned.claim([Path(args.out)])
    t, keys = run_table(args.runs)
    print(format_table(t, main_columns(t, keys)))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        write_csv_rows(Path(args.out), t)
        owned.record([Path(args.out)])
        print(args.out)
    return 0


def cmd_sweep(args) -> int:
    from .studies.sweep import run_sweep
    if args.scheduler and args.workers:
        raise UserError("sweep: give --scheduler ADDRESS or --workers N, not both")
    if args.dry_run:
        from .costs import describe, duration
        from .studies.sweep import plan_sweep
        p = plan_sweep(args.sweep, args.out, args.workers, args.threads_per_run, args.force)
        for rid, q in p["todo"]:
            print(f"  {rid}: {describe(q)}")
        line = (f"{args.sweep}: {p['runs']} runs, {p['finished']} finished, {len(p['todo'])} to run: about "
                f"{p['particle_steps']:.3g} particle-steps")
        if p["todo"] and p["unpredicted"] < len(p["todo"]):
            line += (f"; about {duration(p['core_s'])} of runs on {p['threads_per_run']} thread(s) each, "
                     f"{duration(p['wall_s'])} on {p['workers']} worker(s)")
        if p["unpredicted"]:
            line += f" ({p['unpredicted']} run(s) without a rate on this machine left out of the times)"
        print(line)
        return 0
    r = run_sweep(args.sweep, args.out, args.scheduler, args.workers, args.threads_per_run, args.force,
                  progress=not args.quiet, limit=args.limit)
    a = r["analysis"]
    print(f"{a['done']} of {len(r['rows'])} runs done, {a['failed']} failed ({len(r['ran'])} run now) -> "
          f"{r['out'] / 'sweep.csv'}")
    for row in r["rows"]:
        if row["status"] == "failed":
            print(f"  failed: {row['run_id']}: {row['error']}")
    return 0 if a["failed"] == 0 else 4


def _floats(name):
    def conv(s):
        try:
            return [float(x) for x in s.split(",") if x.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be comma-separated numbers, got {s!r}") from None
    return conv


def cmd_calibrate(args) -> int:
    from .studies.calibrate import calibrate, calibrate_rolling
    if args.target is None and args.lab is None and args.repose is None:
        raise UserError("calibrate: give --target N.mm or --lab FOLDER (density), --repose CASE (rolling "
                        "resistance), or both")
    sets = list(args.set)
    rolling = None
    if args.repose is not None:
        out = Path(args.out) if args.out else None
        rolling = calibrate_rolling(args.repose, args.rolling, args.target_angle, args.repose_seeds, args.repose_set,
                                    out, args.angle_metric, args.force, progress=not args.quiet)
        if rolling["rolling_friction"] is None:
            got = ", ".join(f"{t['rolling_friction']:g}: {t['mean_deg']:.2f}" for t in rolling["table"]
                            if t["mean_deg"] is not None)
            print(f"calibrate: no two neighbouring values of --rolling bracket {rolling['target_angle_deg']:.2f} deg "
                  f"({rolling['metric']} angle; mean per value: {got}); widen --rolling", file=sys.stderr)
            return 1
        se = rolling["rolling_friction_se"]
        print(f"rolling friction to use: {rolling['rolling_friction']:.4f}" + (f" ± {se:.4f}" if se else "")
              + f" ({rolling['metric']} angle {rolling['target_angle_deg']:.2f} deg)")
        if args.target is None and args.lab is None:
            return 0
        sets.append(f"materials.infill.rolling_friction={rolling['rolling_friction']:.6g}")
    target, target_max = args.target, args.target_max
    if args.lab:
        from .postprocess import process_lab_folder
        lab = process_lab_folder(Path(args.lab))
        target = lab["average_torque_Nmm"] if target is None else target
        target_max = lab["maximum_torque_Nmm"] if target_max is None else target_max
    r = calibrate(args.case, args.densities, target, target_max, [int(s) for s in args.seeds], sets,
                  args.out, args.force, progress=not args.quiet, rolling=rolling)
    print(f"density to use: {r['density_to_use_kg_m3']:.1f} kg/m3 (linear interpolation; the thesis's "
          f"proportional estimate: {r['thesis_density_to_use_kg_m3']:.1f} kg/m3)")
    return 0


def cmd_lab(args) -> int:
    from .postprocess import compare_folders, process_lab_folder
    a = process_lab_folder(Path(args.folder))
    res = {k: v for k, v in a.items() if not k.startswith("_")}
    print(f"{args.folder}: {a['repeats']} repeats, average torque {a['average_torque_Nmm']:.2f} N.mm "
          f"(sd {a['repeat_average_sd_Nmm']:.2f}), maximum {a['maximum_torque_Nmm']:.2f} N.mm "
          f"(sd {a['repeat_maximum_sd_Nmm']:.2f})")
    if args.compare:
        b = process_lab_folder(Path(args.compare))
        t_test = compare_folders(a, b)
        res["compare"] = {"folder": args.compare, **{k: v for k, v in b.items() if not k.startswith("_")},
                          "t_test": t_test}
        print(f"{args.compare}: average {b['average_torque_Nmm']:.2f} N.mm, maximum {b['maximum_torque_Nmm']:.2f} N.mm; "
              f"Welch t-test p = {t_test['average']['p']:.3g} (averages), {t_test['maximum']['p']:.3g} (maxima)")
    out = Path(args.out) if args.out else Path(args.folder)
    from .io import owned
    owned.claim([out / "lab_summary.json", out / "lab_torque.png"])
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "lab_summary.json", res)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    fig, ax = plt.subplots(figsize=(7, 4.6))
    sets = [(a, args.folder)] + ([(b, args.compare)] if args.compare else [])
    for k, (d, name) in enumerate(sets):
        q = d["_torques"]
        sd = q.std(axis=0, ddof=1) if len(q) > 1 else np.zeros(q.shape[1])
        ax.fill_between(d["_time"], d["_torque"] - sd, d["_torque"] + sd, color=f"C{k}", alpha=0.2, lw=0)
        ax.plot(d["_time"], d["_torque"], color=f"C{k}",
                label=f"{Path(name).name}: mean of {d['repeats']} repeats ± sd; average {d['average_torque_Nmm']:.4g} "
                      f"(sd {d['repeat_average_sd_Nmm']:.2g}), maximum {d['maximum_torque_Nmm']:.4g} "
                      f"(sd {d['repeat_maximum_sd_Nmm']:.2g}) N·mm")
    t, ang = a["_time"], a["_angle_deg"]
    if len(t) > 1 and np.all(np.diff(ang) >= 0) and ang[-1] > ang[0]:
        top = ax.secondary_xaxis("top", functions=(lambda x: np.interp(x, t, ang), lambda y: np.interp(y, ang, t)))
        top.set_xlabel("rotation angle [deg] (the frame's, mean over the repeats)")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("torque [N·mm]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best", framealpha=0.85)
    if args.compare:
        ax.set_title(f"Welch's t-test: p = {t_test['average']['p']:.3g} (averages), {t_test['maximum']['p']:.3g} (maxima)",
                     fontsize=9)
    if any(d.get("synthetic") for d, _ in sets):
        ax.text(0.5, 0.5, "SYNTHETIC DATA\nnot a measurement", transform=ax.transAxes, ha="center", va="center",
                fontsize=26, color="C3", alpha=0.18, rotation=20)
    fig.tight_layout()
    atomic_savefig(fig, out / "lab_torque.png", dpi=120)
    owned.record([out / "lab_summary.json", out / "lab_torque.png"])
    return 0


def _mm(v):
    return None if v is None else v * 1e-3


def _part(m, k):
    s = m.select(k)
    return s.points, s.triangles


class _Help(argparse.RawDescriptionHelpFormatter):
    """Help with each option's default (where it has one the help does not already give)
    and the examples of the epilog as written."""

    def _get_help_string(self, action):
        h = action.help or ""
        if "default" in h or action.default in (None, False, [], argparse.SUPPRESS):
            return h
        return h + " (default: %(default)s)"


class _Parser(argparse.ArgumentParser):
    """Sub-command parsers: defaults shown in --help."""

    def __init__(self, *a, **kw):
        kw.setdefault("formatter_class", _Help)
        super().__init__(*a, **kw)


def cmd_config(args) -> int:
    from .config import key_rows
    rows = [r for r in key_rows() if not args.key or r[0] == args.key or r[0].startswith(args.key + ".")]
    if not rows:
        raise UserError(f"studsim config show: no key {args.key!r} (studsim config show lists them all)")
    w = max(len(r[0]) + len(r[1]) for r in rows) + 3
    for key, default, accepted, source in rows:
        print(f"{(key + ' = ' + default).ljust(w)}  # {accepted}; {source}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from geometry.studs import SHAPES
    from .version import __version__
    p = argparse.ArgumentParser(prog="studsim", description="Football studs in artificial turf: DEM-FEM pipeline.",
                                epilog="example: studsim run cases/infill-rotation --force   "
                                       "(studsim COMMAND -h for each command)")
    p.add_argument("--version", action="version", version=f"studsim {__version__}")
    p.add_argument("-v", "--verbose", action="store_true", help="more messages (debug)")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    g = sub.add_parser("geometry", help="write bracket, box and assembly meshes for a stud shape",
                       epilog="example: studsim geometry --shape wedge --out meshes/wedge")
    g.add_argument("--shape", choices=SHAPES, help="stud shape (default: studs.shape of defaults.toml)")
    g.add_argument("--out", required=True, help="output folder")
    g.add_argument("--ring-radius-mm", type=_positive("--ring-radius-mm"), help="default: studs.ring_radius_m")
    g.add_argument("--turn-deg", type=float, help="turn of each stud about its own axis (default: studs.turn_deg)")
    g.add_argument("--mesh-size-mm", type=_positive("--mesh-size-mm"),
                   help="mesh the bracket with gmsh at this size (default: studs.facets, the exact faceted studs)")
    g.add_argument("--assembly-mesh-size-mm", type=_positive("--assembly-mesh-size-mm"),
                   help="FEM assembly mesh size (default: fem.mesh_size_m)")
    g.add_argument("--plate", action="store_true", help="include the bracket plate in the DEM wall")
    g.add_argument("--no-assembly", action="store_true", help="skip the FEM tet mesh")
    g.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="any case key in its own units, as studsim run takes it (e.g. studs.ring_radius_m=0.025, "
                        "studs.mesh_file=\"my-stud.stl\"); the mm options above are shorthands")
    g.set_defaults(func=cmd_geometry)

    cf = sub.add_parser("config", help="the case keys: default, accepted values, unit and source",
                        epilog="example: studsim config show protocol   (or one key: studsim config show bed.radius_m)")
    cf.add_argument("action", choices=["show"])
    cf.add_argument("key", nargs="?", help="a key or a section (default: all)")
    cf.set_defaults(func=cmd_config)

    r = sub.add_parser("run", help="run a case directory (cases/<name>/case.toml)",
                       epilog='example: studsim run cases/infill-rotation --set studs.shape=\"hex\" --out runs/hex')
    r.add_argument("case", help="case folder or case.toml")
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key, e.g. --set studs.shape=hex (repeatable)")
    r.add_argument("--out", help="output folder (default: <case>/output)")
    r.add_argument("--force", action="store_true", help="replace the outputs of an earlier run")
    r.add_argument("--resume", action="store_true", help="continue a killed run from its last checkpoint")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.add_argument("--dry-run", action="store_true",
                   help="check the case and print what the run would cost (particle-steps and, from this machine's "
                        "earlier runs, wall time), then stop")
    r.add_argument("--seeds", metavar="SEEDS",
                   help="an ensemble: run each seed (1-5, 1,3,7) into OUT/seed<k>/ and write the mean, sd and "
                        "standard error of every metric to OUT/ensemble.csv (OUT default: <case>/ensemble)")
    r.set_defaults(func=cmd_run)

    cp = sub.add_parser("compare", help="two ensembles: the difference of their means with its standard error",
                        epilog="example: studsim compare runs/round runs/wedge")
    cp.add_argument("a", help="an ensemble folder (studsim run CASE --seeds ... --out A)")
    cp.add_argument("b", help="the other ensemble folder")
    cp.add_argument("--out", help="also write the comparison to this JSON file")
    cp.add_argument("--plot", metavar="PNG", help="also draw it: each design's seeds, mean ± SE, the difference ± SE "
                                                 "and Welch's p per metric, and the designs' studs (count, volume, height)")
    cp.set_defaults(func=cmd_compare)

    c = sub.add_parser("calibrate", help="density calibration at two densities (thesis App. D)",
                       epilog="example: studsim calibrate cases/infill-rotation --seeds 1,2,3,4,5")
    c.add_argument("case", help="a rotation case folder")
    c.add_argument("--densities", type=_floats("--densities"), default=[1522.0, 15220.0],
                   help="infill densities [kg/m3] to run, comma-separated")
    c.add_argument("--target", type=float, help="target average torque [N.mm]")
    c.add_argument("--target-max", type=float, help="target maximum torque [N.mm]")
    c.add_argument("--lab", help="take the targets from a folder of lab specimen.dat files")
    c.add_argument("--seeds", type=lambda s: [int(x) for x in s.split(",")], default=[1],
                   help="seeds to run at each density, comma-separated")
    c.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    c.add_argument("--out", help="output folder (default: <case>/calibration)")
    c.add_argument("--repose", metavar="CASE", help="first calibrate the rolling resistance on this funnel case "
                   "(protocol.kind = \"angle-of-repose\"), then the density with it")
    c.add_argument("--rolling", type=_floats("--rolling"), default=[0.1, 0.15, 0.2],
                   help="rolling-friction coefficients to run the funnel case at, comma-separated")
    c.add_argument("--target-angle", type=float, default=None,
                   help="angle of repose to meet [deg] (default: Table 3.2's mean, 38.03)")
    c.add_argument("--angle-metric", choices=["flank", "lab"], default="flank",
                   help="flank: the pile's fitted slope (default); lab: the tangent-line angle atan(2H/D)")
    c.add_argument("--repose-seeds", type=lambda s: [int(x) for x in s.split(",")], default=[1, 2, 3],
                   help="seeds of the funnel runs, comma-separated")
    c.add_argument("--repose-set", action="append", default=[], metavar="KEY=VALUE",
                   help="a key of the funnel case (the --set keys are the torque case's)")
    c.add_argument("--force", action="store_true", help="rerun runs that already have a summary")
    c.add_argument("--quiet", action="store_true")
    c.set_defaults(func=cmd_calibrate)

    cv = sub.add_parser("convergence", help="coupling convergence study: run a case for each value of a key",
                        epilog="example: studsim convergence cases/coupled-rotation --vary coupling.n_sub=10,100 "
                               "--seeds 1,2,3")
    cv.add_argument("case", help="case folder or case.toml")
    cv.add_argument("--vary", required=True, metavar="KEY=V1,V2,...",
                    help="e.g. coupling.n_sub=1,10,100,1000 or fem.mesh_size_m=0.008,0.006,0.004")
    cv.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    cv.add_argument("--out", help="study folder (default: <case>/convergence)")
    cv.add_argument("--seeds", metavar="S1,S2,...",
                    help="run each value with these seeds and compare ensemble means (a DEM run is chaotic)")
    cv.add_argument("--force", action="store_true", help="rerun variants that already have a summary")
    cv.add_argument("--quiet", action="store_true")
    cv.set_defaults(func=cmd_convergence)

    rd = sub.add_parser("render", help="render a run's field exports off-screen (PNG frames and a GIF)",
                        epilog="example: studsim render cases/infill-rotation/output --preset studs-below")
    rd.add_argument("output", help="a run's output folder (with fields/)")
    rd.add_argument("--preset", action="append", help="studs-below, section, fem-stress (repeatable; default all)")
    rd.add_argument("--frames", type=int, default=24, help="at most this many frames, evenly spaced (0: all)")
    rd.add_argument("--size", default="800,600", help="image size W,H in pixels")
    rd.add_argument("--no-gif", action="store_true")
    rd.add_argument("--all-frames", action="store_true", help="also the frames before the studs reach the bed")
    rd.set_defaults(func=cmd_render)

    pl = sub.add_parser("plot", help="thesis-style plots of finished runs: time series and shape bar charts",
                        epilog="example: studsim plot runs/round runs/hex --out figures")
    pl.add_argument("runs", nargs="+", help="run output folders")
    pl.add_argument("--reference", action="append", default=[], help="CSV (time_s, value) to overlay")
    pl.add_argument("--out", default=".", help="folder for timeseries.png, shapes.png, shapes.csv")
    pl.set_defaults(func=cmd_plot)

    tb = sub.add_parser("table", help="one table of finished runs: what differs between them and their metrics",
                        epilog="example: studsim table runs/* --out runs.csv")
    tb.add_argument("runs", nargs="+", help="run output folders")
    tb.add_argument("--out", help="also write every column to this CSV")
    tb.set_defaults(func=cmd_table)

    sw = sub.add_parser("sweep", help="a parameter sweep of case runs on Dask distributed (sweep.toml)",
                        epilog="example: studsim sweep studies/stud-shapes-quick --workers 2")
    sw.add_argument("sweep", help="a sweep file (studies/<name>/sweep.toml) or its folder")
    sw.add_argument("--scheduler", help="address of a running Dask scheduler (default: a LocalCluster here)")
    sw.add_argument("--workers", type=int, help="LocalCluster worker processes (default: one per core)")
    sw.add_argument("--threads-per-run", type=int, help="Numba threads of each run (default: cores / workers)")
    sw.add_argument("--out", help="output folder (default: next to the sweep file, output/)")
    sw.add_argument("--limit", type=int, help="run at most this many new runs this time")
    sw.add_argument("--force", action="store_true", help="rerun finished runs")
    sw.add_argument("--quiet", action="store_true")
    sw.add_argument("--dry-run", action="store_true",
                    help="print the runs still to run and what they would cost (particle-steps and, from this "
                         "machine's earlier runs, wall time), then stop")
    sw.set_defaults(func=cmd_sweep)

    lb = sub.add_parser("lab", help="post-process load-frame data (thesis App. D/E)",
                        epilog="example: studsim lab examples/lab/round --compare examples/lab/wedge")
    lb.add_argument("folder", help="folder of repeats: */specimen.dat (or *.dat)")
    lb.add_argument("--compare", help="a second folder: two-sample t-test against it")
    lb.add_argument("--out", help="where lab_summary.json and lab_torque.png go (default: the folder)")
    lb.set_defaults(func=cmd_lab)
    return p


def main(argv=None) -> int:
    import logging

    from .io.log import configure
    parser = build_parser()
    args = parser.parse_args(argv)
    configure(logging.DEBUG if args.verbose else logging.WARNING if getattr(args, "quiet", False) else logging.INFO)
    import signal

    def _terminated(signum, frame):
        raise Terminated(signum)
    # SIGTERM: a scheduler's stop or a shutdown; SIGHUP: the terminal the run was started from closed
    caught = [sig for sig in (getattr(signal, "SIGTERM", None), getattr(signal, "SIGHUP", None)) if sig is not None]
    previous = {}
    try:
        for sig in caught:
            previous[sig] = signal.signal(sig, _terminated)
    except ValueError:  # not the main thread (an embedding program): its own handling stays
        pass
    try:
        try:
            return args.func(args)
        except Exception as e:  # a stop that surfaced as another error (errors.stop_in_chain) is the stop
            stop = stop_in_chain(e)
            if stop is None:
                raise
            raise stop from None
    except Terminated as t:
        name = signal.Signals(t.signum).name
        print(f"studsim: stopped by {name}; a run keeps its last checkpoint in <out>.partial: continue it with "
              "--resume (a sweep: run it again)", file=sys.stderr)
        return 128 + int(t.signum)
    except UserError as e:
        print(f"studsim: error: {e}", file=sys.stderr)
        return e.exit_code
    except CouplingDivergence as e:
        print(f"studsim: error: {e}", file=sys.stderr)
        return e.exit_code
    except (ValueError, FloatingPointError) as e:
        # the run itself failed (a blown-up scene, a packing that does not fit): one line, exit 3
        print(f"studsim: run failed: {e}", file=sys.stderr)
        return 3
    except OSError as e:
        # a read-only or full disk, a file where a folder should be: the writers leave no
        # temporary files, the staging folder keeps the last checkpoint
        where = f"{e.filename}: " if e.filename else ""
        print(f"studsim: error: {where}{e.strerror or e}", file=sys.stderr)
        return 3
    except MemoryError:
        print("studsim: run failed: out of memory (solver.max_memory_GiB bounds the estimate made before the run)",
              file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print("studsim: interrupted", file=sys.stderr)
        return 130
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def entry() -> None:
    """The ``studsim`` command: :func:`main`, then :func:`dem.jit.end_process` (no wait on the
    threading layer's shutdown once the work is done)."""
    from dem.jit import end_process
    end_process(main())


def repose_remark(s: dict) -> str:
    """Why a funnel run's pile stands below the outlet, where it does: the pour never reached
    it (more spheres are needed), or the pile slumped once the funnel was emptied (the lab's
    tangent-line angle then reads low; the flank's slope does not depend on the height)."""
    if s["pile_reached_outlet"]:
        return ""
    if s.get("touched_outlet_at_s") is None:
        return " (the pour never reached the outlet: pour more spheres)"
    return (" (the pile touched the outlet, then slumped below it once the funnel was emptied: the tangent-line "
            "angle reads low, the flank does not)")


if __name__ == "__main__":
    entry()
