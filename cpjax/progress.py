"""A one-line progress bar with elapsed time and ETA on stderr (impure: writes the terminal)."""

from __future__ import annotations

import sys
import time


class Progress:
    """`update(n)` adds n done items, `show(done)` sets the count; both redraw the bar, and the
    line ends when the count reaches `total`. Items before `start` (a resumed run) do not
    count towards the rate, so the ETA stays honest."""

    def __init__(self, total: int, label: str, start: int = 0, enabled: bool = True):
        self.total, self.label, self.start, self.enabled = total, label, start, enabled
        self.done, self.t0 = start, time.time()

    def update(self, n: int, note: str = "") -> None:
        self.show(self.done + n, note)

    def show(self, done: int, note: str = "") -> None:
        self.done = done
        if not self.enabled:
            return
        el = time.time() - self.t0
        frac = (done - self.start) / max(self.total - self.start, 1)
        eta = el / frac - el if frac > 0 else 0.0
        bar = "#" * int(30 * done / max(self.total, 1))
        sys.stderr.write(f"\r{self.label} [{bar:30s}] {done}/{self.total} {el:6.1f}s eta {eta:6.1f}s {note}")
        sys.stderr.flush()
        if done >= self.total:
            sys.stderr.write("\n")

    def close(self) -> None:
        """End the line early (an error mid-run)."""
        if self.enabled and self.done < self.total:
            sys.stderr.write("\n")
