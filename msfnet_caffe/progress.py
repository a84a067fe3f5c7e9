"""A status line on a stream: redrawn in place on a terminal (``\\r`` and erase-line), one line per update
elsewhere, at most one update per ``min_interval`` seconds (0.2 s on a terminal, 2 s elsewhere) unless forced.
``clear`` / ``redraw`` let other output (log lines) pass above it. The training progress line
(:mod:`msfnet_caffe.train`) and the inference progress bar (:mod:`msfnet_caffe.predict`) are two texts on it.
"""
from __future__ import annotations

import time
from typing import TextIO

__all__ = ["StatusLine", "duration"]


def duration(seconds: float) -> str:
    """``H:MM:SS``, with ``Dd `` in front beyond a day."""
    seconds = int(round(seconds))
    days, rest = divmod(seconds, 86400)
    hours, rest = divmod(rest, 3600)
    minutes, secs = divmod(rest, 60)
    clock = f"{hours:02d}:{minutes:02d}:{secs:02d}" if days else f"{hours}:{minutes:02d}:{secs:02d}"
    return f"{days}d {clock}" if days else clock


class StatusLine:
    """The line itself: :meth:`show` draws a text (throttled), :meth:`clear`, :meth:`redraw`, :meth:`close`."""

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
        self.stream.write(("\r\x1b[K" + text) if self.in_place else text + "\n")
        self.stream.flush()

    def clear(self) -> None:
        """Erases the line drawn in place (before other output)."""
        if self.in_place and self._shown:
            self.stream.write("\r\x1b[K")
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
