"""scikit-fem linear-elastic model of studs, sole plate and foot proxy: the model
(:mod:`fem.model`), its materials, solvers, the condensation onto the loaded surface
(:mod:`fem.condensation`) and the verification against beam theory (:mod:`fem.verification`)."""
