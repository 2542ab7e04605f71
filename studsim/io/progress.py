"""The one progress bar of every long job (runs, settling, sweeps): ``tqdm.auto``, so it
draws in a terminal and in a notebook; a disabled bar does nothing.  A run also keeps its
progress in its staging folder (:class:`ProgressFile`), where a sweep reads the progress of the
runs it waits on."""
from __future__ import annotations

import json
import time
from pathlib import Path

#: the file a running run keeps its progress in, in its staging folder (removed when it ends)
PROGRESS_FILE = "progress.json"


class Progress:
    """A bar over ``total`` units (``unit``: step, run), with a description (the phase) and
    a status text after the count; ``enabled`` false: all calls do nothing."""

    def __init__(self, total: int, enabled: bool = True, unit: str = "step", desc: str | None = None,
                 smoothing: float = 0.1):
        self.bar = None
        if enabled:
            from tqdm.auto import tqdm
            self.bar = tqdm(total=total, unit=unit, desc=desc, dynamic_ncols=True, smoothing=smoothing)

    def phase(self, name: str):
        if self.bar:
            self.bar.set_description(name)

    def status(self, text: str):
        if self.bar:
            self.bar.set_postfix_str(text)

    def update(self, n: int):
        if self.bar:
            self.bar.update(n)

    def update_to(self, done: int):
        """Move the bar to ``done`` units (for callbacks that report a running total)."""
        if self.bar:
            self.bar.update(done - self.bar.n)

    def close(self):
        if self.bar:
            self.bar.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class ProgressFile:
    """A run's progress, kept in ``folder``/:data:`PROGRESS_FILE` at most every ``every_s``:
    the phase, the steps done and planned, and the steps a second over this process's part of
    the phase (so a sweep can say how far each of its running runs is and how long it has left).
    The first update of a phase is written at once."""

    def __init__(self, folder, every_s: float = 10.0):
        self.path = Path(folder) / PROGRESS_FILE
        self.every_s = float(every_s)
        self._last = -1e300
        self._mark = None  # (phase, steps, time) where the rate is counted from
        self._written = None  # the phase last written

    def update(self, phase: str, done: int, total: int, force: bool = False):
        now = time.perf_counter()
        if self._mark is None or self._mark[0] != phase or done < self._mark[1]:
            self._mark = (phase, done, now)
        if not force and now - self._last < self.every_s and phase == self._written:
            return  # (a new phase is written at once)
        self._last, self._written = now, phase
        dt = now - self._mark[2]
        rate = (done - self._mark[1]) / dt if dt > 0 and done > self._mark[1] else None
        from .outputs import atomic_write_text
        try:
            atomic_write_text(self.path, json.dumps({"phase": phase, "steps_done": int(done),
                                                     "steps_total": int(total), "steps_per_s": rate}) + "\n")
        except OSError:
            pass  # progress is a courtesy: a full disk must not end the run here

    def remove(self):
        self.path.unlink(missing_ok=True)


def read_progress(folder) -> dict | None:
    """The progress a run keeps in its staging ``folder``, or None (none yet, or unreadable)."""
    try:
        return json.loads((Path(folder) / PROGRESS_FILE).read_text())
    except (OSError, ValueError):
        return None


def describe_progress(p: dict | None) -> str:
    """``p`` (:func:`read_progress`) in a few words: "rotate 41 %, about 1.8 h left"."""
    if not p or not p.get("steps_total"):
        return "starting"
    frac = min(1.0, p["steps_done"] / p["steps_total"])
    text = f"{p['phase']} {100 * frac:.0f} %"
    rate = p.get("steps_per_s")
    if rate and p["phase"] != "settle":
        left = (p["steps_total"] - p["steps_done"]) / rate
        text += f", about {left / 3600:.1f} h left" if left >= 5400 else f", about {left / 60:.0f} min left"
    return text
