"""scikit-fem linear-elastic model of studs, sole plate and foot proxy (not yet built)."""
