"""Compare two stud designs the way a result should be reported: an ensemble of seeds each,
the mean and standard error of each metric, the difference with its standard error and
Welch's p, and a figure of it all.

    python examples/compare_studs.py                          # round vs wedge, 5 seeds, the thesis case
    python examples/compare_studs.py --stl my-stud.stl        # round vs your design (STL in mm)
    python examples/compare_studs.py --quick                  # a few seconds: 2 seeds of cases/quick-rotation
    python examples/compare_studs.py --layout four.csv --set protocol.time_scale=3   # both on your layout, faster

Writes ``compare_studs.png`` (each design's seeds, mean ± SE, the difference ± SE and p per
metric, the studs' count, volume and height) and ``compare_studs.csv`` into ``--out``
(default ``runs/compare``), each design's runs in a folder of its own there.  A seed already
finished with the same configuration is read, not run again; a changed STL is a new design
(its folder is named by the file's content), so an edited file is never compared as the old one.
"""
from __future__ import annotations

import argparse
import hashlib
from pathlib import Path

import studsim

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0].replace("\n", " "),
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="\n\n".join(__doc__.split("\n\n")[1:]))
    ap.add_argument("--stl", help="your stud design (STL, millimetres) instead of the wedge")
    ap.add_argument("--seeds", type=int, default=None, help="seeds per design (default 5; with --quick 2)")
    ap.add_argument("--quick", action="store_true", help="the few-second demonstration case (2 seeds unless --seeds)")
    ap.add_argument("--layout", help="a layout CSV (studs.layout_file: x_mm, y_mm, turn_deg per stud) for both designs")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="any case key for both designs, as studsim run --set (repeatable)")
    ap.add_argument("--out", default="runs/compare", help="folder of the designs' runs, the figure and the table")
    a = ap.parse_args(argv)
    case = ROOT / "cases" / ("quick-rotation" if a.quick else "infill-rotation")
    seeds = list(range(1, (a.seeds if a.seeds is not None else 2 if a.quick else 5) + 1))
    common = list(a.set) + ([f"studs.layout_file={studsim_str(Path(a.layout).resolve())}"] if a.layout else [])
    if a.stl:
        digest = hashlib.sha256(Path(a.stl).read_bytes()).hexdigest()[:10]
        other = (f"{Path(a.stl).stem}-{digest}", [f"studs.mesh_file={studsim_str(Path(a.stl).resolve())}"])
    else:
        other = ("wedge", ['studs.shape="wedge"'])
    designs = [("round", ['studs.shape="round"']), other]
    out = Path(a.out)
    for name, sets in designs:
        studsim.ensemble(case, [*common, *sets], seeds, out=out / name)
    (na, _), (nb, _) = designs
    res = studsim.compare(out / na, out / nb)
    for k, v in res.items():
        verdict = "exceeds" if v["exceeds_2se"] else "is within"
        print(f"{k}: {na} {v['a_mean']:.4g} +- {v['a_se']:.2g}, {nb} {v['b_mean']:.4g} +- {v['b_se']:.2g}; "
              f"difference {v['difference']:+.4g} +- {v['difference_se']:.2g}, {verdict} 2 SE, Welch p = "
              f"{v['welch_p']:.3g}")
    from studsim.io.plots import compare_figure
    compare_figure(out / na, out / nb, res, out / "compare_studs.png")
    with open(out / "compare_studs.csv", "w") as fh:
        fh.write("metric,design_a,mean_a,se_a,design_b,mean_b,se_b,difference,difference_se,welch_p,seeds\n")
        for k, v in res.items():
            fh.write(",".join([k, na, *(repr(float(v[x])) for x in ("a_mean", "a_se")), nb,
                               *(repr(float(v[x])) for x in ("b_mean", "b_se", "difference", "difference_se",
                                                             "welch_p")), str(len(seeds))]) + "\n")
    print(out / "compare_studs.png")
    return res


def studsim_str(p: Path) -> str:
    """A path as a --set string value (quoted TOML)."""
    return '"' + str(p).replace("\\", "\\\\").replace('"', '\\"') + '"'


if __name__ == "__main__":
    main()
