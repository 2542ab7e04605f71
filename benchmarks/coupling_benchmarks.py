"""The coupling's deterministic benchmarks: the staggered DEM-FEM loop against monolithic
solves of the same models (quasi-static press, a sphere striking a tip) and the explicit
scheme's stability (docs/validation/coupling-convergence.md).

    python benchmarks/coupling_benchmarks.py [--quick] [--only static,impact,stability] [--out DIR]
"""
import sys

from studsim.studies.coupling_benchmarks import main

if __name__ == "__main__":
    sys.exit(main())
