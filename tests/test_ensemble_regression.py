"""The ensemble regression benchmark's verdicts (validation/ensemble_regression.py): the same
bits, a change of round-off (other samples, no metric apart), a change of the physics."""
import importlib.util
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("ensemble_regression", ROOT / "validation" / "ensemble_regression.py")
er = importlib.util.module_from_spec(spec)
spec.loader.exec_module(er)


def _rows(rng, shift=0.0):
    return [{"seed": s, **{k: float(rng.normal(10.0 + (shift if k == "average_torque_Nmm" else 0.0), 1.0))
                           for k in er.METRICS}} for s in er.SEEDS]


def test_the_three_verdicts():
    rec = {"rows": _rows(np.random.default_rng(1))}
    ok, text = er.compare(rec, [dict(r) for r in rec["rows"]], 0.01)
    assert ok and "the same bits" in text
    ok, text = er.compare(rec, _rows(np.random.default_rng(2)), 0.01)
    assert ok and "a change of round-off" in text
    ok, text = er.compare(rec, _rows(np.random.default_rng(3), shift=3.0), 0.01)  # 3 sd: 7 SE over 12 seeds
    assert not ok and "the physics changed: average_torque_Nmm" in text
