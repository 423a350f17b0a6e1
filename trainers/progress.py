"""A progress bar in simulated time, shown only when standard error is a terminal.

The line appears when the bar is made: before the loop it names what the run is doing
(:meth:`SimProgress.phase`: tuning, building the plant); from the loop's first samples on it shows
the simulated time, the real-time factor and the estimated time left (ETA), from the rate measured
since the loop began (a resumed run: since it resumed).
"""
from __future__ import annotations

import sys
import time
from typing import Callable, Optional, TextIO


def format_eta(seconds: float) -> str:
    """``m:ss`` (``h:mm:ss`` from an hour on) of a non-negative number of seconds; ``--:--`` for
    an unknown one (NaN or infinite)."""
    if not (seconds >= 0 and seconds != float("inf")):
        return "--:--"
    s = int(round(seconds))
    h, rest = divmod(s, 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


class SimProgress:
    """``SimProgress(total_s)``; ``phase(text)`` before the loop, ``update(t)`` with the simulated
    time (the loop calls it every sample: it redraws at most every ``min_interval_s``), ``close()``
    at the end. ``clock``: the wall clock in seconds (``time.perf_counter``)."""

    def __init__(self, total_s: float, label: str = "", stream: Optional[TextIO] = None,
                 enabled: Optional[bool] = None, min_interval_s: float = 0.2,
                 clock: Callable[[], float] = time.perf_counter):
        self.total = float(total_s)
        self.label = label
        self.stream = stream or sys.stderr
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self.min_interval = min_interval_s
        self.clock = clock
        self._start = clock()
        self._last = -float("inf")
        self._t0: Optional[float] = None     # simulated time at the loop's first update
        self._w0 = 0.0                       # wall time then
        self._width = 0                      # length of the line drawn last (a shorter one pads it)
        self._draw(f"{self.label} starting")

    def phase(self, text: str) -> None:
        """Show what the run does before its loop (``tuning the learning rate``, ...)."""
        self._draw(f"{self.label} {text} ({self.clock() - self._start:.0f} s)")

    def eta(self, t: float, now: Optional[float] = None) -> float:
        """Estimated wall seconds to ``total`` at simulated time ``t`` (NaN before any progress)."""
        now = self.clock() if now is None else now
        if self._t0 is None or t <= self._t0:
            return float("nan")
        return max(self.total - t, 0.0) * (now - self._w0) / (t - self._t0)

    def update(self, t: float) -> None:
        now = self.clock()
        if self._t0 is None:
            self._t0, self._w0 = float(t), now
        if not self.enabled or (now - self._last < self.min_interval and t < self.total):
            return
        self._last = now
        frac = min(max(t / self.total, 0.0), 1.0) if self.total > 0 else 1.0
        width = 30
        bar = "#" * int(frac * width) + "-" * (width - int(frac * width))
        wall = now - self._w0
        rtf = f"{(t - self._t0) / wall:6.1f}x real time" if wall > 0 and t > self._t0 else "       - real time"
        self._draw(f"{self.label} [{bar}] {t:7.2f}/{self.total:.2f} s sim  {rtf}  ETA {format_eta(self.eta(t, now))}")

    def _draw(self, line: str) -> None:
        if not self.enabled:
            return
        self.stream.write("\r" + line + " " * max(self._width - len(line), 0))
        self.stream.flush()
        self._width = len(line)

    def close(self) -> None:
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()
