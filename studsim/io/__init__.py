"""Outputs: the atomic writer and the output folder's life cycle (:mod:`.outputs`), field
exports for ParaView (:mod:`.fields`), off-screen renders (:mod:`.render`), plots
(:mod:`.plots`) and the progress bar (:mod:`.progress`)."""
