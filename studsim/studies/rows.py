"""Helpers over a sweep's or an ensemble's rows (one dict per run, as ``sweep.csv``): which
metric family the runs report, and the mean and spread of a column."""
from __future__ import annotations

import numpy as np


def metric_key(rows) -> str:
    """``torque_Nmm`` when every run is a rotation, else ``force_N`` (pushes)."""
    kinds = {r.get("kind") for r in rows}
    return "torque_Nmm" if kinds <= {"rotation"} else "force_N"


def mean_std(vals) -> dict:
    """Mean, sample standard deviation and count of the finite values of ``vals``."""
    a = np.array([v for v in vals if v is not None and np.isfinite(v)], float)
    if not len(a):
        return {"mean": None, "std": None, "n": 0}
    return {"mean": float(a.mean()), "std": float(a.std(ddof=1)) if len(a) > 1 else 0.0, "n": int(len(a))}
