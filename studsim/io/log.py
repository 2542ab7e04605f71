"""The package's messages: the ``studsim`` logger (what a run is doing before and between
its progress bars), shown on stderr by the command line (``-v`` for more, ``--quiet`` for
warnings only) and kept in each run's ``run.log``."""
from __future__ import annotations

import logging
import sys
from contextlib import contextmanager
from pathlib import Path

logger = logging.getLogger("studsim")


def configure(level: int = logging.INFO):
    """Show the logger's messages on stderr at ``level`` (once; later calls set the level)."""
    logger.setLevel(min(level, logging.INFO))
    for h in logger.handlers:
        if getattr(h, "studsim_console", False):
            h.setLevel(level)
            return
    h = logging.StreamHandler(sys.stderr)
    h.setFormatter(logging.Formatter("studsim: %(message)s"))
    h.setLevel(level)
    h.studsim_console = True
    logger.addHandler(h)


@contextmanager
def run_log(folder: Path):
    """Copy the logger's messages into ``folder/run.log`` (with times) while the block runs."""
    if logger.level == logging.NOTSET or logger.level > logging.INFO:
        logger.setLevel(logging.INFO)
    h = logging.FileHandler(Path(folder) / "run.log", mode="a", encoding="utf-8")
    h.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    h.setLevel(logging.INFO)
    logger.addHandler(h)
    try:
        yield
    finally:
        logger.removeHandler(h)
        h.close()
