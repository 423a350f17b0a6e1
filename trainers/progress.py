"""A progress bar in simulated time, shown only when standard error is a terminal."""
from __future__ import annotations

import sys
import time
from typing import TextIO


class SimProgress:
    """``SimProgress(total_s)``; call ``update(t)`` with the simulated time, ``close()`` at the end."""

    def __init__(self, total_s: float, label: str = "", stream: TextIO | None = None,
                 enabled: bool | None = None, min_interval_s: float = 0.2):
        self.total = float(total_s)
        self.label = label
        self.stream = stream or sys.stderr
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self.min_interval = min_interval_s
        self._start = time.perf_counter()
        self._last = 0.0

    def update(self, t: float) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if now - self._last < self.min_interval and t < self.total:
            return
        self._last = now
        frac = min(max(t / self.total, 0.0), 1.0) if self.total > 0 else 1.0
        width = 30
        bar = "#" * int(frac * width) + "-" * (width - int(frac * width))
        wall = now - self._start
        rtf = t / wall if wall > 0 else float("inf")
        self.stream.write(f"\r{self.label} [{bar}] {t:7.2f}/{self.total:.2f} s sim  {rtf:6.1f}x real time")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()
