"""Re-make the grain-size study's report from the runs archived so far, without running any.

``python validation/grain_size_report.py [SWEEP_DIR] [OUT] [NAME]`` (defaults: ``studies/grain-size``,
``validation/results``, ``grain_size``): reads each finished run's summary from the sweep's archive
(``results/``) and writes ``NAME.md``, ``NAME.png`` and ``NAME.csv`` (one row per run) as the
sweep's own analysis does; the sizes not run yet are left out.  The levelled study:
``python validation/grain_size_report.py studies/grain-size-levelled validation/results grain_size_levelled``.
"""
from __future__ import annotations

import shutil
import sys
import tempfile
from pathlib import Path

from studsim.studies.sweep import finished_row, load_sweep, write_tables


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    sweep_dir = Path(argv[0]) if argv else Path("studies/grain-size")
    out = Path(argv[1]) if len(argv) > 1 else Path("validation/results")
    name = argv[2] if len(argv) > 2 else "grain_size"
    sw = load_sweep(sweep_dir / "sweep.toml")
    rows = {r["run_id"]: row for r in sw["runs"] if (row := finished_row(r, sw["archive"] / r["run_id"])) is not None}
    print(f"{len(rows)} of {len(sw['runs'])} runs archived in {sw['archive']}")
    with tempfile.TemporaryDirectory() as tmp:
        write_tables(sw, Path(tmp), rows)
        for ext in ("md", "png"):
            shutil.copyfile(Path(tmp) / f"grain_size.{ext}", out / f"{name}.{ext}")
        shutil.copyfile(Path(tmp) / "sweep.csv", out / f"{name}.csv")
    print(f"wrote {name}.md, {name}.png and {name}.csv in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
