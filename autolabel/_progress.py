"""A progress line for long batch work (frames done, frames/s, time left), and stage timings."""

from __future__ import annotations

import contextlib
import sys
import time

__all__ = ["Progress", "StageTimes"]


class Progress:
    """Frames done out of ``total``, with the rate and the time left, on ``stream`` (stderr).

    On a terminal the line is redrawn in place; otherwise a line is written every
    ``every_s`` seconds and at the end. Frames finished by an earlier run (:meth:`skip`)
    count as done but not toward the rate, so a resumed run's estimate stays honest.
    """

    def __init__(self, total: int, stream=None, every_s: float = 5.0):
        self.total, self.done, self.worked = total, 0, 0
        self.t0 = time.perf_counter()
        self.stream = stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.every_s, self._last = every_s, 0.0

    def skip(self, n: int) -> None:
        """``n`` frames that an earlier run finished."""
        self.done += n
        self._show("done before")

    def update(self, n: int, what: str = "") -> None:
        """``n`` more frames finished now; ``what`` is shown after the figures."""
        self.done += n
        self.worked += n
        self._show(what)

    def _show(self, what: str) -> None:
        elapsed = time.perf_counter() - self.t0
        rate = self.worked / elapsed if elapsed > 0 else 0.0
        eta = (self.total - self.done) / rate if rate > 0 else float("nan")
        line = f"{self.done}/{self.total} frames  {rate:5.1f} frames/s  ETA {eta:5.0f} s  {what}"
        if self.tty:
            self.stream.write("\r" + line.ljust(100))
            if self.done >= self.total:
                self.stream.write("\n")
        elif elapsed - self._last >= self.every_s or self.done >= self.total:
            self.stream.write(line + "\n")
            self._last = elapsed
        self.stream.flush()


class StageTimes:
    """Wall-clock seconds spent in each named stage of a run, accumulated.

    Examples
    --------
    >>> times = StageTimes()
    >>> with times("tips"):
    ...     pass
    >>> list(times.seconds)
    ['tips']
    """

    def __init__(self):
        self.seconds: dict[str, float] = {}

    @contextlib.contextmanager
    def __call__(self, stage: str):
        """Time the block as ``stage`` (added to what the stage took before)."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[stage] = self.seconds.get(stage, 0.0) + time.perf_counter() - t0
