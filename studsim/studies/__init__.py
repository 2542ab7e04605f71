"""Studies built on :func:`studsim.run`: parameter sweeps on Dask (:mod:`.sweep`, with the
shape, calibration and particle-size analyses of their tables), coupling convergence
(:mod:`.convergence`) and the density calibration against the lab (:mod:`.calibrate`)."""
