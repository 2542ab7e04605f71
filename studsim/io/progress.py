"""The one progress bar of every long job (runs, settling, sweeps): ``tqdm.auto``, so it
draws in a terminal and in a notebook; a disabled bar does nothing."""
from __future__ import annotations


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
