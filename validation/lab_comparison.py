"""A seed ensemble of the rotation beside the thesis's lab figures (Tables 4.1, 5.1 and
the App. D targets): ``lab_comparison.{md,json,png}``.

    studsim run cases/infill-rotation-calibrated --seeds 1-5 --out runs/calibrated
    python validation/lab_comparison.py runs/calibrated/ensemble.json --out validation/results/calibrated
"""
import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from studsim.studies.lab_comparison import from_ensemble  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ensemble", help="ensemble.json of studsim run CASE --seeds ...")
    ap.add_argument("--out", default="out/lab-comparison")
    ap.add_argument("--turf", choices=("infill", "grass+infill"), default="infill",
                    help="the lab column of Tables 4.1 and 5.1 (and the App. D targets) to compare with")
    a = ap.parse_args(argv)
    from_ensemble(Path(a.ensemble), Path(a.out), turf=a.turf)
    print((Path(a.out) / "lab_comparison.md").read_text())


if __name__ == "__main__":
    main()
