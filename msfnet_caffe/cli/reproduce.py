"""``msfnet-caffe reproduce``: the Scene Flow rows of the paper's Tables 2-5 by one command, trained, tested and
set beside the paper's figures, resumable after any interruption.

Rows (:data:`ROWS`): MSFNet, its six ablations and DispNetC; ``rows`` picks some, ``seeds`` how many seeds each
(``K``, or ``ROW=K`` entries: ``1,msfnet=3``). Seed s sets the solver's ``random_seed`` (the fillers) and the
training StereoData's ``seed`` (its order and crops). Each (row, seed) is a *job* with a folder
``DIR/<row>/seed<s>/`` holding what ran and what came of it:

- ``solver.prototxt`` and ``train.prototxt``: the files the job trains with, for a reader to open;
- ``snap_iter_<N>.*``: the solver's snapshots (once the job is tested, its final one only, unless
  ``keep_snapshots``: ``--keep-snapshots``); ``train.log``: its log, Caffe's lines, every run's appended;
  ``timing.json``: the training time so far and when each snapshot was written;
- ``test.txt`` / ``test.csv``: ``msfnet-caffe test``'s table of the final snapshot on the held-out split, with
  the row's deploy net from ``prototxt/``; ``result.json``: the job's figures, written last.

Two scales, one pipeline (:data:`SCALES`):

- ``paper``: each row's solver in ``prototxt/`` as it is (Adam, 350k iterations, batch 2, 384 × 768 crops), with
  only ``net``, ``snapshot_prefix`` and ``random_seed`` changed, and its train net with the Scene Flow root and
  lists given (``--root``, ``--train-list``, ``--test-list``: the CRL-filtered lists of ``crl-filter``); tested on
  the test list as the paper (valid ground truth 0 < d < 192).
- ``cpu``: every row alike on the synthetic set (``--root``, default ``data/synthetic``, generated as the demo's
  when absent), with one schedule (:data:`CPU_SCHEDULE`, chosen once from MSFNet's own learning curve; the
  paper's policy shape, step halvings, at a fraction of the iterations), batch 2, 128 × 128 crops; tested on the
  set's TEST frames whole, every pixel with ground truth. ``docs/reproduction.md`` records the choices.

Preemption: SIGINT / SIGTERM stop the running job after its snapshot (as ``train``), SIGHUP snapshots it; the
command then exits with 128 + the signal. Re-run the same command, after that or after a ``kill -9`` of the whole
process group: finished jobs (``result.json``) are kept, an unfinished one goes on from its last snapshot
(exactly: the solver's resume is bit for bit), a job whose test did not finish is tested again.
``DIR/manifest.json`` records what was asked; a re-run with other arguments is refused, naming the difference.
Several ``reproduce`` processes may work on one DIR at once (one per GPU, or ``--processes``): each job is one
process's from its first snapshot read to its result (``DIR/<row>/seed<s>/job.lock``, a ``flock`` that the kernel
releases when its process ends, however it ends), and a job another process holds is left to it.

``--gpu N`` trains and tests every job on device N, ``--gpu all`` starts one such process per visible CUDA device
(:func:`reproduce` with ``gpu="all"``): the jobs run side by side, one per device, each with the paper's batch,
rather than one after another data-parallel (which would multiply the batch by the devices). On the CPU,
``--processes N`` (``processes``) starts N processes side by side in the same way, each with 1/N of this process's
threads (``torch.get_num_threads()``, which ``OMP_NUM_THREADS`` sets): a small net's iteration does not keep
every core busy, so two single-threaded jobs on two cores train 1.08-1.36 times the iterations per second of one
two-threaded job (``benchmarks/bench_side_by_side.py``, docs/reproduction.md).

Output, rewritten after every job: ``results.csv`` (one line per job: iterations, training seconds, > 3 px, EPE,
the machine; the training seconds are those of the iterations that led to the final snapshot: a resumed run
goes on from the time recorded with its snapshot, so work an interruption lost is not counted), ``table.md``
(the paper's layout: the paper's figures beside the measured mean ± sd over seeds, then for every ordering of
errors the paper claims whether the measured means order the same way, and by how many seed standard deviations)
and ``table.png`` (matplotlib, the ``[plot]`` extra). Both show the *constant baseline* (``constant.json``,
computed once before the first job): the held-out figures of one disparity everywhere, the training set's median
ground truth, the constant that minimises the rows' L1 loss; a row near it has not learned to match.
"""
from __future__ import annotations

import csv
import dataclasses
import datetime
import io
import json
import math
import os
import signal
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TextIO

import numpy as np

from msfnet_caffe.files.atomic import write_atomically
from msfnet_caffe.errors import MissingFileError, MsfnetCaffeError, UsageError
from msfnet_caffe.runtime.progress import duration, erase_line

__all__ = ["CLAIMS", "CPU_SCHEDULE", "ROWS", "SCALES", "Claim", "Job", "ReproduceStopped", "Row", "parse_seeds",
           "reproduce", "summarise"]

PROTOTXT = Path(__file__).resolve().parents[2] / "prototxt"
MANIFEST = "manifest.json"
MANIFEST_FORMAT = "msfnet-caffe reproduce manifest"
RESULT = "result.json"
CONSTANT = "constant.json"
BASELINE_FRAMES = 500  # training frames whose median ground truth is the constant baseline's disparity


@dataclasses.dataclass(frozen=True)
class Row:
    """One Scene Flow row of the paper: its name (``--rows``), the table and line it stands for, its files in
    ``prototxt/`` and the paper's > 3 px (%) and EPE (px)."""

    name: str
    table: str
    description: str
    train: str
    deploy: str
    solver: str
    paper_bad3: float
    paper_epe: float


ROWS: dict[str, Row] = {row.name: row for row in (
    Row("msfnet", "Tables 2-5", "MSFNet", "msfnet_train.prototxt", "msfnet_deploy.prototxt",
        "solver_sceneflow.prototxt", 5.05, 1.58),
    Row("no_guidance", "Table 2", "without the guidance mechanism", "msfnet_no_guidance_train.prototxt",
        "msfnet_no_guidance_deploy.prototxt", "solver_sceneflow_no_guidance.prototxt", 8.93, 2.15),
    Row("local_details_only", "Table 3 row 1", "local details only", "msfnet_local_details_only_train.prototxt",
        "msfnet_local_details_only_deploy.prototxt", "solver_sceneflow_local_details_only.prototxt", 7.28, 1.94),
    Row("local_prior_only", "Table 3 row 2", "local prior feature only", "msfnet_local_prior_only_train.prototxt",
        "msfnet_local_prior_only_deploy.prototxt", "solver_sceneflow_local_prior_only.prototxt", 6.51, 2.00),
    Row("prior_in_sgrm", "Table 3 row 3", "both, and the local prior in SGRM", "msfnet_prior_in_sgrm_train.prototxt",
        "msfnet_prior_in_sgrm_deploy.prototxt", "solver_sceneflow_prior_in_sgrm.prototxt", 5.27, 1.61),
    Row("1stack", "Table 4", "one stack", "msfnet_1stack_train.prototxt", "msfnet_1stack_deploy.prototxt",
        "solver_sceneflow_1stack.prototxt", 5.38, 1.63),
    Row("2stacks", "Table 4", "two stacks", "msfnet_2stacks_train.prototxt", "msfnet_2stacks_deploy.prototxt",
        "solver_sceneflow_2stacks.prototxt", 5.15, 1.61),
    Row("dispnetc", "Table 5", "DispNetC (quoted)", "dispnetc_train.prototxt", "dispnetc_deploy.prototxt",
        "solver_sceneflow_dispnetc.prototxt", 9.67, 1.84),
)}


@dataclasses.dataclass(frozen=True)
class Claim:
    """An ordering the paper claims: row ``worse`` has larger errors than row ``better``."""

    table: str
    worse: str
    better: str
    words: str


CLAIMS = (
    Claim("Table 2", "no_guidance", "msfnet", "the guidance mechanism helps"),
    Claim("Table 3", "local_details_only", "msfnet", "row 1 (local details only) above row 4 (MSFNet)"),
    Claim("Table 3", "local_prior_only", "msfnet", "row 2 (local prior only) above row 4"),
    Claim("Table 3", "prior_in_sgrm", "msfnet", "row 3 (prior also in SGRM) above row 4"),
    Claim("Table 4", "1stack", "2stacks", "one stack above two"),
    Claim("Table 4", "2stacks", "msfnet", "two stacks above three (MSFNet)"),
    Claim("Table 5", "dispnetc", "msfnet", "DispNetC above MSFNet"),
)

# The CPU scale's one schedule for every row (docs/reproduction.md): Adam at the demo's rate, halved at 1500 and
# 2500 iterations, 6000 in all. MSFNet's plateau is the constant baseline, and the rate does not shorten it; the
# iterations it takes to leave it depend on the seed: about 2000 for seed 1, 5500 for seed 3 (below 2 px first at
# 5500, measured by continuing its 3500-iteration run), so 6000 puts the slowest seed measured past it.
CPU_SCHEDULE = {"base_lr": 0.0005, "stepvalues": (1500, 2500), "gamma": 0.5, "max_iter": 6000, "snapshot": 250}
CPU_BATCH, CPU_CROP = 2, (128, 128)

SOLVER_TEMPLATE = """# {description}: the reproduction's {scale}-scale job, seed {seed} (msfnet-caffe reproduce).
net: "{net}"
type: "Adam"
base_lr: {base_lr:g}
momentum: 0.9
momentum2: 0.999
delta: 1e-08
lr_policy: "multistep"
{steps}gamma: {gamma:g}
max_iter: {max_iter}
weight_decay: 0.0004
display: {display}
average_loss: {display}
snapshot: {snapshot}
snapshot_prefix: "{prefix}"
solver_mode: CPU
random_seed: {seed}
"""


class ReproduceStopped(Exception):
    """A signal stopped the reproduction after the running job's snapshot; the command exits with 128 + it."""

    def __init__(self, signum: int):
        super().__init__(f"stopped by signal {signum}")
        self.signum = signum


def parse_seeds(text: str, rows: Sequence[str]) -> dict[str, int]:
    """``K`` (every row) and ``ROW=K`` entries, comma-separated (``1,msfnet=3``) → {row: seeds}."""
    seeds = {row: 1 for row in rows}
    for entry in (part.strip() for part in text.split(",") if part.strip()):
        name, _, count = entry.rpartition("=")
        try:
            value = int(count)
        except ValueError:
            value = 0
        if value < 1:
            raise UsageError(f"--seeds: {entry!r} is not a number of seeds >= 1 (K, or ROW=K)")
        if not name:
            seeds = {row: value for row in rows}
        elif name not in rows:
            raise UsageError(f"--seeds: {name!r} is not one of the rows run ({', '.join(rows)})")
        else:
            seeds[name] = value
    return seeds


@dataclasses.dataclass(frozen=True)
class Job:
    row: Row
    seed: int
    folder: Path

    @property
    def label(self) -> str:
        return f"{self.row.name} seed {self.seed}"

    @property
    def prefix(self) -> Path:
        return self.folder / "snap"


@dataclasses.dataclass
class Settings:
    """What a reproduction asks (the manifest holds all but ``gpu``, ``keep_snapshots``, ``side_by_side`` and
    ``out``). ``side_by_side``: the processes of ``--gpu all`` or ``--processes`` this one is of (the ETA shares
    the later jobs among them)."""

    scale: str
    out: Path
    rows: list[str]
    seeds: dict[str, int]
    root: str
    train_list: str | None = None
    test_list: str | None = None
    iterations: int | None = None
    test_pairs: int | None = None
    workers: int | None = None
    gpu: str | None = None
    keep_snapshots: bool = False
    side_by_side: int = 1

    def manifest(self) -> dict:
        # Paths as given (relative to the current directory, as Caffe's), so that a checkout elsewhere resumes;
        # the CPU schedule itself, so that a version of this program with another one does not mix its jobs in.
        schedule = _cpu_schedule(self.iterations) if self.scale == "cpu" else None
        return {"format": MANIFEST_FORMAT, "version": 1, "scale": self.scale, "rows": self.rows,
                "seeds": self.seeds, "root": self.root, "train_list": self.train_list, "test_list": self.test_list,
                "iterations": self.iterations, "test_pairs": self.test_pairs, "workers": self.workers,
                "schedule": None if schedule is None else {**schedule, "stepvalues": list(schedule["stepvalues"])}}

    def command_line(self, gpu: str | None, side_by_side: int) -> list[str]:
        """The ``reproduce`` arguments of these settings, on device ``gpu`` (None: the default), for one of
        ``side_by_side`` processes."""
        seeds = ",".join(f"{name}={count}" for name, count in self.seeds.items())
        args = ["reproduce", "--scale", self.scale, "--out", str(self.out), "--rows", ",".join(self.rows),
                "--seeds", seeds, "--root", self.root]
        for option, value in (("--gpu", gpu), ("--train-list", self.train_list), ("--test-list", self.test_list),
                              ("--iterations", self.iterations), ("--test-pairs", self.test_pairs),
                              ("--workers", self.workers), ("--side-by-side-of", side_by_side)):
            if value is not None:
                args += [option, str(value)]
        return args + (["--keep-snapshots"] if self.keep_snapshots else [])

    def jobs(self) -> list[Job]:
        """Seed 1 of every row first, then seed 2 of the rows that have it, ...: every row is measured once
        before any is measured again."""
        return [Job(ROWS[name], seed, self.out / name / f"seed{seed}")
                for seed in range(1, max(self.seeds.values()) + 1) for name in self.rows if seed <= self.seeds[name]]


# --- the jobs' files ---------------------------------------------------------------------------------------------

def _cpu_schedule(iterations: int | None) -> dict:
    """:data:`CPU_SCHEDULE`, or the same shape over ``iterations`` (the steps and snapshots scaled with it)."""
    if iterations is None:
        return dict(CPU_SCHEDULE)
    full = CPU_SCHEDULE["max_iter"]
    # Scaled steps that coincide are one (multistep's stepvalues must increase).
    steps = sorted({step * iterations // full for step in CPU_SCHEDULE["stepvalues"]})
    return {**CPU_SCHEDULE, "max_iter": iterations, "stepvalues": tuple(s for s in steps if 0 < s < iterations),
            "snapshot": max(1, CPU_SCHEDULE["snapshot"] * iterations // full)}


def _data_source(settings: Settings, seed: int):
    from msfnet_caffe.models import SCENEFLOW, SYNTHETIC

    if settings.scale == "cpu":
        source, train, test = SYNTHETIC, {"root": settings.root}, {"root": settings.root}
    else:
        source = SCENEFLOW
        train = {"root": settings.root, "list_file": settings.train_list}
        test = {"root": settings.root, "list_file": settings.test_list}
    train["seed"] = seed
    if settings.workers is not None:
        train["num_workers"] = test["num_workers"] = settings.workers
    return dataclasses.replace(source, train={**source.train, **train}, test={**source.test, **test})


def _train_net_text(settings: Settings, job: Job) -> str:
    from msfnet_caffe import models

    data = _data_source(settings, job.seed)
    if settings.scale == "cpu":
        return models.render(job.row.train, data=data, batch=CPU_BATCH, height=CPU_CROP[0], width=CPU_CROP[1])
    return models.render(job.row.train, data=data)


def _solver_text(settings: Settings, job: Job, net: Path) -> str:
    """The job's solver: the CPU schedule, or the row's paper solver with its net, prefix and seed changed."""
    if settings.scale == "cpu":
        schedule = _cpu_schedule(settings.iterations)
        return SOLVER_TEMPLATE.format(
            description=job.row.description, scale="cpu", seed=job.seed, net=net, prefix=job.prefix,
            base_lr=schedule["base_lr"], gamma=schedule["gamma"], max_iter=schedule["max_iter"],
            snapshot=schedule["snapshot"], display=min(100, max(1, schedule["max_iter"] // 25)),
            steps="".join(f"stepvalue: {step}\n" for step in schedule["stepvalues"]))
    from msfnet_caffe.proto import parse_file, to_text

    message = parse_file(PROTOTXT / job.row.solver)
    changed = {"net": str(net), "snapshot_prefix": str(job.prefix), "random_seed": job.seed}
    if settings.iterations is not None:
        changed["max_iter"] = settings.iterations
    message.fields = [entry for entry in message.fields if entry.name not in changed]
    for name, value in changed.items():
        message.add(name, value)
    return (f"# {job.row.description}: prototxt/{job.row.solver} for the reproduction's paper-scale job, seed "
            f"{job.seed} (net, snapshot_prefix, random_seed{', max_iter' if settings.iterations else ''} changed)\n"
            + to_text(message))


def _write_job_files(settings: Settings, job: Job) -> Path:
    """Writes the job's train net and solver (when they differ from what is there); the solver's path."""
    job.folder.mkdir(parents=True, exist_ok=True)
    net = job.folder / "train.prototxt"
    files = {net: _train_net_text(settings, job)}
    solver = job.folder / "solver.prototxt"
    files[solver] = _solver_text(settings, job, net)
    for path, text in files.items():
        if not path.is_file() or path.read_text() != text:
            write_atomically(path, text.encode())
    return solver


# --- preparing --------------------------------------------------------------------------------------------------

SCALES = ("cpu", "paper")


def _check_inputs(settings: Settings) -> None:
    """Everything a job reads exists, before any training (one line naming what does not)."""
    for name in settings.rows:
        row = ROWS[name]
        for file_name in (row.deploy, *((row.solver,) if settings.scale == "paper" else ())):
            if not (PROTOTXT / file_name).is_file():
                raise MissingFileError(str(PROTOTXT / file_name), f"reproduce row {name}", "not found")
    root = Path(settings.root)
    if settings.scale == "paper":
        if not root.is_dir():
            raise MissingFileError(settings.root, "reproduce --root", "no Scene Flow (FlyingThings3D) folder here: "
                                   "give --root DIR")
        for what, path in (("--train-list", settings.train_list), ("--test-list", settings.test_list)):
            if not Path(path).is_file():
                raise MissingFileError(path, f"reproduce {what}", "not found: write the CRL-filtered lists with "
                                       "msfnet-caffe crl-filter (docs/data.md)")


def _ensure_synthetic(settings: Settings, say: Callable[[str], None]) -> None:
    """The CPU scale's data: the synthetic set at ``root``, generated as the demo's when it is not there."""
    from msfnet_caffe.data.synthetic import MANIFEST as SET_MANIFEST, generate
    from msfnet_caffe.cli.demo import DATA_ARGUMENTS

    if (Path(settings.root) / SET_MANIFEST).is_file():
        return
    if Path(settings.root).exists() and any(Path(settings.root).iterdir()):
        raise UsageError(f"{settings.root}: not a synthetic set (no {SET_MANIFEST}); give --root an empty or "
                         f"missing folder to generate one, or a set made by msfnet-caffe synthetic")
    say(f"generating the synthetic set in {settings.root} (the demo's: {DATA_ARGUMENTS}) ...")
    generate(settings.root, **DATA_ARGUMENTS)


def _check_manifest(settings: Settings) -> None:
    """The first run writes DIR/manifest.json; a later one must ask the same."""
    path = settings.out / MANIFEST
    wanted = settings.manifest()
    if path.is_file():
        try:
            found = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as error:
            raise UsageError(f"{path}: not a reproduce manifest ({error})") from None
        if not isinstance(found, dict) or found.get("format") != MANIFEST_FORMAT:
            raise UsageError(f"{path}: not a reproduce manifest")
        differences = [f"{key} {found.get(key)!r} there, {value!r} now" for key, value in wanted.items()
                       if found.get(key) != value]
        if differences:
            raise UsageError(f"{path}: this folder holds a reproduction asked with other arguments ("
                             f"{'; '.join(differences)}): re-run it with the same ones, or give another --out")
        return
    settings.out.mkdir(parents=True, exist_ok=True)
    write_atomically(path, (json.dumps(wanted, indent=2) + "\n").encode())


# --- running a job ----------------------------------------------------------------------------------------------

def _snapshot_iteration(path: Path) -> int | None:
    """N of a snapshot file ``snap_iter_<N>.caffemodel`` / ``.solverstate`` / ``.resume.json``; None for another."""
    number = path.name.split(".")[0][len("snap_iter_"):]
    return int(number) if path.name.startswith("snap_iter_") and number.isdigit() else None


def _snapshot_iterations(job: Job) -> list[int]:
    return sorted(number for path in job.folder.glob("snap_iter_*.solverstate")
                  if (number := _snapshot_iteration(path)) is not None)


def _read_json(path: Path) -> dict | None:
    try:
        value = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as error:
        raise UsageError(f"{path}: unreadable ({error}); remove it to run that step again") from None
    return value if isinstance(value, dict) else None


class _Progress:
    """A Solver callback: at most every ``interval`` seconds, one line with the job, its iteration, the time
    per iteration measured in this run and the ETA of the job and of the whole reproduction; and the job's training
    time, kept in timing.json. ``later_jobs`` are the jobs still to do after this one, each (its iterations, its
    row's measured seconds per iteration, or None for a row not measured yet, taken as long as this one).

    The training time counts only the iterations that lead to the final snapshot: a run resumed from snapshot N
    goes on from the time recorded when N was written, so iterations that an interruption lost (after the last
    snapshot, or a whole run whose snapshots are gone) are not counted twice. Each run's time is counted from the
    end of its first iteration (building the net and the first, warming-up iteration are left out)."""

    def __init__(self, say: Callable[[str], None], job: Job, index: int, total: int, max_iter: int,
                 later_jobs: Sequence[tuple[int, float | None]], resumed_from: int | None, interval: float = 60.0,
                 side_by_side: int = 1):
        self.say, self.job, self.index, self.total = say, job, index, total
        self.max_iter, self.later, self.interval = max_iter, list(later_jobs), interval
        self.side_by_side = side_by_side
        self.timing = _JobTiming(job, resumed_from)
        self._start: tuple[float, int] | None = None
        self._last = 0.0

    def finish(self) -> None:
        """The training time so far, at the end of a training run (whatever ended it)."""
        if self._start is not None:
            self.timing.write(time.monotonic() - self._start[0])

    def __call__(self, solver) -> None:
        now = time.monotonic()
        if self._start is None:  # the prefix lock is held by now: the job's files are this run's
            self._start, self._last = (now, solver.iter), now
            self.timing.write(0.0)
            return
        snapshot = Path(f"{self.job.prefix}_iter_{solver.iter}.solverstate").is_file()
        if snapshot:
            self.timing.write(now - self._start[0], at_snapshot=solver.iter)
        if now - self._last < self.interval and solver.iter < self.max_iter:
            return
        # Kept as it goes: a run killed later loses at most an interval of it.
        if not snapshot:
            self.timing.write(now - self._start[0])
        self._last = now
        started, first = self._start
        per_iteration = (now - started) / max(solver.iter - first, 1)
        left = self.max_iter - solver.iter
        # Processes side by side share the later jobs (each as fast as this one: the same share of the machine).
        later = sum(iterations * (measured if measured is not None else per_iteration)
                    for iterations, measured in self.later) / self.side_by_side
        self.say(f"{self.job.label} (job {self.index} of {self.total}): iteration {solver.iter} of {self.max_iter}, "
                 f"{per_iteration:.2f} s per iteration; this job's ETA {duration(left * per_iteration)}, the "
                 f"reproduction's {duration(left * per_iteration + later)}")


class _JobTiming:
    """timing.json: ``training_seconds`` (the job's training time so far) and ``at_snapshot`` (that time when each
    snapshot was written, by iteration)."""

    def __init__(self, job: Job, resumed_from: int | None):
        self.path = job.folder / "timing.json"
        recorded = _read_json(self.path) or {}
        at_snapshot = recorded.get("at_snapshot", {})
        if resumed_from is None:
            self.base, self.at_snapshot = 0.0, {}
        else:
            # A timing.json written before at_snapshot existed has only the total: the best figure there is.
            self.base = at_snapshot.get(str(resumed_from), recorded.get("training_seconds", 0.0))
            self.at_snapshot = {k: v for k, v in at_snapshot.items() if int(k) <= resumed_from}

    def write(self, seconds_this_run: float, at_snapshot: int | None = None) -> None:
        total = self.base + seconds_this_run
        if at_snapshot is not None:
            self.at_snapshot[str(at_snapshot)] = total
        write_atomically(self.path, (json.dumps({"training_seconds": total, "at_snapshot": self.at_snapshot})
                                     + "\n").encode())


def _training_seconds(job: Job, max_iter: int) -> float:
    """The training time of the job's final snapshot (timing.json's total where it has no entry for it)."""
    timing = _read_json(job.folder / "timing.json") or {}
    return timing.get("at_snapshot", {}).get(str(max_iter), timing.get("training_seconds", 0.0))


def _train_job(settings: Settings, job: Job, solver_file: Path, progress_for: Callable[[int | None], _Progress],
               say) -> None:
    """Trains the job to its max_iter from its last snapshot, with ``progress_for(the snapshot's iteration or
    None)`` as its callback (which keeps its training time in timing.json)."""
    from msfnet_caffe.solver import read_solver_parameter
    from msfnet_caffe.cli.train import SignalHandler, train

    max_iter = read_solver_parameter(solver_file).params.max_iter
    done = _snapshot_iterations(job)
    last = done[-1] if done else None
    if last is not None and last >= max_iter:
        return
    snapshot = None if last is None else str(job.prefix) + f"_iter_{last}.solverstate"
    say(f"{job.label}: training {'from iteration ' + str(last) if last else 'from the start'} to {max_iter} "
        f"({solver_file}; log {job.folder / 'train.log'})")
    signals = SignalHandler()
    progress = progress_for(last)
    with open(job.folder / "train.log", "a", encoding="utf-8") as log:
        try:
            train(str(solver_file), snapshot=snapshot, gpu=settings.gpu, signals=signals, progress=False,
                  stream=log, callbacks=[progress])
        finally:
            progress.finish()
    if signals.stopped_by is not None:
        say(f"{job.label}: stopped by {signals.stopped_by.name} after its snapshot; re-run the same command to go on")
        raise ReproduceStopped(signals.stopped_by)


def _held_out(settings: Settings):
    """(the opened held-out set, the protocol, the number of pairs tested) of every job's test."""
    from msfnet_caffe.cli.evaluate import SceneFlowProtocol, open_dataset

    if settings.scale == "cpu":
        opened = open_dataset("synthetic", settings.root, split="TEST")
        protocol = SceneFlowProtocol(max_disparity=None)  # every pixel with ground truth (the demo's measure)
    else:
        opened = open_dataset("sceneflow", settings.root, list_file=settings.test_list)
        protocol = SceneFlowProtocol()
    total = len(opened.dataset) if settings.test_pairs is None else min(settings.test_pairs, len(opened.dataset))
    return opened, protocol, total


def _test_job(settings: Settings, job: Job, max_iter: int, machine: str) -> dict:
    """``msfnet-caffe test`` of the job's final snapshot on the held-out split; its result.json."""
    from msfnet_caffe.cli.evaluate import dataset_samples, evaluate
    from msfnet_caffe.cli.predict import NetMethod

    weights = f"{job.prefix}_iter_{max_iter}.caffemodel"
    opened, protocol, total = _held_out(settings)
    method = NetMethod(PROTOTXT / job.row.deploy, weights, device=_device(settings))
    text = io.StringIO()
    evaluation = evaluate(dataset_samples(opened.dataset, total), [method], protocol, title=opened.description,
                          total=total, out=text, csv_path=job.folder / "test.csv", progress=False)
    write_atomically(job.folder / "test.txt", text.getvalue().encode())
    mean = evaluation.accumulators[0].image_mean().all
    result = {"row": job.row.name, "seed": job.seed, "iterations": max_iter,
              "training_seconds": round(_training_seconds(job, max_iter), 1), "bad3": float(mean.bad[3.0]),
              "epe": float(mean.epe), "pairs": total, "machine": machine,
              "finished": datetime.datetime.now().isoformat(sep=" ", timespec="seconds")}
    write_atomically(job.folder / RESULT, (json.dumps(result, indent=2) + "\n").encode())
    return result


class _ConstantMethod:
    """Every pixel one disparity: the constant baseline's "method" (a DisparityMethod)."""

    name = "constant"

    def __init__(self, disparity: float):
        self.disparity = disparity
        self.label = f"constant {disparity:.2f} px"

    def predict(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        return np.full(left.shape[:2], self.disparity, dtype=np.float32)


def _constant_baseline(settings: Settings, say) -> dict:
    """DIR/constant.json, computed once: the held-out figures of predicting, everywhere, the median of the training
    set's ground truth (the pixels the test counts, in up to BASELINE_FRAMES evenly spaced frames, every second
    pixel each way). The median is the constant that minimises the L1 loss every row trains with, so it is what a
    net that has not learned to match tends to: a row near it has learned little more."""
    from msfnet_caffe.cli.evaluate import dataset_samples, evaluate, open_dataset
    from msfnet_caffe.metrics import valid_ground_truth

    path = settings.out / CONSTANT
    if (found := _read_json(path)) is not None:
        return found
    opened, protocol, total = _held_out(settings)
    if settings.scale == "cpu":
        training = open_dataset("synthetic", settings.root, split="TRAIN").dataset
    else:
        training = open_dataset("sceneflow", settings.root, list_file=settings.train_list).dataset
    frames = sorted({index * len(training) // BASELINE_FRAMES for index in range(BASELINE_FRAMES)}
                    if len(training) > BASELINE_FRAMES else range(len(training)))
    say(f"the constant baseline: the median ground truth of {len(frames)} training frames, tested on {total} pairs")
    values = []
    for index in frames:
        truth = training.get(index)["disparity"].numpy()[0, ::2, ::2]
        values.append(truth[valid_ground_truth(truth[None], protocol.max_disparity)[0]])
    median = float(np.median(np.concatenate(values)))
    evaluation = evaluate(dataset_samples(opened.dataset, total), [_ConstantMethod(median)], protocol,
                          title=opened.description, total=total, out=io.StringIO(), progress=False)
    mean = evaluation.accumulators[0].image_mean().all
    baseline = {"disparity": round(median, 4), "training_frames": len(frames), "bad3": float(mean.bad[3.0]),
                "epe": float(mean.epe), "pairs": total}
    write_atomically(path, (json.dumps(baseline, indent=2) + "\n").encode())
    return baseline


def _device(settings: Settings):
    """The test's device: ``--gpu``'s; without it the CPU at the CPU scale, and at the paper scale the device its
    solvers train on (``solver_mode: GPU``, device 0) where there is one."""
    import torch

    from msfnet_caffe.runtime.device import select_device

    if settings.gpu is None:
        return torch.device("cuda:0" if settings.scale == "paper" and torch.cuda.is_available() else "cpu")
    return select_device(settings.gpu, task="testing")


# --- the tables -------------------------------------------------------------------------------------------------

RESULT_COLUMNS = ("row", "seed", "iterations", "training_seconds", "bad3", "epe", "pairs", "machine", "finished")


def _mean_sd(values: Sequence[float]) -> tuple[float, float | None]:
    return statistics.fmean(values), statistics.stdev(values) if len(values) > 1 else None


def summarise(results: Sequence[dict], settings: Settings, baseline: dict | None = None) -> tuple[str, str]:
    """(results.csv, table.md) of the finished jobs' results, with the constant baseline's line when given."""
    rows_csv = io.StringIO()
    writer = csv.DictWriter(rows_csv, RESULT_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for result in results:
        writer.writerow({key: result.get(key) for key in RESULT_COLUMNS})
    by_row: dict[str, list[dict]] = {}
    for result in results:
        by_row.setdefault(result["row"], []).append(result)
    scale = ("CPU scale: the synthetic set, one schedule for every row "
             f"({_schedule_words(_cpu_schedule(settings.iterations))})" if settings.scale == "cpu" else
             "paper scale: Scene Flow (FlyingThings3D), each row's solver in prototxt/")
    lines = [f"# The paper's Scene Flow rows, measured at the {scale}", "",
             "| row | paper's table | paper > 3 px (%) | paper EPE (px) | measured > 3 px (%) | measured EPE (px) "
             "| seeds | iterations |", "|---|---|---|---|---|---|---|---|"]
    spreads = []
    for name in settings.rows:
        row, done = ROWS[name], by_row.get(name, [])
        if not done:
            lines.append(f"| {row.description} | {row.table} | {row.paper_bad3:.2f} | {row.paper_epe:.2f} | not yet "
                         f"| not yet | 0 of {settings.seeds[name]} | |")
            continue
        bad3, bad3_sd = _mean_sd([r["bad3"] for r in done])
        epe, epe_sd = _mean_sd([r["epe"] for r in done])
        if bad3_sd is not None:
            spreads.append((bad3_sd, epe_sd))
        lines.append(f"| {row.description} | {row.table} | {row.paper_bad3:.2f} | {row.paper_epe:.2f} | "
                     f"{_with_sd(bad3, bad3_sd, 2)} | {_with_sd(epe, epe_sd, 3)} | {len(done)} of "
                     f"{settings.seeds[name]} | {', '.join(sorted({str(r['iterations']) for r in done}))} |")
    if baseline is not None:
        lines.append(f"| constant baseline: every pixel {baseline['disparity']:.2f} px, the training set's median "
                     f"ground truth | | | | {baseline['bad3']:.2f} | {baseline['epe']:.3f} | | |")
        lines += ["", "The constant baseline predicts no matching at all; it is the constant that minimises the rows' "
                      "L1 loss, so a row near it has learned little more than that."]
    unit = None
    if spreads:  # the pooled seed standard deviation of the rows run with several seeds
        unit = tuple(math.sqrt(statistics.fmean(sd[i] ** 2 for sd in spreads)) for i in range(2))
        lines += ["", f"Seed spread (pooled sample standard deviation of the rows with several seeds): > 3 px "
                      f"{unit[0]:.2f} %, EPE {unit[1]:.3f} px."]
    lines += ["", "## The paper's orderings", "",
              "| table | claim (row with the larger errors first) | paper | > 3 px | EPE |", "|---|---|---|---|---|"]
    for claim in CLAIMS:
        if claim.worse not in settings.rows or claim.better not in settings.rows:
            continue
        worse, better = by_row.get(claim.worse), by_row.get(claim.better)
        cells = []
        for index, key in enumerate(("bad3", "epe")):
            if not worse or not better:
                cells.append("not yet")
                continue
            gap = statistics.fmean(r[key] for r in worse) - statistics.fmean(r[key] for r in better)
            margin = f", {gap / unit[index]:+.1f} seed sd" if unit and unit[index] > 0 else ""
            cells.append(f"{'holds' if gap > 0 else 'does not hold'} ({gap:+.3g}{margin})")
        paper = (f"{ROWS[claim.worse].paper_bad3:.2f} > {ROWS[claim.better].paper_bad3:.2f} %")
        lines.append(f"| {claim.table} | {claim.words}: {ROWS[claim.worse].description} > "
                     f"{ROWS[claim.better].description} | {paper} | {cells[0]} | {cells[1]} |")
    # One line per machine (a machine's line has semicolons of its own, so they are not run together), with the
    # jobs measured on it: the load average in the line tells a job that shared its machine.
    jobs_on: dict[str, list[str]] = {}
    for result in results:
        jobs_on.setdefault(result["machine"], []).append(f"{result['row']} seed {result['seed']}")
    lines += ["", "Machines, as each run measured its own at its start:" if jobs_on else "Machines: none yet."]
    lines += [f"- {', '.join(jobs)}: {machine}" for machine, jobs in sorted(jobs_on.items())] + [""]
    return rows_csv.getvalue(), "\n".join(lines)


def _with_sd(mean: float, sd: float | None, digits: int) -> str:
    return f"{mean:.{digits}f}" + (f" ± {sd:.{digits}f}" if sd is not None else "")


def _schedule_words(schedule: dict) -> str:
    steps = " and ".join(str(step) for step in schedule["stepvalues"])
    halved = f" halved at iterations {steps}" if steps else ""
    return (f"Adam, base_lr {schedule['base_lr']:g}{halved}, {schedule['max_iter']} iterations in all, batch "
            f"{CPU_BATCH}, {CPU_CROP[0]} x {CPU_CROP[1]} random crops")


def _plot(results: Sequence[dict], settings: Settings, path: Path, baseline: dict | None) -> bool:
    from msfnet_caffe.cli.demo import _pyplot

    plt = _pyplot()
    if plt is None:
        return False
    names = [name for name in settings.rows if any(r["row"] == name for r in results)]
    figure, axes = plt.subplots(1, 2, figsize=(max(6, 1.3 * len(names) + 3), 4))
    for axis, key, paper_key, label in ((axes[0], "bad3", "paper_bad3", "> 3 px (%)"),
                                        (axes[1], "epe", "paper_epe", "EPE (px)")):
        for index, name in enumerate(names):
            values = [r[key] for r in results if r["row"] == name]
            mean, sd = _mean_sd(values)
            axis.bar(index - 0.2, getattr(ROWS[name], paper_key), 0.4, color="#9e9e9e",
                     label="paper (Scene Flow)" if index == 0 else None)
            # An error bar only where there is a spread to show (one seed has none, not a spread of 0).
            axis.bar(index + 0.2, mean, 0.4, yerr=sd, color="#1f77b4", capsize=3,
                     label=f"measured ({settings.scale} scale; ± sd over seeds)" if index == 0 else None)
        if baseline is not None:
            axis.axhline(baseline[key], color="#d62728", linestyle="--", linewidth=1,
                         label="constant baseline (no matching)")
            axis.set_ylim(top=max(axis.get_ylim()[1], 1.08 * baseline[key]))
        axis.set_xticks(range(len(names)), [_seeds_label(name, results, settings) for name in names], rotation=30,
                        ha="right")
        axis.set_ylabel(label)
    figure.legend(*axes[0].get_legend_handles_labels(), loc="upper center", ncol=3, fontsize=8, frameon=False)
    figure.tight_layout(rect=(0, 0, 1, 0.93))
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=110)
    plt.close(figure)
    write_atomically(path, buffer.getvalue())
    return True


def _seeds_label(name: str, results: Sequence[dict], settings: Settings) -> str:
    done, asked = sum(1 for r in results if r["row"] == name), settings.seeds[name]
    return name if done == asked == 1 else f"{name} ({done} of {asked} seeds)"


def _write_tables(settings: Settings, say) -> list[dict]:
    results = [result for job in settings.jobs() if (result := _read_json(job.folder / RESULT)) is not None]
    baseline = _read_json(settings.out / CONSTANT)
    rows_csv, table = summarise(results, settings, baseline)
    write_atomically(settings.out / "results.csv", rows_csv.encode())
    write_atomically(settings.out / "table.md", table.encode())
    if results and not _plot(results, settings, settings.out / "table.png", baseline):
        say("no table.png: it needs matplotlib (pip install 'msfnet-caffe[plot]')")
    return results


# --- the command ------------------------------------------------------------------------------------------------

def _say_to(stream: TextIO) -> Callable[[str], None]:
    def say(text: str) -> None:
        erase_line(stream)
        print(f"[reproduce] {text}", file=stream, flush=True)
    return say


def reproduce(*, scale: str, out: str | os.PathLike, rows: Sequence[str] | None = None, seeds: str = "1",
              root: str | None = None, train_list: str | None = None, test_list: str | None = None,
              iterations: int | None = None, test_pairs: int | None = None, workers: int | None = None,
              gpu: str | None = None, keep_snapshots: bool = False, processes: int = 1, side_by_side: int = 1,
              stream: TextIO | None = None) -> list[dict]:
    """Runs (or continues) the reproduction into ``out`` (see the module docstring); the finished jobs'
    results. Raises :class:`ReproduceStopped` when a signal stopped it. ``processes`` > 1: that many processes
    side by side on the CPU; ``side_by_side``: this process is one of that many (set by ``--gpu all`` and
    ``--processes`` for the processes they start)."""
    from msfnet_caffe.cli.timing import describe_machine

    stream = stream if stream is not None else sys.stderr
    say = _say_to(stream)
    if scale not in SCALES:
        raise UsageError(f"--scale must be one of {', '.join(SCALES)}, got {scale!r}")
    names = list(rows) if rows else list(ROWS)
    unknown = [name for name in names if name not in ROWS]
    if unknown or len(set(names)) != len(names):
        raise UsageError(f"--rows: {', '.join(unknown) or 'a row given twice'} (the rows: {', '.join(ROWS)})")
    for value, what in ((iterations, "--iterations"), (test_pairs, "--test-pairs"), (processes, "--processes"),
                        (side_by_side, "--side-by-side-of")):
        if value is not None and value < 1:
            raise UsageError(f"{what} must be at least 1, got {value}")
    settings = Settings(scale, Path(out), names, parse_seeds(seeds, names),
                        root or ("data/synthetic" if scale == "cpu" else "data/FlyingThings3D"),
                        train_list=(train_list or "data/sceneflow_train.txt") if scale == "paper" else None,
                        test_list=(test_list or "data/sceneflow_test.txt") if scale == "paper" else None,
                        iterations=iterations, test_pairs=test_pairs, workers=workers, gpu=gpu,
                        keep_snapshots=keep_snapshots, side_by_side=side_by_side)
    if processes > 1 and not (gpu == "cpu" or (gpu is None and scale == "cpu")):
        raise UsageError(f"--processes runs jobs side by side on the CPU (--scale cpu, or --gpu cpu), not on "
                         f"{'--gpu ' + gpu if gpu else 'the paper solvers device (solver_mode)'}; for GPUs: --gpu all")
    if scale == "cpu" and (train_list or test_list):
        raise UsageError("--train-list / --test-list are Scene Flow's (--scale paper); the CPU scale reads the "
                         "synthetic set's TRAIN and TEST splits")
    _check_inputs(settings)
    _check_manifest(settings)
    try:
        if scale == "cpu":  # once, here, and not in each process of --gpu all or --processes
            _ensure_synthetic(settings, say)
        baseline = _constant_baseline(settings, say)
        say(f"the constant baseline ({baseline['disparity']:.2f} px everywhere): > 3 px {baseline['bad3']:.2f} %, "
            f"EPE {baseline['epe']:.3f} px")
        jobs = settings.jobs()
        if gpu == "all":
            _one_process_per_device(settings, say)
        elif processes > 1:
            _processes_on_the_cpu(settings, processes, say)
        else:
            say(f"{len(jobs)} jobs ({', '.join(f'{n} x{settings.seeds[n]}' for n in names)}) at the {scale} scale "
                f"into {settings.out}")
            machine = describe_machine(matmul_repeats=3).describe()
            say(f"this machine: {machine}")
            _run_jobs(settings, jobs, machine, say)
    except KeyboardInterrupt:  # outside training (whose SIGINT stops after a snapshot): the test, the files
        raise ReproduceStopped(signal.SIGINT) from None
    results = _write_tables(settings, say)
    say(f"{len(results)} of {len(jobs)} jobs done: {settings.out / 'results.csv'}, {settings.out / 'table.md'}")
    return results


def _run_jobs(settings: Settings, jobs: list[Job], machine: str, say) -> None:
    from msfnet_caffe.solver import SnapshotPrefixInUse, SnapshotPrefixLock

    for index, job in enumerate(jobs, 1):
        if (job.folder / RESULT).is_file():
            continue
        job.folder.mkdir(parents=True, exist_ok=True)
        # The whole job (its snapshots read, trained, tested) is one process's: train's lock alone would let a
        # second process read the snapshots while the first trains, and test the job again once it is done.
        try:
            lock = SnapshotPrefixLock(str(job.folder / "job")).acquire()
        except SnapshotPrefixInUse:
            say(f"{job.label}: another reproduce process is running it; going on with the next job")
            continue
        try:
            if not (job.folder / RESULT).is_file():  # it may have finished before this process took the lock
                _run_job(settings, job, index, jobs, machine, say)
        except SnapshotPrefixInUse:  # a train run outside reproduce with this job's snapshot prefix
            say(f"{job.label}: another process trains it; going on with the next job")
        finally:
            lock.release()


def _run_job(settings: Settings, job: Job, index: int, jobs: list[Job], machine: str, say) -> None:
    """Trains job ``index`` (of ``jobs``) from its last snapshot, tests it, and rewrites the tables."""
    from msfnet_caffe.solver import read_solver_parameter

    solver_file = _write_job_files(settings, job)
    max_iter = read_solver_parameter(solver_file).params.max_iter
    # Every job has the same schedule; a later one takes as long per iteration as its row's finished seeds did
    # (the rows differ: DispNetC's iteration is about half of MSFNet's), a row not measured yet as this one.
    measured = _seconds_per_iteration(jobs)
    later = [(max_iter, measured.get(other.row.name)) for other in jobs[index:]
             if not (other.folder / RESULT).is_file()]

    def progress_for(resumed_from: int | None) -> _Progress:
        return _Progress(say, job, index, len(jobs), max_iter, later, resumed_from,
                         side_by_side=settings.side_by_side)

    _train_job(settings, job, solver_file, progress_for, say)
    say(f"{job.label}: testing {job.prefix}_iter_{max_iter}.caffemodel ...")
    result = _test_job(settings, job, max_iter, machine)
    say(f"{job.label}: > 3 px {result['bad3']:.2f} %, EPE {result['epe']:.3f} px ({result['pairs']} pairs; "
        f"the paper's row: {job.row.paper_bad3:.2f} %, {job.row.paper_epe:.2f} px)")
    if not settings.keep_snapshots:
        _remove_earlier_snapshots(job, max_iter, say)
    _write_tables(settings, say)


def _remove_earlier_snapshots(job: Job, max_iter: int, say) -> None:
    """Removes a tested job's snapshots before its final one (each about 0.6 GB for MSFNet: a whole CPU-scale run
    kept ~80 GB); the final one, which the test read and a resumed run starts from, stays."""
    earlier = [path for path in job.folder.glob("snap_iter_*.*")
               if (number := _snapshot_iteration(path)) is not None and number < max_iter]
    size = sum(path.stat().st_size for path in earlier)
    for path in earlier:
        path.unlink()
    if earlier:
        say(f"{job.label}: removed {len(earlier)} files of earlier snapshots ({size / 1e9:.1f} GB; "
            f"--keep-snapshots keeps them)")


def _seconds_per_iteration(jobs: Sequence[Job]) -> dict[str, float]:
    """Each row's mean training seconds per iteration over its finished jobs."""
    measured: dict[str, list[float]] = {}
    for job in jobs:
        result = _read_json(job.folder / RESULT)
        if result is not None and result.get("training_seconds") and result.get("iterations"):
            measured.setdefault(job.row.name, []).append(result["training_seconds"] / result["iterations"])
    return {name: statistics.fmean(values) for name, values in measured.items()}


def _one_process_per_device(settings: Settings, say) -> None:
    """``--gpu all``: one ``reproduce --gpu k`` process per CUDA device on the same DIR, side by side (each takes
    the jobs no other holds)."""
    import torch

    count = torch.cuda.device_count()
    if count == 0:
        raise UsageError("--gpu all: no CUDA device is visible")
    say(f"--gpu all: {count} processes, one per device, take the jobs side by side")
    _side_by_side([(f"device {device}", settings.command_line(str(device), count), {}) for device in range(count)],
                  "--gpu all")


def _processes_on_the_cpu(settings: Settings, count: int, say) -> None:
    """``--processes N``: N ``reproduce`` processes on the CPU on the same DIR, side by side, each with 1/N of this
    process's threads (at least one)."""
    import torch

    threads = max(1, torch.get_num_threads() // count)
    say(f"--processes {count}: {count} processes with {threads} thread{'s' if threads > 1 else ''} each take the "
        f"jobs side by side ({torch.get_num_threads()} threads here)")
    environment = {"OMP_NUM_THREADS": str(threads)}
    _side_by_side([(f"process {index}", settings.command_line(settings.gpu, count), environment)
                   for index in range(1, count + 1)], f"--processes {count}")


def _side_by_side(children: Sequence[tuple[str, list[str], dict[str, str]]], option: str) -> None:
    """Runs the ``reproduce`` processes ``children`` ((name, arguments, environment) each) at once and waits for
    them all. SIGINT, SIGTERM and SIGHUP sent to this process are passed on to them (each stops
    after its job's snapshot, or snapshots, as one ``reproduce``), and this process then stops as they do; a
    signal sent to the whole group reaches them twice, which is the same (a pending signal is a flag)."""
    received: list[int] = []

    def forward(signum: int) -> None:
        for process in processes:
            if process.poll() is None:
                process.send_signal(signum)

    def pass_on(signum, frame) -> None:
        received.append(signum)
        forward(signum)

    processes: list[subprocess.Popen] = []
    previous = {}
    for signum in (signal.SIGINT, signal.SIGTERM, getattr(signal, "SIGHUP", None)):
        # One ignored here (a background start) stays ignored, as the children inherit it.
        if signum is not None and signal.getsignal(signum) is not signal.SIG_IGN:
            previous[signum] = signal.signal(signum, pass_on)
    try:
        for _, arguments, environment in children:
            processes.append(subprocess.Popen([sys.executable, "-m", "msfnet_caffe", *arguments],
                                              env={**os.environ, **environment}))
        for signum in list(received):  # one that came while they were being started
            forward(signum)
        codes = [process.wait() for process in processes]
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    # Stopped: by a signal to this process, or one sent to a child alone (its exit status is 128 + it).
    stops = [signum for signum in (*received, *(code - 128 for code in codes))
             if signum in (signal.SIGINT, signal.SIGTERM)]
    if stops:
        raise ReproduceStopped(stops[-1])
    failed = [(name, code) for (name, _, _), code in zip(children, codes) if code]
    if failed:
        ended = ", ".join(f"{name} ended with exit code {code}" for name, code in failed)
        raise MsfnetCaffeError(f"{option}: {ended} (their lines are above)")
