"""Training logs in Caffe's format: parsed into tables (as Caffe's ``tools/extra/parse_log.py``), written as CSV,
and plotted (``msfnet-caffe plot-log``).

The lines read are the ones BVLC Caffe's solver writes (and :mod:`msfnet_caffe.solver` writes the same), with
or without glog's ``I1213 23:59:59.123456 12345 solver.cpp:218] `` prefix::

    Iteration 100 (2.5 iter/s, 40s/100 iters), loss = 0.52        (the older "Iteration 100, loss = 0.52" too)
        Train net output #0: loss_disp = 0.43 (* 1 = 0.43 loss)
    Iteration 100, lr = 0.0001
    Iteration 200, Testing net (#0)
        Test net output #0: epe = 1.9

A train row is made at each ``Iteration N, lr = r`` line (Caffe prints it right after the iteration's loss
and outputs) and holds the last loss and train outputs seen for that iteration; a test row at each block of
``Test net output`` lines after ``Testing net``. ``Seconds`` is the time since the log's first glog timestamp
(empty without timestamps; glog prints no year, so a log spanning New Year's Eve is read across it by adding
a year when the month goes back).
"""
from __future__ import annotations

import csv
import io
import math
import os
import re
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from pathlib import Path

from msfnet_caffe.files.atomic import atomic_path, write_atomically
from msfnet_caffe.errors import FileError

__all__ = ["LogTable", "TrainingLog", "parse_log", "plot_log", "write_csv", "write_png"]

_NUMBER = r"([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?|[-+]?(?:nan|inf))"
_PREFIX = re.compile(r"^[IWEF](\d\d)(\d\d) (\d\d):(\d\d):(\d\d(?:\.\d+)?)\s")
_ITERATION_LOSS = re.compile(r"Iteration (\d+)(?: \([^)]*\))?, loss = " + _NUMBER)
_LEARNING_RATE = re.compile(r"Iteration (\d+), lr = " + _NUMBER)
_TESTING = re.compile(r"Iteration (\d+), Testing net \(#(\d+)\)")
_OUTPUT = re.compile(r"(Train|Test) net output #(\d+): (\S+) = " + _NUMBER)


@dataclass
class LogTable:
    """Rows of one kind (train or test): ``columns`` in first-seen order, rows as dicts."""

    columns: list[str] = field(default_factory=lambda: ["NumIters", "Seconds", "LearningRate"])
    rows: list[dict[str, float]] = field(default_factory=list)

    def add(self, row: dict[str, float]) -> None:
        for key in row:
            if key not in self.columns:
                self.columns.append(key)
        self.rows.append(row)

    def column(self, name: str) -> list[float]:
        return [row.get(name, math.nan) for row in self.rows]


@dataclass
class TrainingLog:
    train: LogTable
    test: LogTable


def _timestamp(match: re.Match, previous: datetime | None) -> datetime:
    month, day, hour, minute, second = match.groups()
    stamp = datetime(2000, int(month), int(day), int(hour), int(minute)) + timedelta(seconds=float(second))
    if previous is not None:
        while stamp < previous - timedelta(days=1):  # glog has no year: the month went back over New Year
            stamp = stamp.replace(year=stamp.year + 1)
    return stamp


def parse_log(path: str | os.PathLike) -> TrainingLog:
    """Reads a Caffe-format training log (see the module docstring). Raises ValueError naming the file when it
    holds no training line at all."""
    path = Path(path)
    train, test = LogTable(), LogTable()
    start = last = None
    pending: dict[str, float] = {}
    testing: dict[str, float] | None = None
    learning_rate = math.nan
    with open(path, encoding="utf-8", errors="replace") as handle:
        for line in handle:
            prefix = _PREFIX.match(line)
            if prefix:
                last = _timestamp(prefix, last)
                start = start or last
            seconds = (last - start).total_seconds() if start is not None else math.nan
            body = line[prefix.end():] if prefix else line
            if match := _TESTING.search(body):
                if testing:
                    test.add(testing)
                testing = {"NumIters": int(match.group(1)), "Seconds": seconds, "LearningRate": learning_rate}
            elif match := _OUTPUT.search(body):
                kind, _, name, value = match.groups()
                if kind == "Train":
                    pending[name] = float(value)
                elif testing is not None:
                    testing[name] = float(value)
            elif match := _ITERATION_LOSS.search(body):
                pending = {"NumIters": int(match.group(1)), "loss": float(match.group(2))}
            elif match := _LEARNING_RATE.search(body):
                learning_rate = float(match.group(2))
                row = {"NumIters": int(match.group(1)), "Seconds": seconds, "LearningRate": learning_rate}
                row.update({k: v for k, v in pending.items() if k != "NumIters"})
                train.add(row)
                pending = {}
                if testing:
                    test.add(testing)
                    testing = None
    if testing:
        test.add(testing)
    if not train.rows and not test.rows:
        raise FileError(path, "no Caffe training lines ('Iteration N, lr = ...', 'Test net output ...') found")
    return TrainingLog(train, test)


def write_csv(table: LogTable, path: str | os.PathLike) -> Path:
    """One CSV with the table's columns (a value the row lacks, or NaN, is empty), written atomically."""
    path = Path(path)
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(table.columns)
    for row in table.rows:
        values = [row.get(name) for name in table.columns]
        writer.writerow(["" if v is None or (isinstance(v, float) and math.isnan(v)) else v for v in values])
    write_atomically(path, buffer.getvalue().encode("utf-8"))
    return path


def plot_log(log: TrainingLog, path: str | os.PathLike, title: str = "") -> Path:
    """A PNG with the training loss and outputs, the learning rate and the test outputs over iterations.

    Needs matplotlib (``pip install matplotlib``, or the package's ``[plot]`` extra)."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise ImportError("plotting a training log needs matplotlib: pip install matplotlib "
                          "(or pip install 'msfnet-caffe[plot]')") from None
    path = Path(path)
    panels = [("training loss", log.train, [c for c in log.train.columns if c not in ("NumIters", "Seconds",
                                                                                       "LearningRate")], True),
              ("learning rate", log.train, ["LearningRate"], False),
              ("test outputs", log.test, [c for c in log.test.columns if c not in ("NumIters", "Seconds",
                                                                                   "LearningRate")], False)]
    panels = [p for p in panels if p[1].rows and p[2]]
    figure, axes = plt.subplots(len(panels), 1, figsize=(8, 3 * len(panels)), sharex=True, squeeze=False)
    for axis, (label, table, columns, log_scale) in zip(axes[:, 0], panels):
        iterations = table.column("NumIters")
        for name in columns:
            axis.plot(iterations, table.column(name), label=name, linewidth=1)
        axis.set_ylabel(label)
        if log_scale and all(v > 0 for name in columns for v in table.column(name) if not math.isnan(v)):
            axis.set_yscale("log")
        axis.grid(True, alpha=0.3)
        if len(columns) > 1 or label == "test outputs":
            axis.legend(fontsize=7)
    axes[-1, 0].set_xlabel("iteration")
    if title:
        figure.suptitle(title)
    write_png(figure, path)
    return path


def write_png(figure, path: str | os.PathLike) -> None:
    """Lays out a matplotlib figure, writes it to the PNG ``path`` atomically and closes it (also on error)."""
    import matplotlib.pyplot as plt

    try:
        figure.tight_layout()
        with atomic_path(path, suffix=".png") as temporary:
            figure.savefig(temporary, dpi=100)
    finally:
        plt.close(figure)
