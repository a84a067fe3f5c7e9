"""A status line on a stream: redrawn in place on a terminal (``\\r`` and erase-line), one line per update
elsewhere, at most one update per ``min_interval`` seconds (0.2 s on a terminal, 2 s elsewhere) unless forced.
``clear`` / ``redraw`` let other output (log lines, result rows) pass above it. The training progress line
(:mod:`msfnet_caffe.cli.train`) and the progress bar (:class:`ProgressBar`: ``infer``, ``test``, the demo's
evaluation, and through :func:`progress_callback` ``crl-filter`` and ``synthetic``) are texts on it; nothing else
draws ``\\r`` lines; :class:`ResultPrinter` prints result rows around the bar.
"""
from __future__ import annotations

import time
from typing import Callable, TextIO

__all__ = ["ProgressBar", "ResultPrinter", "StatusLine", "duration", "erase_line", "progress_bar",
           "progress_callback"]


def duration(seconds: float) -> str:
    """``H:MM:SS``, with ``Dd `` in front beyond a day."""
    seconds = int(round(seconds))
    days, rest = divmod(seconds, 86400)
    hours, rest = divmod(rest, 3600)
    minutes, secs = divmod(rest, 60)
    clock = f"{hours:02d}:{minutes:02d}:{secs:02d}" if days else f"{hours}:{minutes:02d}:{secs:02d}"
    return f"{days}d {clock}" if days else clock


ERASE_LINE = "\r\x1b[K"  # back to the line's start, erase it


def erase_line(stream: TextIO) -> None:
    """Erases what a status line drew in place on ``stream`` (a terminal; elsewhere nothing), so that a line of
    other output does not share its line. For output that does not hold the :class:`StatusLine` itself."""
    if stream.isatty():
        stream.write(ERASE_LINE)


class StatusLine:
    """The line itself: :meth:`due` throttles (at most one draw per ``min_interval``: 0.2 s in place, 2 s as
    plain lines), :meth:`show` draws a text at once (in place, or as a line), :meth:`clear`, :meth:`redraw`,
    :meth:`close`."""

    def __init__(self, stream: TextIO, *, in_place: bool, min_interval: float | None = None):
        self.stream = stream
        self.in_place = in_place
        self.min_interval = min_interval if min_interval is not None else (0.2 if in_place else 2.0)
        self._shown = ""
        self._last_draw = float("-inf")

    def due(self, force: bool = False) -> bool:
        """Whether an update now would be drawn (and, if so, counts it as drawn)."""
        now = time.perf_counter()
        if not force and now - self._last_draw < self.min_interval:
            return False
        self._last_draw = now
        return True

    def show(self, text: str) -> None:
        self._shown = text
        self.stream.write((ERASE_LINE + text) if self.in_place else text + "\n")
        self.stream.flush()

    def clear(self) -> None:
        """Erases the line drawn in place (before other output)."""
        if self.in_place and self._shown:
            self.stream.write(ERASE_LINE)
            self.stream.flush()

    def redraw(self) -> None:
        if self.in_place and self._shown:
            self.stream.write(self._shown)
            self.stream.flush()

    def close(self) -> None:
        if self.in_place and self._shown:
            self.stream.write("\n")
            self.stream.flush()
        self._shown = ""


class ProgressBar(StatusLine):
    """``[ 12/200]   6% |##....| 1.3 pair/s ETA 0:02:25 name`` (pairs done, the last one's name) on ``stream``:
    redrawn in place on a terminal (at most 5 times a second), else one line every ``min_interval`` seconds (2 by
    default); the last pair is always shown."""

    WIDTH = 24

    def __init__(self, total: int, stream: TextIO, *, in_place: bool, min_interval: float | None = None,
                 unit: str = "pair"):
        super().__init__(stream, in_place=in_place, min_interval=min_interval)
        self.total = total
        self.unit = unit
        self._start = time.perf_counter()

    def text(self, done: int, name: str, now: float) -> str:
        elapsed = now - self._start
        rate = done / elapsed if elapsed > 0 else 0.0
        fraction = done / self.total if self.total else 1.0
        filled = int(self.WIDTH * fraction)
        eta = duration((self.total - done) / rate) if rate > 0 else "?"
        digits = len(str(self.total))
        return (f"[{done:{digits}d}/{self.total}] {100 * fraction:3.0f}% |{'#' * filled}{'.' * (self.WIDTH - filled)}| "
                f"{rate:.3g} {self.unit}/s ETA {eta} {name}")

    def update(self, done: int, name: str = "") -> None:
        if self.due(force=done >= self.total):
            self.show(self.text(done, name, time.perf_counter()))


def progress_bar(total: int, progress: bool | None, stream: TextIO, *, unit: str = "pair") -> ProgressBar | None:
    """The bar for ``total`` pairs (or other ``unit`` s) on ``stream``, as ``--progress`` / ``--no-progress``
    choose it: None draws it only when ``stream`` is a terminal, True also elsewhere (as plain lines), False never
    (returns None)."""
    on_terminal = stream.isatty()
    if progress is False or (progress is None and not on_terminal):
        return None
    return ProgressBar(total, stream, in_place=on_terminal, unit=unit)


def progress_callback(progress: bool | None, stream: TextIO, *, unit: str) -> Callable[[int, int], None]:
    """A ``progress(done, total)`` callback (what the one-off jobs, e.g. the CRL filter and the synthetic
    generator, report through) drawing :func:`progress_bar`'s bar, closed once ``done`` reaches ``total``."""
    bar: ProgressBar | None = None
    started = False

    def update(done: int, total: int) -> None:
        nonlocal bar, started
        if not started:
            bar, started = progress_bar(total, progress, stream, unit=unit), True
        if bar is not None:
            bar.update(done)
            if done >= total:
                bar.close()

    return update


class ResultPrinter:
    """Prints result lines to ``out`` around a progress bar (None: none) on the same or another stream: the bar
    drawn in place is erased first and redrawn after, so rows and bar never share a line of a terminal."""

    def __init__(self, out: TextIO, bar: ProgressBar | None):
        self.out, self.bar = out, bar

    def __call__(self, line: str) -> None:
        if self.bar is not None:
            self.bar.clear()
        print(line, file=self.out, flush=True)
        if self.bar is not None:
            self.bar.redraw()
