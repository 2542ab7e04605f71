"""The coupling's deterministic benchmarks: the staggered DEM-FEM loop against monolithic
solves of the same models (quasi-static press, a sphere striking a tip) and the explicit
scheme's stability (docs/validation/coupling-convergence.md).

    python validation/coupling_benchmarks.py [--quick] [--only static,impact,stability] [--out DIR]
"""
from studsim.studies.coupling_benchmarks import main

if __name__ == "__main__":
    code = main()
    from dem.jit import end_process
    end_process(code or 0)  # no wait on the threading layer's shutdown (dem.jit.end_process)
