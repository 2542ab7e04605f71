"""A case's run at a given step, as a scene to time: the benchmarks' way to measure the scenes
the cases run (the studs in the bed, a rotation under way) rather than a bed at rest.

:func:`make_state` runs the case ``warm_steps`` steps into its motion and keeps the checkpoint
(``STATE.npz`` and its resolved configuration ``STATE.toml``), so that two checkouts time the
same state; :func:`load_scene` rebuilds the scene from it (the walls from the configuration,
the rest from the checkpoint) as a resumed run does.
"""
from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def make_state(case: str, sets: list[str], warm_steps: int, state: Path) -> Path:
    """Run ``cases/<case>`` (or a case path) with ``sets`` for ``warm_steps`` steps of its motion
    and keep the checkpoint as ``state`` (and ``state.with_suffix('.toml')``); returns ``state``."""
    import studsim
    path = Path(case) if Path(case).exists() else ROOT / "cases" / case
    state = Path(state)
    with tempfile.TemporaryDirectory() as td:
        out = Path(td) / "run"
        print(f"making the state: {warm_steps} steps into {path.name}'s motion (kept in {state})", flush=True)
        studsim.run(str(path), sets, out=out, progress=True, stop_after_steps=warm_steps)
        staging = out.with_name("run.partial")
        state.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(staging / "checkpoint.npz", state)
        shutil.copy(staging / "config.resolved.toml", state.with_suffix(".toml"))
    return state


def load_scene(state: Path):
    """The scene of the checkpoint ``state`` (with ``state.with_suffix('.toml')`` beside it), as
    a resumed run rebuilds it: the walls placed and moving as they were, the lists not yet built."""
    from studsim.config import load_case
    from studsim.runner import make_driver
    from studsim.stud_run import STEEL, base_scene, load_checkpoint, open_checkpoint
    state = Path(state)
    cfg_path = state.with_suffix(".toml")
    cfg = load_case(cfg_path)[0]
    scene = base_scene(cfg)
    d = open_checkpoint(state)
    make_driver(cfg).add_walls(scene, STEEL, float(d["meta"][4]))  # where the tips started
    load_checkpoint(state, scene, cfg_path.read_text(), d)
    return scene
