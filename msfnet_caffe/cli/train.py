"""``msfnet-caffe train``: Caffe's ``caffe train`` on the :class:`~msfnet_caffe.solver.Solver`.

``train(solver, weights=..., snapshot=..., gpu=...)`` does what ``tools/caffe.cpp``'s ``train()`` does:

- ``--snapshot`` and ``--weights`` together are an error ("Give a snapshot to resume training or weights to
  finetune but not both."); ``--weights a,b`` (or the solver's own ``weights`` fields, unless ``--snapshot`` or
  ``--weights`` is given) copies each file into the nets by layer name;
- the device: ``--gpu N``, ``--gpu all``, ``--gpu cpu``; without ``--gpu`` the solver file's ``solver_mode: GPU``
  / ``device_id`` when it sets solver_mode, else the CPU (:func:`~msfnet_caffe.solver.select_device`);
- SIGINT and SIGHUP request ``sigint_effect`` (default ``stop``: the solver stops after the current iteration
  and, with ``snapshot_after_train``, snapshots) and ``sighup_effect`` (default ``snapshot``: snapshot and go on);
  ``none`` ignores the signal. As in Caffe's SignalHandler the handler only sets a flag that the solver polls.
  Beyond Caffe, SIGTERM (``kill``, ``timeout``, systemd, SLURM's preemption) requests ``sigterm_effect``
  (default ``stop``, like Ctrl-C), so that a terminated run leaves a snapshot to resume from. A signal that is
  ignored when training starts (SIGINT in a process started in the background, SIGHUP under ``nohup``) stays
  ignored, as Python leaves it;
- ``--snapshot X.solverstate`` restores (weights, history, iteration, and the side file's RNG / data state);
- then ``Solve()``, logging ``Starting Optimization`` and ``Optimization Done.``.

Beyond Caffe, for runs that must not end in a wrong state:

- the run holds the lock of its ``snapshot_prefix`` (:class:`~msfnet_caffe.solver.SnapshotPrefixLock`, an
  advisory ``flock`` on ``<prefix>.lock``) from before iteration 0 to its end: a second run with the same prefix
  stops at its start, naming the first; holding it, the run removes the temporary files that killed snapshot
  writers of this prefix left (``.<prefix>_iter_N.*.tmp``);
- ``nonfinite_effect`` (``--nonfinite_effect``): ``stop`` (the default) ends the run with a
  :class:`~msfnet_caffe.solver.DivergenceError` at the first loss or parameter that is inf or NaN, before any
  snapshot of that state; ``none`` trains on, as Caffe does;
- however the run ends (an error included), its data workers end with it.

Data-parallel under ``torchrun`` (``RANK``, ``WORLD_SIZE``, ... set; see
:mod:`msfnet_caffe.solver.distributed`): with more than one rank, the process group is initialised (NCCL on
CUDA, gloo on the CPU), rank ``local_rank`` of a node uses ``cuda:local_rank`` (``--gpu all`` or the solver's
GPU mode) or entry ``local_rank`` of ``--gpu 0,1,...``; the prototxt's batch is each rank's. Rank 0 logs, shows
the progress line and writes snapshots; the other ranks log warnings and errors only, tagged ``[rank r]``.
Rank 0's signals decide for all ranks. torchrun starts its workers in their own sessions; a signal it receives
(Ctrl-C's SIGINT, SIGTERM, SIGHUP) it forwards to every worker, then ends the run (SIGKILL after its shutdown
timeout, 30 s: the snapshot must be written by then). So Ctrl-C on torchrun has the ``sigint_effect`` and
SIGTERM the ``sigterm_effect``, on every rank at the same iteration; a SIGHUP meant to snapshot and go on is
sent to rank 0's process. ``collective_timeout`` (minutes) bounds every wait for the other ranks, rank 0's test passes
included. A single-process torchrun (``WORLD_SIZE=1``) builds no process group.

Logging: every ``msfnet_caffe`` logger at INFO goes to stderr in glog's format,
``I0102 15:04:05.123456 12345 core.py:301] Iteration 20, lr = 0.0001`` (level letter, month-day, time, thread
id, source file:line; the message text is Caffe's). ``quiet`` shows warnings and errors only.

Progress line: ``[iter 1200/350000 0.3%] 3.21 iter/s, ETA 1d 06:12:40, loss 0.123`` on stderr, redrawn in place
(at most every 0.2 s) when stderr is a terminal; ``progress=True`` forces it elsewhere, as a plain line at most
every 2 s plus the last one; ``progress=False`` turns it off. Log lines clear it first, so they never mix.
"""
from __future__ import annotations

import datetime
import logging
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from contextlib import ExitStack, contextmanager
from typing import TextIO

import torch

from msfnet_caffe.errors import UsageError
from msfnet_caffe.runtime.progress import StatusLine, duration
from msfnet_caffe.solver import (
    DataParallelGroup,
    LaunchEnvironment,
    SnapshotPrefixLock,
    Solver,
    SolverAction,
    SolverError,
    read_solver_parameter,
    remove_stale_temporaries,
    select_device,
)

__all__ = ["EFFECTS", "NONFINITE_EFFECTS", "GlogFormatter", "ProgressLine", "SignalHandler", "train"]

log = logging.getLogger("msfnet_caffe.cli.train")

# caffe.cpp's -sigint_effect / -sighup_effect values.
EFFECTS = {"stop": SolverAction.STOP, "snapshot": SolverAction.SNAPSHOT, "none": SolverAction.NONE}
# --nonfinite_effect: whether a loss or parameter that is inf or NaN stops the run (Solver.stop_on_nonfinite).
NONFINITE_EFFECTS = {"stop": True, "none": False}


class GlogFormatter(logging.Formatter):
    """glog's line prefix: ``Lmmdd hh:mm:ss.uuuuuu TTTTT file:line] message``."""

    _LETTERS = {logging.DEBUG: "I", logging.INFO: "I", logging.WARNING: "W", logging.ERROR: "E",
                logging.CRITICAL: "F"}

    def __init__(self, tag: str = ""):
        super().__init__()
        self.tag = tag  # after the prefix (``[rank 1] ``), so rank 0's lines stay Caffe's

    def format(self, record: logging.LogRecord) -> str:
        when = datetime.datetime.fromtimestamp(record.created)
        letter = self._LETTERS.get(record.levelno, "I")
        prefix = (f"{letter}{when:%m%d %H:%M:%S}.{when.microsecond:06d} {threading.get_native_id():>5} "
                  f"{record.filename}:{record.lineno}] {self.tag}")
        text = prefix + record.getMessage()
        if record.exc_info:
            text += "\n" + self.formatException(record.exc_info)
        return text


class ProgressLine(StatusLine):
    """The progress line (see the module docstring): rate over this run, ETA to ``max_iter``."""

    def __init__(self, stream: TextIO, max_iter: int, *, in_place: bool, min_interval: float | None = None):
        super().__init__(stream, in_place=in_place, min_interval=min_interval)
        self.max_iter = max_iter
        self._start: tuple[float, int] | None = None

    def start(self, iteration: int) -> None:
        self._start = (time.perf_counter(), iteration)

    def text(self, iteration: int, loss: float, now: float) -> str:
        started, first = self._start if self._start is not None else (now, iteration)
        elapsed = now - started
        done = iteration - first
        rate = done / elapsed if elapsed > 0 else 0.0
        remaining = max(self.max_iter - iteration, 0)
        eta = duration(remaining / rate) if rate > 0 else "?"
        percent = 100.0 * iteration / self.max_iter if self.max_iter else 100.0
        return (f"[iter {iteration}/{self.max_iter} {percent:.1f}%] {rate:.3g} iter/s, ETA {eta}, "
                f"loss {float(loss):.6g}")

    def update(self, solver: Solver, *, force: bool = False) -> None:
        if self.due(force):
            self.show(self.text(solver.iter, solver.smoothed_loss, time.perf_counter()))


class _ProgressAwareHandler(logging.StreamHandler):
    """A log handler that clears the progress line before each record and redraws it after."""

    def __init__(self, stream: TextIO, progress: ProgressLine | None):
        super().__init__(stream)
        self.progress = progress

    def emit(self, record: logging.LogRecord) -> None:
        if self.progress is not None:
            self.progress.clear()
        super().emit(record)
        if self.progress is not None:
            self.progress.redraw()


class SignalHandler:
    """Caffe's SignalHandler, with SIGTERM too: SIGINT, SIGHUP and SIGTERM only set a flag; :meth:`check` (the
    solver's action request) returns the effect of a pending signal (SIGHUP first, as Caffe, then SIGINT, then
    SIGTERM) and clears it. ``stopped_by`` is the last signal whose effect was a stop. A context manager that
    installs its handlers and puts the previous ones back (signals can only be handled on the main thread;
    elsewhere nothing is installed and a warning is logged).

    A signal that is ignored when the context is entered stays ignored, as Python leaves SIGINT ignored in a
    process started in the background (``cmd &`` in a script, ``nohup``, cron): whoever started the process asked
    for that; one INFO line says so."""

    def __init__(self, sigint_effect: str = "stop", sighup_effect: str = "snapshot", sigterm_effect: str = "stop"):
        for name, effect in (("sigint_effect", sigint_effect), ("sighup_effect", sighup_effect),
                             ("sigterm_effect", sigterm_effect)):
            if effect not in EFFECTS:
                raise UsageError(f"Invalid signal effect \"{effect}\" was specified for {name} (known: "
                                 f"{', '.join(EFFECTS)})")
        self.effects = {signal.SIGINT: EFFECTS[sigint_effect], signal.SIGTERM: EFFECTS[sigterm_effect]}
        if hasattr(signal, "SIGHUP"):
            self.effects[signal.SIGHUP] = EFFECTS[sighup_effect]
        self.stopped_by: signal.Signals | None = None
        self._pending: set[int] = set()
        self._previous: dict[int, object] = {}

    def _handle(self, signum, frame) -> None:
        self._pending.add(signum)

    def check(self) -> SolverAction:
        for signum in (getattr(signal, "SIGHUP", None), signal.SIGINT, signal.SIGTERM):
            if signum in self._pending:
                self._pending.discard(signum)
                if self.effects[signum] is SolverAction.STOP:
                    self.stopped_by = signal.Signals(signum)
                return self.effects[signum]
        return SolverAction.NONE

    def __enter__(self) -> "SignalHandler":
        if threading.current_thread() is not threading.main_thread():
            log.warning("not on the main thread: SIGINT / SIGHUP / SIGTERM keep their default behaviour")
            return self
        for signum in self.effects:
            if signal.getsignal(signum) is signal.SIG_IGN:
                log.info("%s is ignored in this process (started in the background?): it stays ignored",
                         signal.Signals(signum).name)
                continue
            self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for signum, previous in self._previous.items():
            signal.signal(signum, previous)
        self._previous.clear()


@contextmanager
def _logging_to(stream: TextIO, progress: ProgressLine | None, quiet: bool, tag: str = ""):
    """Routes the ``msfnet_caffe`` loggers to ``stream`` in glog's format for the duration of a run."""
    root = logging.getLogger("msfnet_caffe")
    handler = _ProgressAwareHandler(stream, progress)
    handler.setFormatter(GlogFormatter(tag))
    previous_level = root.level
    root.addHandler(handler)
    root.setLevel(logging.WARNING if quiet else logging.INFO)
    try:
        yield
    finally:
        root.removeHandler(handler)
        root.setLevel(previous_level)


def _device_lines(device: torch.device, parallel: DataParallelGroup | None) -> None:
    if device.type == "cpu":
        log.info("Use CPU.")
    else:
        log.info("Using GPUs %d", device.index)
        log.info("GPU %d: %s", device.index, torch.cuda.get_device_name(device))
    if parallel is not None:
        log.info("Data-parallel training on %d ranks (%s): each rank runs the net's batch, the effective batch is "
                 "%d times it", parallel.world_size, parallel.backend, parallel.world_size)


def _require_memory(model, device) -> None:
    """Stops before the first iteration, in one line, when an iteration would not fit in the free memory: the
    train net's forward + backward and a test net's forward (the train net's blobs are still held while it
    tests), estimated from the shapes (:meth:`msfnet_caffe.net.Net.memory_estimate`). The parameters and the
    solver's history are allocated by now, so they are no longer part of what is needed."""
    from msfnet_caffe.runtime.memory import require_fits

    need = model.net.memory_estimate().training
    need += max((net.memory_estimate().forward for net in model.test_nets), default=0)
    require_fits(need, f"an iteration of net '{model.net.name}' (forward + backward, and a test pass)",
                 "lower the batch_size or the crop of the data layer, or train where more memory is free", device)


def train(solver: str, *, weights: Sequence[str] = (), snapshot: str | None = None, gpu: str | None = None,
          sigint_effect: str = "stop", sighup_effect: str = "snapshot", sigterm_effect: str = "stop",
          signals: SignalHandler | None = None, progress: bool | None = None, quiet: bool = False,
          stream: TextIO | None = None, collective_timeout: float | None = None,
          callbacks: Sequence[Callable[[Solver], None]] = (), nonfinite_effect: str = "stop") -> Solver:
    """Runs ``caffe train`` (see the module docstring) and returns the solver after ``Solve()``.

    ``weights``: weights files (each may be a comma-separated list); ``snapshot``: a ``.solverstate`` to resume;
    ``gpu``: the ``--gpu`` value; ``signals``: a :class:`SignalHandler` to use instead of one made from the three
    effects (its ``stopped_by`` then tells the caller why training stopped); ``progress``: None = only on a terminal; ``stream``: where the log and the
    progress line go (default stderr). Under torchrun this is one rank of a data-parallel run;
    ``collective_timeout``: minutes a rank waits in a collective (torch's default when None).
    ``callbacks``: called with the solver after every iteration, after the progress line's update, on every
    rank (the demo's time projection is one). ``nonfinite_effect``: ``stop`` or ``none`` (see the module
    docstring).
    """
    stream = stream if stream is not None else sys.stderr
    if nonfinite_effect not in NONFINITE_EFFECTS:
        raise UsageError(f"Invalid effect \"{nonfinite_effect}\" was specified for nonfinite_effect (known: "
                         f"{', '.join(NONFINITE_EFFECTS)})")
    if snapshot and weights:
        raise SolverError("Give a snapshot to resume training or weights to finetune but not both.")
    if collective_timeout is not None and not collective_timeout > 0:
        raise SolverError(f"--collective_timeout must be a positive number of minutes, got {collective_timeout}")
    launch = LaunchEnvironment.from_environ()
    rank = launch.rank if launch is not None else 0
    tag = f"[rank {rank}] " if rank else ""
    handler = signals if signals is not None else SignalHandler(sigint_effect, sighup_effect, sigterm_effect)
    in_place = stream.isatty() if hasattr(stream, "isatty") else False
    show_progress = rank == 0 and (in_place if progress is None else progress)
    quiet = quiet or rank > 0
    line = None
    with ExitStack() as cleanup:
        with _logging_to(stream, None, quiet, tag):
            spec = read_solver_parameter(solver)
            device = select_device(gpu, spec, launch=launch)
            parallel = None
            if launch is not None and launch.world_size > 1:
                timeout = None if collective_timeout is None else datetime.timedelta(minutes=collective_timeout)
                parallel = DataParallelGroup.from_torchrun(device, environment=launch, timeout=timeout)
                cleanup.callback(parallel.close)
            _device_lines(device, parallel)
            model = Solver(spec, device=device, weights=[] if snapshot or weights else None, parallel=parallel,
                           stop_on_nonfinite=NONFINITE_EFFECTS[nonfinite_effect])
            # However the run ends, its data workers end with it (an error included: a loader left open would
            # otherwise be joined at interpreter exit).
            cleanup.callback(model.close)
            _require_memory(model, device)
            if rank == 0:  # the rank that writes snapshots
                cleanup.enter_context(SnapshotPrefixLock(spec.snapshot_prefix))
                remove_stale_temporaries(spec.snapshot_prefix)
            if show_progress:
                line = ProgressLine(stream, spec.params.max_iter, in_place=in_place)
                model.callbacks.append(line.update)
            model.callbacks.extend(callbacks)
        with _logging_to(stream, line, quiet, tag), handler:
            model.action_request = handler.check
            if snapshot:
                log.info("Resuming from %s", snapshot)
                model.restore(snapshot)
            elif weights:
                model.load_weights(weights)
            log.info("Starting Optimization")
            try:
                if line is not None:
                    line.start(model.iter)
                model.solve()
                if line is not None:
                    line.update(model, force=True)
            finally:
                if line is not None:
                    line.close()
            log.info("Optimization Done.")
    return model
