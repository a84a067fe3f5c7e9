"""The ``msfnet-caffe`` command line (also ``python -m msfnet_caffe``).

Commands: ``demo`` (the main job, :mod:`.demo`), ``reproduce`` (:mod:`.reproduce`), ``net`` (below), ``draw``
(:mod:`.draw`), ``time`` (:mod:`.timing`), ``plot-log`` (:mod:`.training_log`), ``train`` (:mod:`.train`), ``test``
(:mod:`.evaluate`), ``infer`` (:mod:`.predict`), ``deploy`` (:mod:`.deploy`) and the data tools ``crl-filter``,
``kitti-split`` (:mod:`msfnet_caffe.data.lists`) and ``synthetic`` (:mod:`msfnet_caffe.data.synthetic`). Each
module keeps the logic; this one only parses arguments and reports errors.

At start-up (after parsing the arguments) the command line calls
:func:`msfnet_caffe.runtime.allocator.cache_large_blocks` (torch's CPU allocator becomes a caching one: freed large
blocks are kept for reuse, 1.4x to 2.3x faster MSFNet forwards than with fresh memory) unless ``MSFNET_CAFFE_MALLOC``
says otherwise (``mallopt``: glibc's thresholds instead; ``default``: neither) or the environment sets glibc's
malloc itself (:func:`msfnet_caffe.runtime.allocator.cli_tuning`); ``-v`` logs what it did.

``msfnet-caffe net --model NET.prototxt [--phase TRAIN|TEST] [--weights W.caffemodel] [-v]`` builds the net
(Caffe's include / exclude rules select the layers of the phase, TEST by default), loads the weights if given
(Caffe's ``CopyTrainedLayersFrom``, see :mod:`msfnet_caffe.net_io`) and prints every layer in execution order::

    conv (Convolution): data -> conv
        Top shape: 2 6 9 11 (1188)
        Parameters: 222  FLOPs: 85536

then ``Total parameters: ...``, ``Total FLOPs: ...`` and the memory the net needs at these shapes
(:meth:`msfnet_caffe.net.Net.memory_estimate`: its parameters, a forward without gradients, a forward + backward).
Shapes are Caffe's (N C H W) with their count, as Caffe's log prints them. A layer's parameter count is the number of values in its blobs; the total counts a
shared parameter once.

Forward FLOPs (:func:`layer_flops`) are each layer's own count, :meth:`msfnet_caffe.layers.base.Layer.flops`
(one multiply-add counted as 2, biases and padding ignored): the convolutions and the correlation count their
multiply-adds, the element-wise layers (:class:`~msfnet_caffe.layers.base.ElementwiseLayer`: the neuron layers,
Eltwise, Scale, Dropout) the element count of their tops, every other layer 0.

A file or an option that cannot be used (missing, prototxt syntax or schema error, layer error, unreadable or
unfitting weights: every :class:`~msfnet_caffe.errors.MsfnetCaffeError`, and an OS error about a named file) prints
one line ``msfnet-caffe: error: ...`` to stderr, without a traceback, and returns 1 (so does an OS error that names
no file but says what the machine lacks: no space, quota, a file-size limit, an I/O error, a read-only file
system); any other exception is a bug and shows its traceback; usage errors exit with argparse's code 2. ``-v``
shows the net's INFO log (Caffe's setup lines) on stderr.

``msfnet-caffe train --solver S.prototxt [--weights W[,W2]] [--snapshot X.solverstate] [--gpu N|all|cpu]`` is
Caffe's ``caffe train``; its logic is in :mod:`msfnet_caffe.cli.train`.

``msfnet-caffe reproduce`` (the paper's Scene Flow rows trained, tested and set beside the paper's table) is
:mod:`msfnet_caffe.cli.reproduce`. ``msfnet-caffe test`` (``caffe test`` for stereo: a deploy net and / or SGBM / BM
on a dataset or pair list, the paper's tables, a CSV) is :mod:`msfnet_caffe.cli.evaluate`; ``msfnet-caffe infer``
(disparity files, pictures, the KITTI submission) is :mod:`msfnet_caffe.cli.predict`; ``msfnet-caffe deploy`` (a
DispNet-fork deploy template run as the fork's demo script runs it) is :mod:`msfnet_caffe.cli.deploy`.
"""
from __future__ import annotations

import argparse
import errno
import logging
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from msfnet_caffe.runtime.device import select_device
from msfnet_caffe.errors import MsfnetCaffeError, UsageError, require_file
from msfnet_caffe.layers.base import shape_str

__all__ = ["layer_flops", "main"]

PROG = "msfnet-caffe"

def layer_flops(net, index: int) -> int:
    """Forward FLOPs of the net's layer ``index``: the layer's own count for its blob shapes."""
    layer = net.layers[index]
    shapes = net.blob_shapes
    return layer.flops([shapes[b] for b in layer.spec.bottoms], [shapes[t] for t in layer.spec.tops])


def _add_model_arguments(parser: argparse.ArgumentParser, *, default_phase: str, weights: bool = True) -> None:
    """``--model``, ``--phase`` and (optionally) ``--weights``, as every command that builds a net takes them."""
    parser.add_argument("--model", required=True, metavar="NET.prototxt", help="the net definition")
    parser.add_argument("--phase", type=str.upper, choices=["TRAIN", "TEST"], default=default_phase,
                        help=f"the phase whose include/exclude rules select the layers (default: {default_phase})")
    if weights:
        parser.add_argument("--weights", metavar="W.caffemodel", help="weights to copy in (by layer name, as Caffe)")


def _model_files(args: argparse.Namespace) -> tuple[str, str | None]:
    """The ``--model`` and ``--weights`` files, checked to exist."""
    return require_file(args.model, "model"), (require_file(args.weights, "weights") if args.weights else None)


def _net_with_weights(model: str, weights: str | None, phase: str):
    """The net in ``phase``, with the weights copied in (Caffe's CopyTrainedLayersFrom) when given; returns the
    net and the copy summary (None without weights)."""
    from msfnet_caffe.net import Net
    from msfnet_caffe.net_io import copy_from

    net = Net(model, phase)
    return net, (copy_from(net, weights) if weights is not None else None)


def _cmd_net(args: argparse.Namespace, out) -> None:
    model, weights = _model_files(args)
    net, summary = _net_with_weights(model, weights, args.phase)
    if summary is not None:
        line = f"Weights: {weights}: copied {len(summary.copied)} layer(s)"
        if summary.missing:
            line += f"; not in the file (initialised): {', '.join(summary.missing)}"
        if summary.ignored:
            line += f"; ignored {len(summary.ignored)} file layer(s) not in the net"
        print(line, file=out)
    print(f"Net '{net.name}' ({net.phase.name}): {len(net.layers)} layers", file=out)
    total_flops = 0
    for index, (name, layer) in enumerate(zip(net.layer_names, net.layers)):
        spec = layer.spec
        params = sum(p.numel() for p in layer.blobs)
        flops = layer_flops(net, index)
        total_flops += flops
        bottoms = ", ".join(spec.bottoms)
        print(f"{name} ({spec.type}): {bottoms + ' ' if bottoms else ''}-> {', '.join(spec.tops)}", file=out)
        for top in spec.tops:
            print(f"    Top shape: {shape_str(net.blob_shapes[top])}", file=out)
        print(f"    Parameters: {params}  FLOPs: {flops}", file=out)
    unique = {id(p): p for layer in net.layers for p in layer.blobs}
    print(f"Total parameters: {sum(p.numel() for p in unique.values())}", file=out)
    print(f"Total FLOPs: {total_flops}", file=out)
    print(f"Memory (estimated from the shapes): {net.memory_estimate().describe()}", file=out)


def _add_net_command(commands) -> None:
    net = commands.add_parser("net", help="build a net and print its layers, shapes, parameters and FLOPs",
                              description="Build a net from prototxt and print every layer with its top shapes, "
                                          "parameter count and forward FLOPs, then the totals.")
    _add_model_arguments(net, default_phase="TEST")
    net.add_argument("-v", "--verbose", action="store_true", help="log the net's setup (INFO) to stderr")
    net.set_defaults(run=_cmd_net)


def _cmd_draw(args: argparse.Namespace, out) -> None:
    from msfnet_caffe.cli.draw import draw

    net, _ = _net_with_weights(require_file(args.model, "model"), None, args.phase)
    path = draw(net, args.output, rankdir=args.rankdir, shapes=not args.no_shapes)
    print(f"Drawing net '{net.name}' ({net.phase.name}, {len(net.layers)} layers) to {path}", file=out)


def _add_draw_command(commands) -> None:
    from msfnet_caffe.cli.draw import RANKDIRS

    draw = commands.add_parser("draw", help="draw a net as a graph (.dot, or .png/.svg/.pdf with Graphviz)",
                               description="Draw a net like Caffe's draw_net.py: layers as nodes, blobs as edges "
                                           "labelled with their shapes. The output's extension picks the format: "
                                           ".dot is written directly, .png/.svg/.pdf need Graphviz's dot.")
    _add_model_arguments(draw, default_phase="TEST", weights=False)
    draw.add_argument("output", metavar="OUT.dot|OUT.png|OUT.svg|OUT.pdf", help="the picture to write")
    draw.add_argument("--rankdir", type=str.upper, choices=RANKDIRS, default="LR",
                      help="direction of the graph layout, as draw_net.py (default: LR)")
    draw.add_argument("--no-shapes", action="store_true", help="label edges with blob names only")
    draw.set_defaults(run=_cmd_draw)


def _cmd_train(args: argparse.Namespace, out) -> None:
    from msfnet_caffe.cli.train import train

    # Under torchrun only rank 0 reads the solver state (and sends it to the others): check it there alone.
    reads_state = os.environ.get("RANK", "0") == "0"
    train(require_file(args.solver, "solver"), weights=[args.weights] if args.weights else [],
          snapshot=require_file(args.snapshot, "solver state") if args.snapshot and reads_state
          else args.snapshot, gpu=args.gpu,
          sigint_effect=args.sigint_effect, sighup_effect=args.sighup_effect,
          sigterm_effect=args.sigterm_effect, progress=args.progress,
          quiet=args.quiet, collective_timeout=args.collective_timeout, nonfinite_effect=args.nonfinite_effect)


def _add_train_command(commands) -> None:
    from msfnet_caffe.cli.train import EFFECTS, NONFINITE_EFFECTS

    train = commands.add_parser("train", help="train a net with a Caffe solver (as caffe train)",
                                description="Train as Caffe's 'caffe train' does: Caffe's log lines on stderr, "
                                            "snapshots as <prefix>_iter_<N>.caffemodel / .solverstate, SIGINT "
                                            "and SIGTERM stop (and snapshot), SIGHUP snapshots.")
    train.add_argument("--solver", required=True, metavar="S.prototxt", help="the solver definition")
    train.add_argument("--weights", metavar="W.caffemodel[,W2]",
                       help="weights to fine-tune from (by layer name; comma-separated for several)")
    train.add_argument("--snapshot", metavar="X.solverstate", help="resume training from this solver state")
    train.add_argument("--gpu", metavar="N|all|cpu",
                       help="device: a CUDA id, all, or cpu (default: the solver's solver_mode / device_id, "
                            "else the CPU)")
    train.add_argument("--sigint_effect", "--sigint-effect", choices=list(EFFECTS), default="stop",
                       help="what SIGINT (Ctrl-C) does (default: stop)")
    train.add_argument("--sighup_effect", "--sighup-effect", choices=list(EFFECTS), default="snapshot",
                       help="what SIGHUP does (default: snapshot)")
    train.add_argument("--sigterm_effect", "--sigterm-effect", choices=list(EFFECTS), default="stop",
                       help="what SIGTERM (kill, timeout, a scheduler's preemption) does (default: stop, with a "
                            "snapshot as for SIGINT; not in Caffe)")
    train.add_argument("--nonfinite_effect", "--nonfinite-effect", choices=list(NONFINITE_EFFECTS), default="stop",
                       help="what a loss or parameter that is inf or NaN does: stop (the default: exit 1 naming the "
                            "iteration and layer, no snapshot of that state) or none (train on, as Caffe does)")
    train.add_argument("--collective_timeout", "--collective-timeout", type=float, metavar="MINUTES",
                       help="under torchrun: how long a rank waits for the others, e.g. during rank 0's test passes "
                            "(default: torch's, 30 min for gloo, 10 for NCCL)")
    train.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                       help="show the progress line (iter/s, ETA) on stderr (default: only on a terminal)")
    train.add_argument("-q", "--quiet", action="store_true", help="log warnings and errors only")
    train.set_defaults(run=_cmd_train)


def _cmd_time(args: argparse.Namespace, out) -> None:
    import torch

    from msfnet_caffe.cli.timing import format_report, time_net

    model, weights = _model_files(args)
    if args.iterations < 1:
        raise UsageError(f"--iterations must be at least 1, got {args.iterations}")
    net, _ = _net_with_weights(model, weights, args.phase)

    print(f"Net '{net.name}' ({net.phase.name}): {len(net.layers)} layers, {torch.get_num_threads()} threads",
          file=out)
    report = time_net(net, args.iterations, log=lambda line: print(line, file=out, flush=True))
    for line in format_report(report, args.sort):
        print(line, file=out)


def _add_time_command(commands) -> None:
    timing = commands.add_parser("time", help="time a net's forward and backward passes layer by layer, as caffe time",
                                 description="Benchmark a net as 'caffe time': one warm-up, then per iteration the "
                                             "forward-backward time, then every layer's average forward and "
                                             "backward time and the totals. Input blobs get random values.")
    _add_model_arguments(timing, default_phase="TRAIN")  # TRAIN by default, as caffe time
    timing.add_argument("--iterations", type=int, default=50, help="timed iterations (default: 50, as Caffe)")
    timing.add_argument("--sort", choices=["time", "net"], default="time",
                        help="order of the per-layer lines: by forward + backward time (default) or net order")
    timing.set_defaults(run=_cmd_time)


def _cmd_plot_log(args: argparse.Namespace, out) -> None:
    from msfnet_caffe.cli.training_log import parse_log, plot_log, write_csv

    log_path = Path(require_file(args.log, "log"))
    prefix = Path(args.out) if args.out else log_path.with_suffix("")
    if not prefix.parent.is_dir():
        raise UsageError(f"{prefix.parent}: no such directory for the outputs")
    log = parse_log(log_path)
    for kind, table in (("train", log.train), ("test", log.test)):
        path = write_csv(table, f"{prefix}.{kind}.csv")
        print(f"{path}: {len(table.rows)} rows, columns {', '.join(table.columns)}", file=out)
    if not args.no_plot:
        try:
            path = plot_log(log, f"{prefix}.png", title=log_path.name)
        except ImportError as error:
            raise UsageError(f"{error}; or pass --no-plot for the CSV files only") from None
        print(f"{path}: loss, learning rate and test outputs over iterations", file=out)


def _add_plot_log_command(commands) -> None:
    plot = commands.add_parser("plot-log", help="parse a Caffe-format training log into CSV and plot it",
                               description="Parse a training log in Caffe's format (msfnet-caffe train's, or real "
                                           "Caffe's) into PREFIX.train.csv and PREFIX.test.csv (columns as Caffe's "
                                           "parse_log.py: NumIters, Seconds, LearningRate, outputs) and plot loss, "
                                           "learning rate and test outputs to PREFIX.png (needs matplotlib).")
    plot.add_argument("log", metavar="TRAIN.log", help="the training log")
    plot.add_argument("--out", metavar="PREFIX", help="output prefix (default: the log's path without suffix)")
    plot.add_argument("--no-plot", action="store_true", help="write the CSV files only")
    plot.set_defaults(run=_cmd_plot_log)


def _cmd_demo(args: argparse.Namespace, out) -> int:
    from msfnet_caffe.cli.demo import DemoStopped, run_demo

    for option, value in (("--iterations", args.iterations), ("--evaluate-every", args.evaluate_every),
                          ("--pairs", args.pairs)):
        if value is not None and value < 1:
            raise UsageError(f"{option} must be at least 1, got {value}")
    try:
        run_demo(iterations=args.iterations, pairs=args.pairs, progress=not args.no_progress,
                 evaluate_every=args.evaluate_every, snapshot=args.snapshot)
    except DemoStopped as stopped:
        return 128 + stopped.signum
    return 0


def _cmd_reproduce(args: argparse.Namespace, out) -> int:
    from msfnet_caffe.cli.reproduce import ReproduceStopped, reproduce

    try:
        reproduce(scale=args.scale, out=args.out, rows=args.rows.split(",") if args.rows else None, seeds=args.seeds,
                  root=args.root, train_list=args.train_list, test_list=args.test_list, iterations=args.iterations,
                  test_pairs=args.test_pairs, workers=args.workers, gpu=args.gpu,
                  keep_snapshots=args.keep_snapshots, processes=args.processes, side_by_side=args.side_by_side_of)
    except ReproduceStopped as stopped:
        return 128 + stopped.signum
    return 0


def _add_reproduce_command(commands) -> None:
    from msfnet_caffe.cli.reproduce import ROWS, SCALES

    command = commands.add_parser(
        "reproduce", help="the paper's Scene Flow rows (Tables 2-5): train, test, and the table beside the paper's",
        description="Train every row (MSFNet, its ablations, DispNetC) with its solver, test its final snapshot on "
                    "the held-out split, and write DIR/results.csv, table.md and table.png. Interrupt it anywhere "
                    "and re-run the same command: it goes on from each job's last snapshot.")
    command.add_argument("--scale", choices=SCALES, required=True,
                         help="paper: the solvers of prototxt/ on Scene Flow; cpu: one short schedule for every row "
                              "on the synthetic set")
    command.add_argument("--out", required=True, metavar="DIR", help="where the jobs and the tables go")
    command.add_argument("--rows", metavar="ROW[,ROW]", help=f"the rows to run (default all: {', '.join(ROWS)})")
    command.add_argument("--seeds", default="1", metavar="K|ROW=K[,...]",
                         help="seeds per row: K for all, ROW=K for one (e.g. 1,msfnet=3); default 1")
    command.add_argument("--root", metavar="DIR", help="the data: FlyingThings3D (paper; default "
                                                       "data/FlyingThings3D) or the synthetic set (cpu; default "
                                                       "data/synthetic, generated as the demo's when absent)")
    command.add_argument("--train-list", metavar="LIST", help="paper: the training list (default "
                                                              "data/sceneflow_train.txt, from crl-filter)")
    command.add_argument("--test-list", metavar="LIST", help="paper: the test list (default "
                                                             "data/sceneflow_test.txt, from crl-filter)")
    command.add_argument("--iterations", type=int, metavar="N",
                         help="train N iterations instead of the schedule's (cpu: its steps and snapshots scaled "
                              "with it; paper: max_iter alone)")
    command.add_argument("--test-pairs", type=int, metavar="N", help="test on the first N held-out pairs only")
    command.add_argument("--workers", type=int, metavar="N", help="data workers per StereoData layer (default: the "
                                                                   "net files')")
    command.add_argument("--gpu", metavar="N|all|cpu",
                         help="device: a CUDA id, all (one process per device, the jobs side by side) or cpu "
                              "(default: the solvers' solver_mode, the CPU at the cpu scale)")
    command.add_argument("--processes", type=int, default=1, metavar="N",
                         help="on the CPU: N processes side by side, each with 1/N of the threads, taking the jobs "
                              "(default 1; 2 on two cores trained 1.1-1.4x the iterations per second)")
    # Set by --gpu all and --processes for the processes they start: the ETA shares the later jobs among them.
    command.add_argument("--side-by-side-of", type=int, default=1, help=argparse.SUPPRESS)
    command.add_argument("--keep-snapshots", action="store_true",
                         help="keep every snapshot of a tested job (Caffe's habit); default: only its final one")
    command.set_defaults(run=_cmd_reproduce)


def _add_demo_command(commands) -> None:
    demo = commands.add_parser("demo", help="the main job: train MSFNet on the synthetic set on the CPU and "
                                            "evaluate it against the untrained net and StereoSGBM",
                               description="Generate data/synthetic if needed, train MSFNet with "
                                           "prototxt/solver_synthetic.prototxt on the CPU, then print EPE and >3px "
                                           "on held-out pairs for the trained net, the untrained net and OpenCV's "
                                           "StereoSGBM. Run from the repository root. It takes about 5 min on an "
                                           "AVX2 AMD EPYC with a 190 GFLOP/s float32 matmul; after a few training "
                                           "iterations it "
                                           "prints the time per iteration measured and the training time that "
                                           "projects.")
    demo.add_argument("--iterations", type=int, default=None, help="training iterations (default: the solver's)")
    demo.add_argument("--pairs", type=int, default=40, help="held-out pairs to evaluate (default: 40)")
    demo.add_argument("--evaluate-every", type=int, default=None, metavar="K",
                      help="the learning curve: evaluate the weights at iteration 0 and every K iterations on the "
                           "held-out pairs (CSV and figure next to the snapshots)")
    demo.add_argument("--snapshot", metavar="X.solverstate",
                      help="resume the training of an earlier demo run from this solver state (with "
                           "--evaluate-every, its learning curve goes on)")
    demo.add_argument("--no-progress", action="store_true",
                      help="no progress line while training and no progress bar while evaluating")
    demo.set_defaults(run=_cmd_demo)


def _add_progress_argument(parser: argparse.ArgumentParser, what: str) -> None:
    parser.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                        help=f"draw a progress bar ({what} done, rate, ETA) on stderr (default: only on a terminal)")


def _add_method_arguments(parser: argparse.ArgumentParser, *, method_metavar: str, method_help: str,
                          classical_help: str, interpolate_help: str) -> None:
    """What ``test`` and ``infer`` both take to choose and set up their methods: ``--model``, ``--weights``,
    ``--method``, ``--classical-max-disparity``, ``--no-interpolate``, ``--gpu`` and ``--progress``."""
    parser.add_argument("--model", metavar="DEPLOY.prototxt", help="the deploy net (inputs: left, right image)")
    parser.add_argument("--weights", metavar="W.caffemodel", help="its trained weights")
    parser.add_argument("--method", action="append", metavar=method_metavar, help=method_help)
    parser.add_argument("--classical-max-disparity", type=int, metavar="D", help=classical_help)
    parser.add_argument("--no-interpolate", action="store_true", help=interpolate_help)
    parser.add_argument("--gpu", metavar="N|cpu", help="run the net on CUDA device N (default: the CPU)")
    _add_progress_argument(parser, "pairs")


def _method_maker(args: argparse.Namespace, *, task: str, one: bool = False):
    """``test``'s and ``infer``'s methods (net / sgbm / bm, :mod:`msfnet_caffe.cli.predict`) from
    :func:`_add_method_arguments`' options, checked now (names, model and weights files, device); returns the
    function that builds them, given the SGBM / BM search range to use without ``--classical-max-disparity``."""
    from msfnet_caffe.cli.predict import make_methods, parse_method_names

    names = parse_method_names(args.method, have_model=args.model is not None, have_weights=args.weights is not None)
    if one and len(names) != 1:
        raise UsageError(f"{args.command} runs one method at a time, got {', '.join(names)}")
    model = require_file(args.model, "model") if args.model else None
    weights = require_file(args.weights, "weights") if args.weights else None
    device = select_device(args.gpu, task=task)

    max_pixels = getattr(args, "max_pixels", None)
    if max_pixels is not None and "net" not in names:
        raise UsageError("--max-pixels is the net's: it goes with --model")

    def build(classical_max_disparity: int):
        return make_methods(names, model=model, weights=weights, device=device,
                            classical_max_disparity=args.classical_max_disparity or classical_max_disparity,
                            max_pixels=max_pixels)

    return build


def _cmd_test(args: argparse.Namespace, out) -> None:
    from msfnet_caffe.cli.evaluate import (
        check_csv_path,
        classical_max_disparity_for,
        dataset_samples,
        evaluate,
        make_protocol,
        open_dataset,
        pair_samples,
    )
    from msfnet_caffe.cli.predict import read_pair_list

    if (args.dataset is None) == (args.pairs is None):
        raise UsageError("give a dataset (--dataset with --root) or --pairs LIST, one of them")
    if args.dataset is not None and args.root is None:
        raise UsageError(f"--dataset {args.dataset} needs --root DIR")
    if args.pairs is not None and any(v is not None for v in (args.root, args.split, args.list_file, args.pass_)):
        raise UsageError("--root, --split, --list-file and --pass go with --dataset, not with --pairs")
    if args.iterations is not None and args.iterations < 1:
        raise UsageError(f"--iterations must be at least 1, got {args.iterations}")
    make_methods = _method_maker(args, task="testing")
    if args.dataset is not None:
        opened = open_dataset(args.dataset, args.root, split=args.split, list_file=args.list_file, pass_=args.pass_)
        title, protocol_name, count = opened.description, opened.protocol, len(opened.dataset)
    else:
        entries = read_pair_list(require_file(args.pairs, "pair list"))
        title, protocol_name, count = f"pair list {args.pairs}", "sceneflow", len(entries)
    protocol = make_protocol(protocol_name, max_disparity=args.max_disparity, full_range=args.full_range,
                             interpolate=not args.no_interpolate)
    if args.csv is not None:
        check_csv_path(args.csv)
    # Both check every file of the chosen samples now, before a long run.
    if args.dataset is not None:
        samples = dataset_samples(opened.dataset, args.iterations)
    else:
        samples = pair_samples(entries, args.iterations)
    total = min(count, args.iterations or count)
    methods = make_methods(classical_max_disparity_for(protocol))
    evaluate(samples, methods, protocol, title=title, total=total, out=out, csv_path=args.csv,
             progress=args.progress)


def _add_test_command(commands) -> None:
    from msfnet_caffe.cli.evaluate import DATASETS

    test = commands.add_parser("test", help="score a deploy net (and/or SGBM, BM) on a stereo dataset, as caffe test",
                               description="Run a deploy net with trained weights, and/or OpenCV's StereoSGBM / "
                                           "StereoBM, on a dataset or a pair list and print per-image and summary "
                                           "metrics in the paper's table layout: Scene Flow EPE and >3px (Table 5), "
                                           "KITTI 2015 D1-bg / D1-fg / D1-all for All and Noc (Table 6).")
    _add_method_arguments(
        test, method_metavar="net|sgbm|bm[,...]",
        method_help="what to evaluate, repeated or comma-separated, side by side (default: net)",
        classical_help="disparities SGBM / BM search, rounded up to 16s (default: --max-disparity, or 256 for KITTI "
                       "and the full range)",
        interpolate_help="count missing predictions as errors instead of filling them as the KITTI devkit does")
    test.add_argument("--dataset", choices=list(DATASETS), help="the dataset (with --root)")
    test.add_argument("--root", metavar="DIR", help="the dataset's folder")
    test.add_argument("--split", help="sceneflow, synthetic: TRAIN or TEST (default TEST); kitti2015: val (default: "
                                      "prototxt/kitti2015_val.txt), train (kitti2015_train.txt) or training (all 200)")
    test.add_argument("--list-file", metavar="F", help="the sample ids to use, one per line (instead of --split)")
    test.add_argument("--pass", dest="pass_", choices=["clean", "final"], help="Scene Flow's render pass (default: "
                                                                                 "clean)")
    test.add_argument("--pairs", metavar="LIST", help="a list of 'left right gt' lines instead of a dataset")
    test.add_argument("--iterations", type=int, help="test the first N images only (default: all)")
    limits = test.add_mutually_exclusive_group()
    limits.add_argument("--max-disparity", type=float, metavar="D",
                        help="Scene Flow: count ground truth 0 < d < D only (default: 192)")
    limits.add_argument("--full-range", action="store_true", help="Scene Flow: count every valid ground truth")
    test.add_argument("--csv", metavar="F.csv", help="write per-image, mean and pooled metrics to this CSV file")
    test.set_defaults(run=_cmd_test)


def _cmd_infer(args: argparse.Namespace, out) -> None:
    from msfnet_caffe.cli.predict import PairEntry, infer, kitti_submission, pairs_from_dirs, read_pair_list

    modes = {"LEFT RIGHT": bool(args.images), "--pairs": args.pairs is not None,
             "--left-dir": args.left_dir is not None, "--kitti-submission": args.kitti_submission is not None}
    chosen = [mode for mode, given in modes.items() if given]
    if len(chosen) != 1:
        raise UsageError(f"give one input: LEFT RIGHT, --pairs LIST, --left-dir/--right-dir or --kitti-submission "
                         f"DIR (got {', '.join(chosen) or 'none'})")
    if args.images and len(args.images) != 2:
        raise UsageError(f"expected two images, LEFT RIGHT, got {len(args.images)}")
    if args.gt is not None and not args.images:
        raise UsageError("--gt goes with LEFT RIGHT (a pair list takes ground truth as its third column)")
    if (args.left_dir is None) != (args.right_dir is None) or (args.left_dir is None and (
            args.gt_dir is not None or args.pattern != "*")):
        raise UsageError("--left-dir and --right-dir go together (--gt-dir and --pattern with them)")
    if (args.kitti_submission is None) != (args.kitti_root is None):
        raise UsageError("--kitti-submission DIR and --kitti-root ROOT go together")
    if args.kitti_submission is None and args.out is None:
        raise UsageError("--out DIR is required (where the disparity files go)")
    if args.kitti_submission is not None and (args.out is not None or args.figure):
        raise UsageError("--kitti-submission writes DIR/disp_0 only: drop --out / --figure")
    method, = _method_maker(args, task="inference", one=True)(256 if args.kitti_submission is not None else 192)
    if args.kitti_submission is not None:
        kitti_submission(method, args.kitti_root, args.kitti_submission, progress=args.progress, out=out)
        return
    if args.images:
        left, right = (Path(p) for p in args.images)
        entries = [PairEntry(left.stem, left, right, Path(args.gt) if args.gt else None, str(left))]
    elif args.pairs is not None:
        entries = read_pair_list(require_file(args.pairs, "pair list"))
    else:
        entries = pairs_from_dirs(args.left_dir, args.right_dir, args.gt_dir, args.pattern)
    infer(entries, method, args.out, figure=args.figure, max_disparity=args.max_disparity, color_max=args.color_max,
          interpolate=not args.no_interpolate, progress=args.progress, out=out)


def _pixel_count(text: str) -> int:
    """``--max-pixels``: a whole number, or one with K or M (thousand, million): ``2M``, ``1.5M``, ``800K``."""
    factor = {"k": 10 ** 3, "m": 10 ** 6}.get(text[-1:].lower(), 1)
    try:
        value = float(text[:-1] if factor > 1 else text) * factor
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a pixel count (e.g. 2000000 or 2M), got {text!r}") from None
    if not value >= 1:
        raise argparse.ArgumentTypeError(f"expected at least 1 pixel, got {text!r}")
    return int(value)


def _add_infer_command(commands) -> None:
    infer = commands.add_parser("infer", help="disparity maps (PFM, KITTI PNG, colour) for stereo pairs; KITTI "
                                              "submission",
                                description="Compute disparity for one pair, a pair list or two folders with a "
                                            "deploy net (padded to multiples of 64, cropped back) or SGBM / BM, and "
                                            "write NAME.pfm, NAME_disp.png (KITTI 16-bit), NAME_color.png; with "
                                            "ground truth NAME_error.png and the metrics; with --figure the Fig. 4 "
                                            "panels. --kitti-submission writes the leaderboard's disp_0 folder.")
    infer.add_argument("images", nargs="*", metavar="LEFT RIGHT", help="one stereo pair")
    _add_method_arguments(
        infer, method_metavar="net|sgbm|bm", method_help="what computes the disparity (default: net)",
        classical_help="disparities SGBM / BM search (default: 192; 256 for --kitti-submission)",
        interpolate_help="do not fill missing predictions (devkit interpolation) in the metrics and pictures")
    infer.add_argument("--gt", metavar="GT.pfm|GT.png", help="ground truth of the pair LEFT RIGHT")
    infer.add_argument("--pairs", metavar="LIST", help="pairs as lines 'left right [gt]'")
    infer.add_argument("--left-dir", metavar="DIR", help="left images (each with the same file name in --right-dir)")
    infer.add_argument("--right-dir", metavar="DIR", help="right images")
    infer.add_argument("--gt-dir", metavar="DIR", help="ground truth NAME.pfm or NAME.png for --left-dir's images")
    infer.add_argument("--pattern", default="*", metavar="GLOB",
                       help="--left-dir's files to use (default: every image; e.g. '*_10.png' for KITTI)")
    infer.add_argument("--out", metavar="DIR", help="the output folder (created)")
    infer.add_argument("--figure", action="store_true", help="also write NAME_figure.png (left, disparity, error)")
    infer.add_argument("--max-disparity", type=float, metavar="D",
                       help="metrics count ground truth 0 < d < D only (default: the full range)")
    infer.add_argument("--color-max", type=float, metavar="D",
                       help="disparity shown white in the colour maps (default: the ground truth's maximum, else "
                            "the prediction's)")
    infer.add_argument("--max-pixels", type=_pixel_count, metavar="N",
                       help="run a pair of more than N pixels (e.g. 2000000 or 2M) resized to at most N, aspect "
                            "kept; its disparity is resized back and scaled by the width ratio")
    infer.add_argument("--kitti-submission", metavar="DIR", help="write DIR/disp_0/NNNNNN_10.png for the 200 "
                                                                 "KITTI 2015 test pairs")
    infer.add_argument("--kitti-root", metavar="ROOT", help="the KITTI 2015 stereo folder (holding testing/)")
    infer.set_defaults(run=_cmd_infer)


def _cmd_deploy(args: argparse.Namespace, out) -> None:
    from msfnet_caffe.cli.deploy import run_deploy

    if args.input_net is not None:
        from msfnet_caffe.files.atomic import write_atomically
        from msfnet_caffe.cli.deploy import input_fed_net

        if args.left is not None or args.size is None:
            raise UsageError("--input-net OUT.prototxt takes --size WIDTHxHEIGHT and no images")
        width, height = args.size
        write_atomically(args.input_net, input_fed_net(args.template, width, height, args.script,
                                                       dict(args.set)).encode())
        print(args.input_net, file=out)
        return
    if args.left is None or args.right is None or args.out is None:
        raise UsageError("give LEFT RIGHT and --out DIR (or --input-net OUT.prototxt --size WIDTHxHEIGHT)")
    if args.weights is None and not args.no_weights:
        raise UsageError("--weights W.caffemodel is required (as caffe test's -weights); --no-weights runs the "
                         "net as initialised, for timing")
    if args.weights is not None and args.no_weights:
        raise UsageError("--weights and --no-weights exclude each other")
    device = select_device(args.gpu, task="deploy")
    result = run_deploy(args.template, args.weights, args.left, args.right, args.out, device=device,
                        script=args.script, values=dict(args.set))
    values = ", ".join(f"{name} = {value}" for name, value in result.values.items())
    print(f"{len(result.pairs)} pair(s), {values}", file=out)
    for path in result.written:
        print(path, file=out)
    print(f"forward passes: {result.seconds:.2f} s ({result.seconds / len(result.pairs):.2f} s per pair)", file=out)


def _size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT (e.g. 960x576), got {text!r}") from None
    if width < 1 or height < 1:
        raise argparse.ArgumentTypeError(f"the size must be positive, got {text!r}")
    return width, height


def _assignment(text: str) -> tuple[str, str]:
    name, equals, value = text.partition("=")
    if not equals or not name:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    return name, value


def _add_deploy_command(commands) -> None:
    from msfnet_caffe.cli.deploy import SCRIPTS

    deploy = commands.add_parser("deploy", help="run a DispNet-fork deploy.tpl.prototxt on a pair or two lists, as "
                                                "the fork's demo.py",
                                 description="Fill the template's $TARGET_WIDTH, $TARGET_HEIGHT, $ADAPTED_WIDTH, "
                                             "$ADAPTED_HEIGHT (rounded up to multiples of 64), $SCALE_WIDTH and "
                                             "$SCALE_HEIGHT from the image size, write the lists tmp/img1.txt "
                                             "(left) and tmp/img2.txt (right) its ImageData layers read (in a "
                                             "temporary folder), and run it in the TEST phase once per pair, as "
                                             "caffe test -iterations N; its PFMWriter writes under --out (the "
                                             "filled template is kept there as deploy.prototxt).")
    deploy.add_argument("left", nargs="?", metavar="LEFT", help="the left image, or a list of left images (NAME.txt)")
    deploy.add_argument("right", nargs="?", metavar="RIGHT",
                        help="the right image, or a list of right images (NAME.txt)")
    deploy.add_argument("--template", required=True, metavar="T.tpl.prototxt", help="the deploy template")
    deploy.add_argument("--weights", metavar="W.caffemodel", help="the trained weights (copied by layer name)")
    deploy.add_argument("--no-weights", action="store_true", help="run without weights (the net as initialised)")
    deploy.add_argument("--out", metavar="DIR", help="the output folder (created)")
    deploy.add_argument("--input-net", metavar="OUT.prototxt",
                        help="instead of running: write the template filled for --size as a deploy net fed by Input "
                             "layers, with the output pfm_disp (what its PFMWriter writes), for msfnet-caffe test / "
                             "infer")
    deploy.add_argument("--size", type=_size, metavar="WIDTHxHEIGHT", help="the image size for --input-net")
    deploy.add_argument("--script", choices=list(SCRIPTS), default="dispnet",
                        help="whose script's variables to fill: dispnet (the DispNet fork's demo.py, the default) or "
                             "iresnet-rob (iResNet's test_rob.py: its enlarged, capped size; $TARGET_FOLDER, "
                             "$METHOD_NAME)")
    deploy.add_argument("--set", type=_assignment, action="append", default=[], metavar="NAME=VALUE",
                        help="set a template variable (e.g. IMG_NUM=000000), for one no script fills or to override "
                             "one; repeatable")
    deploy.add_argument("--gpu", metavar="N|cpu", help="run the net on CUDA device N (default: the CPU)")
    deploy.add_argument("-v", "--verbose", action="store_true", help="show the INFO log (Caffe's lines) on stderr")
    deploy.set_defaults(run=_cmd_deploy)


def _cmd_crl_filter(args: argparse.Namespace, out) -> None:
    from msfnet_caffe.data.lists import write_crl_list
    from msfnet_caffe.runtime.progress import progress_callback

    result = write_crl_list(args.root, args.split, args.out, workers=args.workers, skip_bad=args.skip_bad,
                            progress=progress_callback(args.progress, sys.stderr, unit="map"))
    total = len(result.kept) + len(result.dropped) + len(result.bad)
    print(f"{args.out}: kept {len(result.kept)} of {total} {args.split} samples (dropped {len(result.dropped)}, "
          f"unreadable {len(result.bad)})", file=out)


def _add_crl_filter_command(commands) -> None:
    crl = commands.add_parser("crl-filter", help="CRL's filter of a FlyingThings3D split, to a list file",
                              description="Apply the CRL filter (drop samples with too many disparities above "
                                          "300 px) to a FlyingThings3D split and write the kept sample ids to a "
                                          "list file (msfnet_caffe.data.lists).")
    crl.add_argument("--root", required=True, help="the FlyingThings3D folder (holding disparity/)")
    crl.add_argument("--split", required=True, choices=("TRAIN", "TEST"))
    crl.add_argument("--out", required=True, help="the list file to write")
    crl.add_argument("--workers", type=int, default=1, help="reader processes (default 1)")
    crl.add_argument("--skip-bad", action="store_true", help="leave unreadable maps out instead of stopping")
    _add_progress_argument(crl, "disparity maps")
    crl.set_defaults(run=_cmd_crl_filter)


def _cmd_kitti_split(args: argparse.Namespace, out) -> None:
    from msfnet_caffe.data.lists import write_kitti2015_split

    for path in write_kitti2015_split(args.out_dir, args.seed):
        print(path, file=out)


def _add_kitti_split_command(commands) -> None:
    from msfnet_caffe.data.lists import KITTI2015_SPLIT_SEED

    kitti = commands.add_parser("kitti-split", help="the KITTI 2015 160/40 split lists",
                                description="Write the KITTI 2015 160/40 train / val split lists "
                                            "(kitti2015_train.txt, kitti2015_val.txt).")
    kitti.add_argument("--seed", type=int, default=KITTI2015_SPLIT_SEED, help=f"default {KITTI2015_SPLIT_SEED}")
    kitti.add_argument("--out-dir", default="prototxt", help="default prototxt")
    kitti.set_defaults(run=_cmd_kitti_split)


def _cmd_synthetic(args: argparse.Namespace, out) -> None:
    import time

    from msfnet_caffe.data.synthetic import generate
    from msfnet_caffe.runtime.progress import progress_callback

    start = time.perf_counter()
    manifest = generate(args.out, args.train, args.test, args.height, args.width, args.seed, args.workers,
                        progress_callback(args.progress, sys.stderr, unit="pair"), max_disparity=args.max_disparity)
    s = manifest["stats"]
    print(f"wrote {args.train} TRAIN + {args.test} TEST pairs of {args.height}x{args.width} to {args.out} in "
          f"{time.perf_counter() - start:.1f} s; disparity {s['disparity_min']:.1f} to {s['disparity_max']:.1f} px, "
          f"{100 * s['occluded_fraction']:.1f} % of left pixels occluded", file=out)


def _add_synthetic_command(commands) -> None:
    from msfnet_caffe.data.synthetic import DEFAULTS

    synthetic = commands.add_parser("synthetic", help="write the synthetic stereo set (Scene Flow layout)",
                                    description="Write a synthetic stereo set in the Scene Flow layout "
                                                "(msfnet_caffe.data.synthetic).")
    synthetic.add_argument("--out", required=True,
                           help="output folder (missing, empty or a previous synthetic set)")
    for name in ("train", "test", "height", "width", "seed"):
        synthetic.add_argument(f"--{name}", type=int, default=DEFAULTS[name], help=f"default {DEFAULTS[name]}")
    synthetic.add_argument("--max-disparity", type=float, default=DEFAULTS["max_disparity"], metavar="D",
                           help="scale each scene's disparities down so that none exceeds D pixels (default: the "
                                "scene's own, up to ~31 %% of the width)")
    synthetic.add_argument("--workers", type=int, default=None, help="processes (default: the usable CPUs)")
    _add_progress_argument(synthetic, "pairs")
    synthetic.set_defaults(run=_cmd_synthetic)


# Each command adds its subparser and sets ``run`` (a function of the parsed arguments and stdout).
_COMMAND_ADDERS = [_add_demo_command, _add_reproduce_command, _add_net_command, _add_draw_command,
                   _add_time_command, _add_plot_log_command, _add_train_command, _add_test_command,
                   _add_infer_command, _add_deploy_command, _add_crl_filter_command, _add_kitti_split_command,
                   _add_synthetic_command]


def _build_parser(prog: str = PROG, adders=_COMMAND_ADDERS) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description="Caffe-faithful MSFNet tools on PyTorch.")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for add_command in adders:
        add_command(commands)
    return parser


# OS errors that say what the machine lacks (space, quota, a file-size limit, a working disk, a writable file
# system), not what the program got wrong: one line even when the error names no file.
_ENVIRONMENT_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EIO, errno.EROFS})


def _report(error: BaseException) -> int:
    message = " ".join(str(error).split("\n")) or type(error).__name__
    print(f"{PROG}: error: {message}", file=sys.stderr)
    return 1


def main(argv: Sequence[str] | None = None) -> int:
    """Runs the command line; returns the exit status (0 success, 1 a file or an option could not be used, 128 + N
    a demo stopped by signal N).

    The project's errors (:class:`~msfnet_caffe.errors.MsfnetCaffeError`) and the OS's about a named file
    (missing, unreadable, a folder, disk full) print one ``msfnet-caffe: error: ...`` line; anything else is a bug
    and propagates with its traceback."""
    return _run(_build_parser(), argv)


def _run(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> int:
    args = parser.parse_args(argv)
    if getattr(args, "verbose", False):
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
        root = logging.getLogger("msfnet_caffe")
        root.addHandler(handler)
        root.setLevel(logging.INFO)
    from msfnet_caffe.runtime.allocator import cli_tuning

    # Keep freed activations for reuse (the caching CPU allocator), unless MSFNET_CAFFE_MALLOC says otherwise
    # (msfnet_caffe/runtime/allocator.py).
    try:
        logging.getLogger("msfnet_caffe.runtime.allocator").info(cli_tuning().describe())
        status = args.run(args, sys.stdout)  # a command may return its exit status (the demo's 128 + signal)
    except MsfnetCaffeError as error:
        return _report(error)
    except OSError as error:
        if error.filename is None and error.errno not in _ENVIRONMENT_ERRNOS:
            raise
        return _report(error)
    return status or 0
