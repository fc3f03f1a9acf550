"""Console output of long runs: progress bars, log records beside them, and stage timings.

A progress bar is a ``tqdm`` bar on a terminal or in a notebook, and a plain line every few
seconds elsewhere (a log file, a CI console), so that a redirected run still says how far it
got without filling the file with redrawn bars. Work that an earlier run finished is the
bar's ``initial`` count: it shows as done but never as work done now, so the rate and the
time left of a resumed run are those of the frames labelled now.

:func:`console_logging` is what a command-line program installs around its work: log
records (and Python warnings, as log records: the message, not the source line that raised
it) go to stderr without breaking a bar that is being drawn.
"""

from __future__ import annotations

import contextlib
import logging
import sys
import time
import warnings
from collections.abc import Iterator

__all__ = ["CountProgress", "LineProgress", "StageTimes", "console_logging", "progress_bar"]

#: The package's logger; every module logs under it (``autolabel.label``, ``autolabel.parallel``, ...).
LOGGER = "autolabel"


def _in_notebook() -> bool:
    # Running in a Jupyter kernel, not merely having imported ipykernel (nbclient does).
    ipython = sys.modules.get("IPython")
    shell = ipython.get_ipython() if ipython is not None else None
    return type(shell).__name__ == "ZMQInteractiveShell"


def progress_bar(total: int | None, initial: int = 0, desc: str | None = None, unit: str = "frame",
                 enabled: bool = True, stream=None, every_s: float = 5.0):
    """Make a progress bar of ``total`` items of which ``initial`` were done before this run.

    Parameters
    ----------
    total : items in all (``None`` when unknown, e.g. the frames of a video).
    initial : items finished by an earlier run: counted as done, not toward the rate.
    desc : what is counted (shown before the figures).
    unit : the item's name.
    enabled : ``False`` gives a bar that shows nothing.
    stream : where the bar goes (default ``sys.stderr``).
    every_s : seconds between two lines when ``stream`` is not a terminal.

    Returns
    -------
    An object with ``update(n)``, ``set_postfix_str(text)``, ``close()`` and ``n`` (items
    done): a ``tqdm`` bar (``tqdm.auto``: a widget in a notebook) on a terminal or in a
    notebook, else a :class:`LineProgress`.
    """
    stream = stream if stream is not None else sys.stderr
    if not enabled:
        from tqdm import tqdm

        return tqdm(total=total, initial=initial, disable=True)
    if _in_notebook() or (hasattr(stream, "isatty") and stream.isatty()):
        from tqdm.auto import tqdm

        return tqdm(total=total, initial=initial, desc=desc, unit=unit, file=stream, dynamic_ncols=True)
    return LineProgress(total, initial, desc, unit, stream, every_s)


class LineProgress:
    """Items done out of ``total``, with the rate and the time left, as a line every ``every_s`` seconds.

    What :func:`progress_bar` gives where no bar can be drawn (``stream`` is a file or a
    pipe). The rate counts only the items of :meth:`update`, never ``initial``.
    """

    def __init__(self, total: int | None, initial: int = 0, desc: str | None = None, unit: str = "frame",
                 stream=None, every_s: float = 5.0):
        self.total, self.n, self.initial = total, initial, initial
        self.desc, self.unit, self.postfix = desc, unit, ""
        self.stream = stream if stream is not None else sys.stderr
        self.every_s = every_s
        self.t0 = time.perf_counter()
        self._last, self._shown_n = self.t0, -1

    @property
    def rate(self) -> float:
        """Items per second done by this run."""
        elapsed = time.perf_counter() - self.t0
        return (self.n - self.initial) / elapsed if elapsed > 0 else 0.0

    def update(self, n: int = 1) -> None:
        """``n`` more items done now."""
        self.n += n
        if self.total is not None and self.n >= self.total:
            self._show()
        elif time.perf_counter() - self._last >= self.every_s:
            self._show()

    def set_postfix_str(self, text: str = "", refresh: bool = True) -> None:
        """Text shown after the figures (e.g. the session being labelled)."""
        del refresh  # a line is shown at the next update
        self.postfix = text

    def close(self) -> None:
        """Stop; the last line is shown if the count moved since it was."""
        if self._shown_n != self.n:
            self._show()

    def _show(self) -> None:
        rate = self.rate
        left = (self.total - self.n) / rate if self.total is not None and rate > 0 else float("nan")
        of = f"/{self.total}" if self.total is not None else ""
        head = f"{self.desc}: " if self.desc else ""
        tail = f"  {self.postfix}" if self.postfix else ""
        self.stream.write(f"{head}{self.n}{of} {self.unit}s  {rate:.2f} {self.unit}s/s  {left:.0f} s left{tail}\n")
        self.stream.flush()
        self._last, self._shown_n = time.perf_counter(), self.n


class CountProgress:
    """A ``progress(done, total)`` callback that draws a bar (:func:`~autolabel.preprocess.preprocess_session`'s).

    The bar (:func:`progress_bar`) is made at the first call, when the total is known;
    :meth:`close` ends it.
    """

    def __init__(self, desc: str, enabled: bool = True):
        self.desc, self.enabled, self.bar = desc, enabled, None

    def __call__(self, done: int, total: int | None) -> None:
        if self.bar is None:
            self.bar = progress_bar(total, desc=self.desc, enabled=self.enabled)
        self.bar.update(done - self.bar.n)

    def close(self) -> None:
        """End the bar, if one was drawn."""
        if self.bar is not None:
            self.bar.close()


class _BarSafeHandler(logging.Handler):
    """Write records through ``tqdm.write``, which lifts a bar being drawn out of the way."""

    def __init__(self, stream):
        super().__init__()
        self.stream = stream

    def emit(self, record: logging.LogRecord) -> None:
        from tqdm import tqdm

        try:
            tqdm.write(self.format(record), file=self.stream)
        except Exception:  # noqa: BLE001 - logging must never raise
            self.handleError(record)


def _warning_record(message, category, filename, lineno, file=None, line=None) -> None:
    """``warnings.showwarning`` replacement: a warning becomes a log record of its message."""
    del file, line
    ours = (getattr(category, "__module__", "") or "").startswith(LOGGER)
    text = str(message) if ours else f"{category.__name__}: {message} ({filename}:{lineno})"
    logging.getLogger(LOGGER if ours else "py.warnings").warning("%s", text)


@contextlib.contextmanager
def console_logging(level: int | str = logging.WARNING, stream=None) -> Iterator[None]:
    """Send log records of ``level`` and above (``autolabel`` loggers), and warnings, to ``stream``.

    Other libraries' records show from ``WARNING`` on (and at ``DEBUG`` when ``level`` is
    ``DEBUG``). Records read ``autolabel: <message>`` (``autolabel <level>: ...`` for
    warnings and errors). Everything is put back as it was on leaving the block.

    Examples
    --------
    >>> with console_logging("INFO"):
    ...     logging.getLogger("autolabel.label").info("labelling 3 sessions")
    """
    level = logging.getLevelName(level.upper()) if isinstance(level, str) else level
    if not isinstance(level, int):
        raise ValueError(f"unknown log level {level!r}")
    handler = _BarSafeHandler(stream if stream is not None else sys.stderr)
    handler.setFormatter(_Formatter())
    root, ours = logging.getLogger(), logging.getLogger(LOGGER)
    saved = root.level, ours.level, warnings.showwarning
    root.addHandler(handler)
    root.setLevel(logging.DEBUG if level <= logging.DEBUG else logging.WARNING)
    ours.setLevel(level)
    warnings.showwarning = _warning_record
    try:
        yield
    finally:
        root.removeHandler(handler)
        root.setLevel(saved[0])
        ours.setLevel(saved[1])
        warnings.showwarning = saved[2]


class _Formatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        kind = "" if record.levelno < logging.WARNING else f" {record.levelname.lower()}"
        text = f"autolabel{kind}: {record.getMessage()}"
        if record.exc_info:
            text += "\n" + self.formatException(record.exc_info)
        return text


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

    def add(self, seconds) -> None:
        """Add the stage seconds of another part of the run (e.g. a worker's, per chunk)."""
        for stage, s in seconds.items():
            self.seconds[stage] = self.seconds.get(stage, 0.0) + s
