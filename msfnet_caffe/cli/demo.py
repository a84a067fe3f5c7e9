"""The main job, ``msfnet-caffe demo``: train MSFNet on the synthetic set on the CPU, then evaluate the trained
snapshot on held-out synthetic pairs next to the untrained network and OpenCV's StereoSGBM.

It takes about 5 min on a 2-core AVX2 AMD EPYC with a 190 GFLOP/s float32 matmul: the time is the CPU's. So the demo first prints this machine (CPU model,
instruction set, matmul rate measured there and then) and, after the first few training iterations, the time
per iteration it measured and the training time that projects (:class:`TrainingProjection`).

Steps (each announced on stderr, with the solver's progress line while training and a progress bar of the pairs
while evaluating):

1. ``data/synthetic`` (400 TRAIN + 40 TEST pairs of 128 × 256, seed 0, disparities at most 32 px so that the
   matches of a 128 × 128 training crop lie mostly inside it) is generated unless it is there with these
   arguments (:data:`DATA_ARGUMENTS`; a set made with others is regenerated).
2. ``prototxt/solver_synthetic.prototxt`` trains ``prototxt/msfnet_train_synthetic.prototxt`` (Adam, batch 2,
   128 × 128 random crops) for its ``max_iter`` iterations (``--iterations`` overrides), exactly as
   ``msfnet-caffe train --solver prototxt/solver_synthetic.prototxt`` would, snapshots in ``snapshots/``.
3. The TEST pairs (whole 128 × 256 frames; ``--pairs`` of them) are evaluated with
   ``prototxt/msfnet_deploy.prototxt`` and the final snapshot, with the same net untrained (the solver's
   initialisation, random_seed 0), and with StereoSGBM (:mod:`msfnet_caffe.classical`, searching the set's
   disparity range 0 ... 32 px): EPE and > 3 px (the paper's metrics, every pixel with ground truth; the mean
   over the pairs) are printed as a table, and a figure of the first pair (left image, predictions, error map)
   is written. StereoSGBM's unmatched pixels are filled by the KITTI devkit's background interpolation.
4. With ``evaluate_every=K`` (``--evaluate-every K``), the learning curve: the weights at iteration 0 and every
   K iterations are evaluated on the same pairs during training (:class:`LearningCurve`); after each
   evaluation ``<snapshot_prefix>_curve.csv`` is rewritten and ``<snapshot_prefix>_curve.png`` redrawn (held-out
   EPE and > 3 px against iterations, StereoSGBM's levels as lines; matplotlib, the ``[plot]`` extra), so a run
   stopped early keeps its curve so far. The evaluation time is not counted in the training time printed.
5. ``snapshot=S`` (``--snapshot S.solverstate``, a snapshot of an earlier demo run) resumes that run's training,
   exactly (:meth:`Solver.restore` and the snapshot's side file): a long run may be stopped (Ctrl-C snapshots)
   and continued. With the learning curve, the CSV's rows up to the snapshot's iteration are kept and the
   curve goes on from them (:meth:`LearningCurve.resume`).

Paths are relative to the current directory (run it from the repository root, as Caffe's examples).
"""
from __future__ import annotations

import csv
import io
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TextIO

import numpy as np

from msfnet_caffe.errors import FileError, MissingFileError, UsageError
from msfnet_caffe.runtime.progress import duration, erase_line

__all__ = ["DATA_ARGUMENTS", "MEASURED_DURATIONS", "DemoStopped", "LearningCurve", "TrainingProjection",
           "plot_curve", "run_demo"]

SOLVER = "prototxt/solver_synthetic.prototxt"
DEPLOY = "prototxt/msfnet_deploy.prototxt"
DATA = Path("data/synthetic")
# msfnet_caffe.data.synthetic.generate's arguments for DATA. The disparity limit keeps most matches of a 256-wide
# training crop inside it (the scenes' own reach 31 % of the width, 160 px at 512 columns: a quarter of such
# crops' pixels would have their match outside the crop).
DATA_ARGUMENTS = {"train": 400, "test": 40, "height": 128, "width": 256, "seed": 0, "max_disparity": 32}


# The whole demo's duration where it was measured (docs/main-job.md), as (machine, minutes): one whole run,
# 302 s wall, its training 266 s (0.66 s per iteration, data loading included) and 36 s to generate the set and
# evaluate.
MEASURED_DURATIONS = (("an AVX2 AMD EPYC with a 190 GFLOP/s matmul", 5.0),)
# Iterations measured before the projection: the first is left out (one-off costs: workers, first-touch memory).
PROJECTION_AFTER = 5


class DemoStopped(Exception):
    """Training was stopped by a signal (SIGINT, SIGTERM) after its snapshot: the demo ends there, and the
    command exits with 128 + the signal's number, as a process killed by it would."""

    def __init__(self, signum: int):
        super().__init__(f"stopped by signal {signum}")
        self.signum = signum


def _say(stream: TextIO, text: str) -> None:
    # On a terminal the training progress line may be drawn in place: erase it first, so the two never share a
    # line (it is redrawn at its next update).
    erase_line(stream)
    print(f"[demo] {text}", file=stream, flush=True)


class TrainingProjection:
    """A Solver callback: once ``after`` iterations past the first one have run, says (through ``say``) the
    seconds per iteration measured over them and the training time they project to ``max_iter``; then nothing.
    The first iteration is not counted, since it pays one-off costs. A run that ends sooner says nothing."""

    def __init__(self, max_iter: int, say: Callable[[str], None], *, after: int = PROJECTION_AFTER,
                 clock: Callable[[], float] = time.perf_counter):
        self.max_iter, self.say, self.after, self.clock = max_iter, say, after, clock
        self._first: tuple[float, int] | None = None  # (time, iteration) after the first iteration of the run
        self._done = False

    def __call__(self, solver) -> None:
        if self._done:
            return
        now = self.clock()
        if self._first is None:
            self._first = (now, solver.iter)
            return
        started, first = self._first
        measured = solver.iter - first
        if measured < self.after:
            return
        self._done = True
        if solver.iter >= self.max_iter:
            return  # training is over: nothing left to project
        per_iteration = (now - started) / measured
        iterations = self.max_iter - first + 1  # the run's, its first iteration included
        self.say(f"measured {per_iteration:.2f} s per iteration (iterations {first + 1} to {solver.iter}): "
                 f"training {iterations} iterations takes about {duration(per_iteration * iterations)} "
                 f"({duration(per_iteration * (self.max_iter - solver.iter))} to go; snapshots and test passes "
                 f"come on top)")


def _data_arguments_of(manifest: dict) -> dict:
    """The generate() arguments a synthetic set's manifest records (sets written before max_disparity: None)."""
    splits = manifest.get("splits", {})
    return {"train": splits.get("TRAIN"), "test": splits.get("TEST"), "height": manifest.get("height"),
            "width": manifest.get("width"), "seed": manifest.get("seed"),
            "max_disparity": manifest.get("max_disparity")}


def _ensure_data(stream: TextIO) -> None:
    from msfnet_caffe.data.synthetic import MANIFEST, generate

    wanted = dict(DATA_ARGUMENTS)
    manifest = DATA / MANIFEST
    if manifest.is_file():
        try:
            found = _data_arguments_of(json.loads(manifest.read_text()))
        except (OSError, ValueError, AttributeError):
            found = None
        if found == wanted:
            _say(stream, f"using the synthetic set in {DATA}")
            return
        differences = ", ".join(f"{key} {found[key]} (the demo's: {value})" for key, value in wanted.items()
                                if found[key] != value) if found else "an unreadable manifest"
        _say(stream, f"{DATA} holds a synthetic set made with other arguments ({differences}): regenerating it")
    _say(stream, f"generating the synthetic set in {DATA} ({wanted['train']} + {wanted['test']} pairs of "
                 f"{wanted['height']} x {wanted['width']}, disparities up to {wanted['max_disparity']} px) ...")
    start = time.perf_counter()
    generate(DATA, **wanted)
    _say(stream, f"generated in {time.perf_counter() - start:.1f} s")


def _sgbm_config():
    """StereoSGBM searching the demo set's whole disparity range (0 to its max_disparity, both included)."""
    import math

    from msfnet_caffe.classical import SGBMConfig

    return SGBMConfig(max_disparity=math.floor(DATA_ARGUMENTS["max_disparity"]) + 1)


class LearningCurve:
    """A Solver callback: at every ``every``-th iteration, ``evaluate(solver)`` gives (EPE, > 3 px) of the current
    weights on the held-out pairs; each row (iteration, training seconds so far, EPE, > 3 px) is said, the table
    rewritten (atomically) to ``path`` as CSV and, with ``figure``, the curve redrawn there (``reference``: a
    method's {"epe", "bad3"} drawn as lines), so a run stopped early leaves both up to its last evaluation. The
    evaluation's own time is kept out of the training seconds. :meth:`record` adds a row by hand (iteration 0,
    before training)."""

    COLUMNS = ("iteration", "training_seconds", "epe", "bad3")

    def __init__(self, every: int, evaluate: Callable[[object], tuple[float, float]], path: Path,
                 say: Callable[[str], None], *, figure: Path | None = None,
                 reference: tuple[str, dict[str, float]] | None = None,
                 clock: Callable[[], float] = time.perf_counter):
        if every < 1:
            raise ValueError(f"LearningCurve: every must be at least 1, got {every}")
        self.every, self.evaluate, self.path, self.say, self.clock = every, evaluate, Path(path), say, clock
        self.figure, self.reference = figure, reference
        self.rows: list[tuple[int, float, float, float]] = []
        self._training_seconds = 0.0
        self._since: float | None = None  # the end of the last evaluation (training runs from there)

    def start(self) -> None:
        """Training starts now (the clock for the training seconds)."""
        self._since = self.clock()

    def training_seconds(self) -> float:
        """The training time so far, the evaluations left out."""
        running = self.clock() - self._since if self._since is not None else 0.0
        return self._training_seconds + running

    def resume(self, iteration: int) -> int:
        """A run resumed at ``iteration`` continues the curve at ``path``: its rows up to that iteration are
        kept (those past it belong to the weights the resumed run replaces) and the training seconds go on from
        the last of them. Returns the number of rows kept: 0 when there is no table yet."""
        if not self.path.is_file():
            return 0
        with self.path.open(newline="") as table:
            reader = csv.reader(table)
            header = next(reader, None)
            if header is None or tuple(header) != self.COLUMNS:
                raise FileError(self.path, f"not a learning curve: its header is {header}, expected "
                                           f"{','.join(self.COLUMNS)}")
            try:
                rows = [(int(row[0]), float(row[1]), float(row[2]), float(row[3])) for row in reader if row]
            except (ValueError, IndexError) as error:
                raise FileError(self.path, f"line {reader.line_num}: not a row of {','.join(self.COLUMNS)} "
                                           f"({error})") from None
        self.rows = [row for row in rows if row[0] <= iteration]
        self._training_seconds = self.rows[-1][1] if self.rows else 0.0
        return len(self.rows)

    def record(self, iteration: int, epe: float, bad3: float) -> None:
        self.rows.append((iteration, round(self._training_seconds, 1), epe, bad3))
        self.say(f"held-out pairs at iteration {iteration}: EPE {epe:.2f} px, > 3 px {bad3:.2f} %")
        self._write()
        if self.figure is not None:
            plot_curve(self.rows, self.figure, self.reference)

    def __call__(self, solver) -> None:
        if solver.iter % self.every:
            return
        if self._since is not None:
            self._training_seconds += self.clock() - self._since
        epe, bad3 = self.evaluate(solver)
        self.record(solver.iter, epe, bad3)
        self._since = self.clock()

    def _write(self) -> None:
        from msfnet_caffe.files.atomic import write_atomically

        text = io.StringIO()
        writer = csv.writer(text, lineterminator="\n")
        writer.writerow(self.COLUMNS)
        writer.writerows(self.rows)
        write_atomically(self.path, text.getvalue().encode(), parents=True)


def _pyplot():
    """matplotlib's pyplot on its file-only backend, or None where matplotlib is not installed."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    return plt


def plot_curve(rows, path: Path, reference: tuple[str, dict[str, float]] | None = None) -> bool:
    """Draws a learning curve (rows of (iteration, training seconds, EPE, > 3 px)) into the PNG ``path``: EPE and
    > 3 px against iterations, ``reference`` (name, {"epe", "bad3"}) as horizontal lines. Needs matplotlib (the
    ``[plot]`` extra): False, and nothing written, without it."""
    plt = _pyplot()
    if plt is None:
        return False
    from msfnet_caffe.cli.training_log import write_png

    iterations = [row[0] for row in rows]
    figure, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for axis, column, key, label in ((axes[0], 2, "epe", "EPE (px)"), (axes[1], 3, "bad3", "> 3 px (%)")):
        axis.plot(iterations, [row[column] for row in rows], marker="o", markersize=3, label="MSFNet")
        if reference is not None:
            name, levels = reference
            axis.axhline(levels[key], color="tab:red", linestyle="--", label=f"{name} ({levels[key]:.2f})")
        axis.set_xlabel("training iteration")
        axis.set_ylabel(label)
        axis.set_yscale("log")
        axis.grid(True, which="both", alpha=0.3)
        axis.legend(fontsize=8)
    figure.suptitle(f"MSFNet on the synthetic set, held-out pairs ({len(rows)} evaluations)")
    write_png(figure, path)
    return True


def _solver_with(iterations: int | None):
    """The solver file, or (with ``iterations``) its parse tree with max_iter and test_interval set to it and
    the stepvalues at or past it dropped (the policy becomes "fixed" when none is left)."""
    from msfnet_caffe.proto import parse_file

    if iterations is None:
        return SOLVER
    message = parse_file(SOLVER)
    for name in ("max_iter", "test_interval"):
        for entry in message.get_fields(name):
            entry.value = iterations
    had_steps = message.has("stepvalue")
    message.fields = [f for f in message.fields if f.name != "stepvalue" or f.value < iterations]
    if had_steps and not message.has("stepvalue"):
        for entry in message.get_fields("lr_policy"):
            entry.value = "fixed"
    return message


def run_demo(*, iterations: int | None = None, pairs: int = 40, stream: TextIO | None = None,
             progress: bool = True, evaluate_every: int | None = None,
             snapshot: str | None = None) -> dict[str, dict[str, float]]:
    """Runs the demo (see the module docstring) and returns {method: {"epe": ..., "bad3": ...}}. ``snapshot``
    (a ``.solverstate`` of an earlier demo run) resumes its training, as ``msfnet-caffe train --snapshot``."""
    import torch

    from msfnet_caffe.files.caffemodel import read_solverstate_iter
    from msfnet_caffe.classical import sgbm_disparity
    from msfnet_caffe.data import SyntheticStereo
    from msfnet_caffe.inference import DisparityPredictor
    from msfnet_caffe.net_io import save
    from msfnet_caffe.solver import Solver, read_solver_parameter
    from msfnet_caffe.cli.timing import describe_machine
    from msfnet_caffe.cli.train import SignalHandler, train

    stream = stream if stream is not None else sys.stderr
    for path in (SOLVER, DEPLOY):
        if not Path(path).is_file():
            raise MissingFileError(path, "demo", "not found; run the demo from the repository root")
    if snapshot is not None and not Path(snapshot).is_file():
        raise MissingFileError(snapshot, "demo --snapshot", "not found")
    _ensure_data(stream)
    Path("snapshots").mkdir(exist_ok=True)
    resumed_at = read_solverstate_iter(snapshot) if snapshot is not None else 0
    solver_source = _solver_with(iterations)
    spec = read_solver_parameter(solver_source)
    max_iter = spec.params.max_iter
    if resumed_at >= max_iter:
        raise UsageError(f"demo --snapshot: {snapshot} is at iteration {resumed_at}, and the run ends at iteration "
                         f"{max_iter}: give --iterations N with N > {resumed_at}")
    test_set = SyntheticStereo(str(DATA), split="TEST", targets=("disparity",))
    held_out = [_pair(test_set[index]) for index in range(min(pairs, len(test_set)))]

    # The untrained net: the solver's own initialisation (same random_seed), saved before any update.
    untrained = Path(f"{spec.snapshot_prefix}_untrained.caffemodel")
    save(Solver(spec, device=torch.device("cpu")).net, untrained)
    sgbm = _sgbm_config()
    sgbm_method = ("StereoSGBM", lambda left, right: sgbm_disparity(left.astype(np.uint8), right.astype(np.uint8),
                                                                    sgbm, bgr=True))

    _say(stream, f"this machine: {describe_machine(matmul_repeats=3).describe()}")
    _say(stream, "the whole demo takes " + " and ".join(f"about {minutes:g} min on {machine}"
                                                       for machine, minutes in MEASURED_DURATIONS)
         + f"; the time per iteration measured here, and what it projects, follows after {PROJECTION_AFTER + 1} "
           f"iterations")
    callbacks = [TrainingProjection(max_iter, lambda text: _say(stream, text))]
    fixed_methods = [("MSFNet untrained", DisparityPredictor(DEPLOY, untrained).predict), sgbm_method]
    fixed_results: dict[str, dict[str, float]] = {}  # evaluated before training when there is a curve
    first: dict[str, np.ndarray] = {}  # the first pair's predictions, for the figure
    curve, kept = None, 0  # kept: the learning curve's rows taken over from the run resumed
    if evaluate_every is not None:
        weights = Path(f"{spec.snapshot_prefix}_curve_weights.caffemodel")

        def evaluate_current(solver) -> tuple[float, float]:
            save(solver.net, weights)
            result = _evaluate([("MSFNet", DisparityPredictor(DEPLOY, weights).predict)], held_out)["MSFNet"]
            return result["epe"], result["bad3"]

        figure = Path(f"{spec.snapshot_prefix}_curve.png")
        # The untrained net and SGBM once, here: the curve's start and level, and the final table's rows.
        fixed_results = _evaluate(fixed_methods, held_out, keep_first=first)
        sgbm_level = fixed_results["StereoSGBM"]
        _say(stream, f"learning curve: the weights every {evaluate_every} iterations evaluated on {len(held_out)} "
                     f"held-out pairs, in {Path(f'{spec.snapshot_prefix}_curve.csv')} and {figure}; StereoSGBM "
                     f"there: EPE {sgbm_level['epe']:.2f} px, > 3 px {sgbm_level['bad3']:.2f} %")
        if _pyplot() is None:
            _say(stream, "no figure of the learning curve: it needs matplotlib (pip install 'msfnet-caffe[plot]')")
            figure = None
        curve = LearningCurve(evaluate_every, evaluate_current, Path(f"{spec.snapshot_prefix}_curve.csv"),
                              lambda text: _say(stream, text), figure=figure, reference=("StereoSGBM", sgbm_level))
        if snapshot is not None:
            kept = curve.resume(resumed_at)
        if kept:
            _say(stream, f"the learning curve goes on from its {kept} rows up to iteration {resumed_at} in "
                         f"{curve.path}")
        else:
            curve.record(0, fixed_results["MSFNet untrained"]["epe"], fixed_results["MSFNet untrained"]["bad3"])
        callbacks.append(curve)
    if snapshot is not None:
        _say(stream, f"resuming the training of MSFNet on {DATA} from {snapshot} at iteration {resumed_at}, to "
                     f"iteration {max_iter}, on the CPU ({SOLVER}) ...")
    else:
        _say(stream, f"training MSFNet on {DATA} for {max_iter} iterations on the CPU ({SOLVER}) ...")
    signals = SignalHandler()  # SIGINT and SIGTERM: snapshot and stop, as train's defaults
    start = time.perf_counter()
    if curve is not None:
        curve.start()
    solver = train(solver_source if isinstance(solver_source, str) else _written(solver_source, spec),
                   snapshot=snapshot, progress=progress, quiet=True, stream=stream, gpu="cpu",
                   callbacks=callbacks, signals=signals)
    seconds = time.perf_counter() - start
    # Its data workers go now: the learning curve's callback refers back to the solver, so nothing would free it
    # before interpreter exit, where joining the workers (which ignore SIGTERM) would wait for ever.
    solver.close()
    trained = Path(f"{spec.snapshot_prefix}_iter_{solver.iter}.caffemodel")
    if signals.stopped_by is not None:
        _say(stream, f"training stopped by {signals.stopped_by.name} at iteration {solver.iter}; snapshot {trained}; "
                     f"the evaluation is skipped")
        raise DemoStopped(signals.stopped_by)
    if curve is not None:
        seconds = curve.training_seconds()
    # The seconds are this run's, or the curve's, which go on from the earlier run's when it was continued.
    timed = solver.iter - (0 if kept else resumed_at)
    _say(stream, f"trained {timed} iterations in {seconds:.0f} s ({seconds / max(timed, 1):.2f} s per iteration); "
                 f"snapshot {trained}")

    methods = [("MSFNet trained", DisparityPredictor(DEPLOY, trained).predict),
               *(method for method in fixed_methods if method[0] not in fixed_results)]
    names = ", ".join(name for name, _ in methods)
    _say(stream, f"evaluating on {len(held_out)} held-out pairs: {names}"
                 + (" (the others were before training)" if fixed_results else "") + " ...")
    results = _evaluate(methods, held_out, progress=progress, stream=stream, keep_first=first)
    results.update(fixed_results)
    lines = [f"{'method (' + str(len(held_out)) + ' held-out synthetic pairs)':42s} {'EPE (px)':>9s} "
             f"{'>3px (%)':>9s}"]
    for name, result in results.items():
        lines.append(f"{name:42s} {result['epe']:9.2f} {result['bad3']:9.2f}")
    for line in lines:
        print(line, file=sys.stdout if stream is sys.stderr else stream, flush=True)
    left, _, gt, _ = held_out[0]
    _figure((left, gt, first), Path(f"{spec.snapshot_prefix}_demo.png"), stream)
    if curve is not None and curve.figure is not None:
        _say(stream, f"learning curve (held-out EPE and > 3 px against iterations, StereoSGBM as lines) in "
                     f"{curve.figure}")
    return results


def _pair(sample) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """(left, right, ground truth, id) of a dataset sample: HWC BGR images, an (H, W) disparity."""
    left = np.ascontiguousarray(sample["left"].numpy().transpose(1, 2, 0))
    right = np.ascontiguousarray(sample["right"].numpy().transpose(1, 2, 0))
    return left, right, sample["disparity"].numpy()[0], sample["id"]


def _evaluate(methods, pairs, *, progress: bool = False, stream: TextIO | None = None,
              keep_first: dict | None = None) -> dict[str, dict[str, float]]:
    """{name: {"epe", "bad3"}}: each method (name, predict(left, right) -> disparity) on every pair, the mean over
    the pairs of EPE and > 3 px over every pixel with ground truth. StereoSGBM leaves pixels without a match:
    they are filled by the KITTI devkit's background interpolation, as the benchmark does with every sparse
    submission (the nets predict every pixel). ``keep_first`` receives the first pair's predictions."""
    from msfnet_caffe.metrics import MetricAccumulator
    from msfnet_caffe.runtime.progress import progress_bar

    accumulators = {name: MetricAccumulator(max_disparity=None, interpolate_missing=name == "StereoSGBM")
                    for name, _ in methods}
    # Pairs done, rate and ETA: in place on a terminal, a plain line every few seconds elsewhere.
    bar = progress_bar(len(pairs), progress, stream) if stream is not None else None
    try:
        for index, (left, right, gt, sample_id) in enumerate(pairs):
            for name, predict in methods:
                disparity = predict(left, right)
                accumulators[name].update(disparity, gt)
                if keep_first is not None and index == 0:
                    keep_first[name] = disparity
            if bar is not None:
                bar.update(index + 1, sample_id)
    finally:
        if bar is not None:
            bar.close()  # before the table, which may go to the same terminal
    results = {}
    for name, accumulator in accumulators.items():
        summary = accumulator.image_mean().all
        results[name] = {"epe": float(summary.epe), "bad3": float(summary.bad[3])}
    return results


def _written(message, spec) -> str:
    """A solver message written next to the snapshots (train() reads a file)."""
    from msfnet_caffe.proto import to_text

    path = Path(f"{spec.snapshot_prefix}_demo_solver.prototxt")
    path.write_text(to_text(message))
    return str(path)


def _figure(first, path: Path, stream: TextIO) -> None:
    from msfnet_caffe.visualize import figure_panels, write_figure

    left, gt, outputs = first
    rgb = left[..., ::-1] / 255.0
    rows = [figure_panels(rgb, outputs[name], gt) for name in ("MSFNet trained", "MSFNet untrained", "StereoSGBM")]
    write_figure(path, rows)
    _say(stream, f"figure (rows: trained, untrained, StereoSGBM; columns: left, disparity, error) in {path}")
