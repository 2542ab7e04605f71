"""The DEM-FEM coupling: the stud wall drivers (:mod:`.driver`: the interface and the
kinematic bracket), the staggered loop (:mod:`.staggered`: explicit and implicit
schemes with Aitken relaxation, the explicit scheme's fallback, the recorder of the coupled
quantities) and its settings (:mod:`.settings`).  It knows :mod:`dem` and :mod:`fem`;
neither of them knows it."""
