#!/usr/bin/env python
"""MSFNet on the CPU: forward and forward + backward times, the share of the custom operators, the Net's own
overhead, the roofline floor, the speed levers of issue 14 each against the old path, and peak memory.

Runs, in one process and so under the same conditions (prototxt/msfnet_train.prototxt's layers at
--batch x 3 x --height x --width, default the paper's crop 1 x 3 x 384 x 768), after
the allocator the command line sets (msfnet_caffe.runtime.allocator.cache_large_blocks(); ``--malloc mallopt``:
keep_freed_memory() instead, ``--malloc default``: torch's and glibc's defaults):

1. ``Net`` forward (deploy: no losses, under ``torch.no_grad``) and forward + backward (training net: the
   forward, ``net.loss()``, ``backward()``).
2. The Net's overhead: the same layer modules called directly, by a straight-line Python function generated from
   the net (one line per layer, ``b_conv_1a, = L[5](b_image_left)``, the Net's in-place calls included), which is
   what a hand-written sequence of these modules would be. ``Net overhead`` = Net / direct - 1 (goal: under
   3 %), for the deploy forward and for the training forward + backward: the median of the per-round ratios of
   --overhead-rounds interleaved rounds (ABBA order: Net, direct, direct, Net, ...). On a noisy machine single
   passes vary by more than the goal, so the Net's own time is also measured inside each pass (noise cancels):
   the pass's wall time less the time inside its layer modules' calls (a timer around each), the backward
   (autograd's, on the graph the direct function builds too) and nothing else. That is the Net's bookkeeping
   and ``net.loss()``, plus the timers' own cost (so an upper bound), as a share of the whole pass; the median
   of --overhead-rounds passes per net.
3. One forward + backward under ``torch.profiler``: the self CPU time of the msfnet_caffe operators
   (correlation1d, correlation1d_backward, disparity_warp, disparity_warp_backward) as a share of the wall
   time of the pass (goal: under 5 %).
4. The floor: per layer, the roofline time max(FLOPs / matmul rate, bytes moved / copy bandwidth), both rates
   measured at the start of this run (msfnet_caffe.cli.timing.measure_matmul, measure_copy); FLOPs are the layer's
   own ``flops()`` (the ``net`` command's), bytes moved = float32 bottoms read + tops written + parameters read.
   Each layer type's forward time (one deploy pass, a timer around every layer) against its floor, and the
   whole deploy forward's time / the net's floor.
5. The levers, each measured against the path without it, interleaved in --lever-rounds ABBA rounds (the
   ratio: the median of the per-round old / new ratios): the ReLU (torch.where, the old layer, against
   leaky_relu), true in-place activations (Net(in_place=False) against True), torch.no_grad against
   torch.inference_mode (measured, not adopted), and all adopted ones together against the old path; for the
   deploy forward and the training forward + backward. The old ReLU is kept here (``old_relu_forward``),
   installed on the layer instances for the old runs.
6. Convolution layouts (the oneDNN channels-last lever, measured, not adopted): every distinct convolution and
   deconvolution of the deploy net, NCHW against channels-last with the conversions in and out, interleaved;
   the result's largest difference.
7. Concat: the deploy forward's time in Concat layers, the most that producers writing into one buffer could
   save (not implemented: torch's convolutions have no ``out=``).
8. The allocator lever and the whole change: the deploy forward in fresh subprocesses (mallopt is per process):
   glibc's defaults with the old path (before issue 14), the --malloc allocator (the caching one unless
   ``mallopt``) with the old path, and the same with the new path, alternating over --malloc-rounds; ratios of
   the medians.
9. ``--compile``: torch.compile of the deploy forward, once (compile time, then eager against compiled).
10. Peak memory of one forward + backward in a fresh subprocess: the peak resident set size (VmHWM) after
   the pass, and its excess over the one after building the net (parameters, no activations yet).

Each timing: one warm-up call, then the min and median of --repeats calls (time.perf_counter). Nothing is
asserted; targets print met / NOT met. The header gives the machine and the load average (the machine may be
shared: compare the ratios, measured interleaved, rather than absolute times).

    python benchmarks/bench_net.py [--repeats N] [--threads T] [--height H --width W] [--batch N] [--json PATH]
    python benchmarks/bench_net.py --quick      # 128 x 256, 2 repeats: a smoke run
"""
from __future__ import annotations

import argparse
import collections
import contextlib
import functools
import gc
import json
import os
import resource
import statistics
import subprocess
import sys
import time
import types

import torch
import torch.nn.functional as F

from msfnet_caffe import models
from msfnet_caffe.runtime.allocator import large_blocks_are_mapped, set_allocator
from msfnet_caffe.cli.command_line import layer_flops
from msfnet_caffe.layers.base import count
from msfnet_caffe.layers.base_conv import BaseConvolutionLayer
from msfnet_caffe.layers.relu import ReLULayer
from msfnet_caffe.net import Net
from msfnet_caffe.cli.timing import describe_machine, measure_copy, random_feeds

OPERATORS = ("msfnet_caffe::correlation1d", "msfnet_caffe::correlation1d_backward",
             "msfnet_caffe::disparity_warp", "msfnet_caffe::disparity_warp_backward")


# --- the old path (before issue 14), for the lever comparisons ------------------------------------------------

def old_relu_forward(layer, x):
    """The ReLU layer's forward before issue 14: torch.where(x > 0, x, slope * x), three passes and two
    allocations forward (mask, product, result), more backward."""
    return (torch.where(x > 0, x, x * layer.params.negative_slope),)


# The deploy forward's autograd mode in the library (inference.py's DisparityPredictor): torch.no_grad, since
# torch.inference_mode measured no faster (the "no_grad -> inference_mode" lever below).
LIBRARY_MODE = "no_grad"


class Path:
    """Which levers a run uses: the ReLU's form, in-place activations and the deploy forward's autograd mode.
    ``Path.new()`` is the library as it is; ``Path.old()`` as it was before issue 14."""

    def __init__(self, relu="leaky_relu", in_place=True, mode=LIBRARY_MODE):
        self.relu, self.in_place, self.mode = relu, in_place, mode

    @classmethod
    def new(cls):
        return cls()

    @classmethod
    def old(cls):
        return cls(relu="where", in_place=False, mode="no_grad")

    def but(self, **changes):
        return Path(**({"relu": self.relu, "in_place": self.in_place, "mode": self.mode} | changes))

    def describe(self) -> str:
        return f"ReLU {self.relu}, in place {'on' if self.in_place else 'off'}, {self.mode}"

    def install(self, net: Net) -> None:
        """Puts this path's forms on the net's layer instances (the old ReLU forward as an instance attribute,
        removed again for the new path)."""
        net.in_place = self.in_place
        for layer in net.layers:
            if isinstance(layer, ReLULayer):
                if self.relu == "where":
                    object.__setattr__(layer, "forward", types.MethodType(old_relu_forward, layer))
                elif "forward" in layer.__dict__:
                    object.__delattr__(layer, "forward")

    def grad_mode(self):
        return torch.inference_mode() if self.mode == "inference_mode" else torch.no_grad()


def direct_function(net: Net, autograd: bool):
    """A straight-line function calling the net's layer modules in order, as hand-written code would, with the
    same in-place calls as the Net makes in this autograd mode (``net.in_place`` at generation)."""
    def var(blob: str) -> str:
        return "b_" + "".join(ch if ch.isalnum() else "_" for ch in blob)

    lines = ["def run(L, feeds):"]
    for name in net.fed_blobs:
        lines.append(f"    {var(name)} = feeds[{name!r}]")
    for index, layer in enumerate(net.layers):
        spec = layer.spec
        if layer.feeds_tops:
            continue
        tops = ", ".join(var(t) for t in spec.tops)
        call = f"L[{index}]({', '.join(var(b) for b in spec.bottoms)})"
        modes = net._in_place_modes.get(index)  # the Net's own choice, mirrored
        in_place = net.in_place and modes is not None and modes[autograd]
        if in_place:
            lines.append(f"    L[{index}].overwrite_bottom = True")
        lines.append(f"    {tops + ', = ' if spec.tops else ''}{call}")
        if in_place:
            lines.append(f"    L[{index}].overwrite_bottom = False")
    weighted = [f"{weight!r} * {var(name)}.sum()" for name, weight in net.loss_weights.items()]
    lines.append(f"    return {' + '.join(weighted) if weighted else 'None'}")
    namespace: dict = {}
    exec(compile("\n".join(lines), "<direct msfnet>", "exec"), namespace)  # noqa: S102 - generated above
    layers = list(net.layers)
    return lambda feeds: namespace["run"](layers, feeds)


# The clock of every timing: wall time (time.perf_counter), or with --cpu-time this process's CPU time
# (time.process_time, user + system), which a machine shared with other jobs does not inflate while this process
# waits for a core; meaningful with --threads 1 (with more, idle threads' spinning counts too).
CLOCK = time.perf_counter


def timed(fn, repeats: int) -> list[float]:
    times = []
    for _ in range(repeats):
        gc.collect()
        start = CLOCK()
        fn()
        times.append(CLOCK() - start)
    return times


def rates_on_clock(repeats: int = 5) -> tuple[float, float]:
    """The float32 matmul rate (FLOP/s, 2048² product) and copy bandwidth (bytes/s, 256 MiB copy_, read + write)
    as timing.measure_matmul and measure_copy measure them, but on this benchmark's CLOCK, so that a floor read
    against CPU-time figures uses CPU-time rates."""
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    source = torch.randn(64 * 2 ** 20)
    target = torch.empty_like(source)
    a @ b
    target.copy_(source)
    matmul_s = min(timed(lambda: a @ b, repeats))
    copy_s = min(timed(lambda: target.copy_(source), repeats))
    return 2 * 2048 ** 3 / matmul_s, 2 * 4 * source.numel() / copy_s


def summary(times: list[float]) -> dict:
    return {"min_s": min(times), "median_s": statistics.median(times), "times_s": times}


def interleaved(old, new, rounds: int) -> dict:
    """``old`` and ``new`` in ABBA rounds (old, new, then new, old, ...), so a drifting machine load and the
    cost of going second hit both alike; the ratio is the median of the per-round old / new ratios."""
    old_times, new_times = [], []
    for round_index in range(rounds):
        order = ((old, old_times), (new, new_times))
        for fn, times in order if round_index % 2 == 0 else reversed(order):
            times += timed(fn, 1)
    ratios = [o / n for o, n in zip(old_times, new_times)]
    return {"old_s": old_times, "new_s": new_times, "round_ratios": ratios, "ratio": statistics.median(ratios)}


@contextlib.contextmanager
def layer_call_times(net: Net):
    """While open, every layer call's time (the run's CLOCK, a hook pair around the call) is added to the yielded
    Counter under its layer type."""
    totals: collections.Counter = collections.Counter()
    started: dict[int, float] = {}

    def before(module, inputs):
        started[id(module)] = CLOCK()

    def after(module, inputs, output):
        totals[module.spec.type] += CLOCK() - started[id(module)]

    handles = []
    for layer in net.layers:
        handles += [layer.register_forward_pre_hook(before), layer.register_forward_hook(after)]
    try:
        yield totals
    finally:
        for handle in handles:
            handle.remove()


def net_own_time(net: Net, feeds, grad_mode, training: bool, passes: int) -> dict:
    """The Net's own time inside a pass, which the machine's noise cannot hide as it does a Net / direct ratio of
    two passes: the pass's time less the time inside the layer modules' calls and (training) the backward.
    The timers around each layer call count as the Net's, so the figure is an upper bound."""
    own, totals = [], []
    for _ in range(passes):
        net.zero_grad(set_to_none=True)
        gc.collect()
        with layer_call_times(net) as inside:
            start = CLOCK()
            with grad_mode():
                net(**feeds)
                loss = net.loss() if training else None
            backward_start = CLOCK()
        if training:
            loss.backward()
        end = CLOCK()
        own.append(backward_start - start - sum(inside.values()))
        totals.append(end - start)
        net.blobs, net.blob_history = {}, {}
    shares = [o / t for o, t in zip(own, totals)]
    return {"own_s": own, "pass_s": totals, "shares": shares, "share": statistics.median(shares)}


def profile_pass(net: Net, feeds) -> dict:
    net.zero_grad(set_to_none=True)
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        start = time.perf_counter()
        net(**feeds)
        net.loss().backward()
        wall = time.perf_counter() - start
    operator_us = collections.Counter()
    for event in prof.key_averages():
        if event.key in OPERATORS:
            operator_us[event.key] += event.self_cpu_time_total
    return {"wall_s": wall, "operators_s": {k: v / 1e6 for k, v in operator_us.items()}}


def layer_type_times(net: Net, feeds, path: Path) -> dict[str, float]:
    """Forward time per layer type (one pass, each layer timed around its call)."""
    path.install(net)
    with layer_call_times(net) as totals, path.grad_mode():
        net(**feeds)
    return dict(totals.most_common())


def layer_floors(net: Net, matmul_flops_per_s: float, copy_bytes_per_s: float) -> list[dict]:
    """Per layer: FLOPs (its own ``flops()``), bytes moved (float32 bottoms read + tops written + parameters
    read) and the roofline floor max(FLOPs / matmul rate, bytes / copy bandwidth). Fed layers (Input) are 0."""
    shapes = net.blob_shapes
    floors = []
    for index, layer in enumerate(net.layers):
        spec = layer.spec
        if layer.feeds_tops:
            flops = moved = 0
        else:
            flops = layer_flops(net, index)
            moved = 4 * (sum(count(shapes[b]) for b in spec.bottoms) + sum(count(shapes[t]) for t in spec.tops)
                         + sum(p.numel() for p in layer.blobs))
        floor = max(flops / matmul_flops_per_s, moved / copy_bytes_per_s)
        floors.append({"name": net.layer_names[index], "type": spec.type, "flops": flops, "bytes": moved,
                       "floor_s": floor, "bound": "compute" if flops / matmul_flops_per_s >= moved /
                       copy_bytes_per_s else "memory"})
    return floors


def _channels_last_call(conv, x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """``conv`` on channels-last copies of ``x`` and ``weight``, the result converted back to NCHW."""
    last = torch.channels_last
    return conv(x.contiguous(memory_format=last), weight.contiguous(memory_format=last)).contiguous()


def convolution_layouts(net: Net, rounds: int) -> list[dict]:
    """Each distinct convolution / deconvolution of ``net`` (2-D ones), forward on random data: NCHW as the
    tensors come against channels-last (input and weight converted, the result converted back), interleaved."""
    cases: dict[tuple, BaseConvolutionLayer] = {}
    for layer in net.layers:
        if isinstance(layer, BaseConvolutionLayer) and layer.num_spatial == 2:
            shape = net.blob_shapes[layer.spec.bottoms[0]]
            key = (layer.spec.type, shape, tuple(layer.weight.shape), layer.stride, layer.pad, layer.dilation,
                   layer.group)
            cases.setdefault(key, layer)
    results = []
    generator = torch.Generator().manual_seed(0)
    for (kind, shape, weight_shape, stride, pad, dilation, group), layer in cases.items():
        x = torch.rand(shape, generator=generator)
        weight = layer.weight.detach()
        bias = layer.bias.detach() if layer.bias is not None else None
        if kind == "Deconvolution":
            conv = functools.partial(F.conv_transpose2d, bias=bias, stride=stride, padding=pad, groups=group,
                                     dilation=dilation)
        else:
            conv = functools.partial(F.conv2d, bias=bias, stride=stride, padding=pad, dilation=dilation,
                                     groups=group)
        nchw = functools.partial(conv, x, weight)
        channels_last = functools.partial(_channels_last_call, conv, x, weight)

        with torch.inference_mode():
            reference, other = nchw(), channels_last()
            difference = float((reference - other).abs().max() / reference.abs().max().clamp_min(1e-30))
            measured = interleaved(nchw, channels_last, rounds)
        results.append({"type": kind, "bottom": list(shape), "weight": list(weight_shape), "stride": list(stride),
                        "group": group, "nchw_s": statistics.median(measured["old_s"]),
                        "channels_last_s": statistics.median(measured["new_s"]), "speedup": measured["ratio"],
                        "relative_difference": difference})
    return results


def forward_child(args) -> None:
    """Run in a subprocess: the deploy forward's times (one warm-up, --repeats timed), with glibc's malloc
    defaults or with the --malloc allocator, on the old or new path (--path); prints JSON."""
    tuning = set_allocator(args.malloc)
    deploy = Net(models.render("msfnet_deploy.prototxt", batch=args.batch, height=args.height, width=args.width),
                 "TEST", seed=1)
    feeds = random_feeds(deploy)
    path = Path.old() if args.path == "old" else Path.new()
    path.install(deploy)

    def forward():
        with path.grad_mode():
            deploy(**feeds)

    forward()
    times = timed(forward, args.repeats)
    print(json.dumps({"malloc": args.malloc, "path": args.path, "times_s": times, "mapped": large_blocks_are_mapped(),
                      "tuning": tuning.describe() if tuning else "glibc defaults"}))


def child_command(args, *extra: str) -> list[str]:
    return ([sys.executable, __file__, *extra, "--batch", str(args.batch), "--height", str(args.height), "--width",
             str(args.width), "--repeats", str(args.repeats)] +
            (["--threads", str(args.threads)] if args.threads else []) + (["--cpu-time"] if args.cpu_time else []))


def child_env() -> dict:
    """The environment without glibc's malloc settings, so the default child has glibc's defaults."""
    return {k: v for k, v in os.environ.items()
            if k not in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "GLIBC_TUNABLES")}


def peak_rss_kib() -> int:
    """This process's peak resident set size (VmHWM). Not ru_maxrss: Linux carries that over exec from the
    parent, which has run the timings."""
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # not Linux: the best there is


def peak_memory_child(args) -> None:
    """Run in a subprocess: prints the peak RSS (KiB) after setup and after one forward + backward."""
    set_allocator(args.malloc)
    net = Net(models.render("msfnet_train.prototxt", data=None, batch=args.batch, height=args.height,
                             width=args.width),
              "TRAIN", seed=1)
    (Path.old() if args.path == "old" else Path.new()).install(net)
    feeds = random_feeds(net)
    base = peak_rss_kib()
    net(**feeds)
    net.loss().backward()
    peak = peak_rss_kib()
    print(json.dumps({"setup_kib": base, "peak_kib": peak}))


def load_average() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def print_lever(label: str, measured: dict) -> None:
    old_ms, new_ms = statistics.median(measured["old_s"]) * 1e3, statistics.median(measured["new_s"]) * 1e3
    print(f"    {label:52s} {old_ms:9.1f} {new_ms:9.1f}"
          f"   {measured['ratio']:5.2f}x  ({', '.join(f'{r:.2f}' for r in measured['round_ratios'])})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=None, help="timed runs per measurement (default 5; 2 with "
                        "--quick)")
    parser.add_argument("--quick", action="store_true", help="a smoke run: 128 x 256 unless --height / --width "
                        "are given, 2 repeats, 1 allocator round, 2 rounds per lever, 4 overhead rounds")
    parser.add_argument("--lever-rounds", type=int, default=None, help="ABBA rounds per lever (default 6; 2 with "
                        "--quick)")
    parser.add_argument("--overhead-rounds", type=int, default=None, help="ABBA rounds of Net / direct (default 8; "
                        "4 with --quick)")
    parser.add_argument("--malloc-rounds", type=int, default=None,
                        help="allocator comparison: rounds of the three subprocesses (default 2; 1 with --quick; "
                             "0 skips it)")
    parser.add_argument("--no-layouts", action="store_true", help="skip the convolution layout table")
    parser.add_argument("--compile", action="store_true", help="also measure torch.compile of the deploy forward")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--cpu-time", action="store_true", help="time with this process's CPU time instead of the "
                        "wall clock (for a shared machine; use with --threads 1)")
    parser.add_argument("--no-training-levers", action="store_true", help="measure the levers on the deploy forward "
                        "only")
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--height", type=int, default=None, help="default 384 (128 with --quick)")
    parser.add_argument("--width", type=int, default=None, help="default 768 (256 with --quick)")
    parser.add_argument("--json", default=None, help="also write every figure to this file")
    parser.add_argument("--memory-child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--forward-child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--path", choices=["old", "new"], default="new", help=argparse.SUPPRESS)
    parser.add_argument("--malloc", choices=["cache", "mallopt", "default"], default="cache",
                        help="this process's allocator: cache (cache_large_blocks(), as the command line), mallopt "
                             "(keep_freed_memory()) or default (torch's and glibc's)")
    args = parser.parse_args()
    args.repeats = max(1, args.repeats if args.repeats is not None else (2 if args.quick else 5))
    args.height = args.height or (128 if args.quick else 384)
    args.width = args.width or (256 if args.quick else 768)
    malloc_rounds = args.malloc_rounds if args.malloc_rounds is not None else (1 if args.quick else 2)
    lever_rounds = max(1, args.lever_rounds or (2 if args.quick else 6))
    overhead_rounds = max(1, args.overhead_rounds or (4 if args.quick else 8))
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.cpu_time:
        global CLOCK
        CLOCK = time.process_time
    if args.memory_child:
        peak_memory_child(args)
        return
    if args.forward_child:
        forward_child(args)
        return

    tuning = set_allocator(args.malloc)
    sizes = {"batch": args.batch, "height": args.height, "width": args.width}
    machine = describe_machine()
    copy = measure_copy()
    print(f"torch {torch.__version__}; {machine.describe()}; copy bandwidth {copy.gbytes_per_s:.1f} GB/s "
          f"({copy.mbytes} MiB copy_, best of {len(copy.times_s)})")
    mapped = large_blocks_are_mapped()
    print("This process's malloc: " + (tuning.describe() if tuning else "glibc defaults") + "; large blocks " +
          {True: "mmapped", False: "from the heap", None: "unknown"}[mapped])
    print(f"MSFNet (prototxt/msfnet_*.prototxt) at {args.batch} x 3 x {args.height} x {args.width}, float32, CPU; "
          f"times are {'CPU seconds of this process (--cpu-time)' if args.cpu_time else 'wall-clock'}")
    train = Net(models.render("msfnet_train.prototxt", data=None, **sizes), "TRAIN", seed=1)
    deploy = Net(models.render("msfnet_deploy.prototxt", **sizes), "TEST", seed=1)
    feeds = random_feeds(train)
    deploy_feeds = {k: v for k, v in feeds.items() if k in deploy.fed_blobs}
    flops = sum(layer_flops(deploy, i) for i in range(len(deploy.layers)))
    params = sum(p.numel() for p in {id(p): p for layer in train.layers for p in layer.blobs}.values())
    print(f"{len(train.layers)} layers (training net), {params / 1e6:.2f} M parameters, "
          f"{flops / 1e9:.1f} GFLOP per forward (deploy); in-place layers (deploy / training with autograd): "
          f"{sum(m[0] for m in deploy._in_place_modes.values())} / "
          f"{sum(m[1] for m in train._in_place_modes.values())}")
    results: dict = {"sizes": sizes, "threads": torch.get_num_threads(), "gflop_forward": flops / 1e9,
                     "machine": machine.as_dict(), "copy_gbytes_per_s": copy.gbytes_per_s,
                     "copy_times_s": list(copy.times_s), "parent_large_blocks_mapped": mapped,
                     "malloc": tuning.describe() if tuning else "glibc defaults"}
    new = Path.new()

    def deploy_forward(path: Path):
        def run():
            path.install(deploy)
            with path.grad_mode():
                deploy(**deploy_feeds)
            deploy.blobs, deploy.blob_history = {}, {}  # as train_step's
        return run

    def train_step(path: Path):
        def run():
            path.install(train)
            train.zero_grad(set_to_none=True)
            train(**feeds)
            train.loss().backward()
            # The Net keeps the last pass's blobs (for inspection, as Caffe's); release them (in the run's time),
            # so that the next run, of whichever kind, starts with the same memory held.
            train.blobs, train.blob_history = {}, {}
        return run

    # Forward timings first: the first passes after a training step run slower (the allocator's state after
    # the backward's frees), which would otherwise land in the forward figure.
    deploy_forward(new)()
    forward_times = timed(deploy_forward(new), args.repeats)
    train_step(new)()
    step_times = timed(train_step(new), args.repeats)
    results["net_forward"] = summary(forward_times)
    results["net_forward_backward"] = summary(step_times)
    fwd = min(forward_times)
    print(f"{'Net forward (deploy, ' + new.mode + ')':44s} min {fwd * 1e3:9.1f} ms  median "
          f"{statistics.median(forward_times) * 1e3:9.1f} ms  {flops / fwd / 1e9:6.1f} GFLOP/s")
    print(f"{'Net forward + backward (training net)':44s} min {min(step_times) * 1e3:9.1f} ms  median "
          f"{statistics.median(step_times) * 1e3:9.1f} ms")

    # The Net's overhead: the Net against the same layer calls without it, ABBA rounds, median of the ratios.
    new.install(deploy)
    new.install(train)
    direct_deploy = direct_function(deploy, autograd=False)
    direct_train = direct_function(train, autograd=True)

    def direct_forward():
        with new.grad_mode():
            direct_deploy(deploy_feeds)

    def direct_step():
        train.zero_grad(set_to_none=True)
        direct_train(feeds).backward()

    direct_forward()
    direct_step()
    overheads = {}
    for label, net_run, direct_run in (("deploy forward", deploy_forward(new), direct_forward),
                                       ("training forward + backward", train_step(new), direct_step)):
        measured = interleaved(net_run, direct_run, overhead_rounds)
        overheads[label] = measured
        overhead = measured["ratio"] - 1
        print(f"Net overhead, {label}: {overhead * 100:+.2f} % (median of {overhead_rounds} per-round Net / direct "
              f"ratios, ABBA rounds; per round: {', '.join(f'{(r - 1) * 100:+.1f}' for r in measured['round_ratios'])}"
              f" %; load {load_average()}); goal < 3 %: {'met' if overhead < 0.03 else 'NOT met'}")
    results["net_overhead"] = overheads
    own_times = {}
    for label, net, net_feeds, grad_mode, training in (
            ("deploy forward", deploy, deploy_feeds, new.grad_mode, False),
            ("training forward + backward", train, feeds, torch.enable_grad, True)):
        measured = net_own_time(net, net_feeds, grad_mode, training, overhead_rounds)
        own_times[label] = measured
        print(f"Net's own time inside the pass, {label}: {statistics.median(measured['own_s']) * 1e3:.2f} ms of "
              f"{statistics.median(measured['pass_s']) * 1e3:.1f} ms, {measured['share'] * 100:.3f} % (median of "
              f"{overhead_rounds} passes; bookkeeping, loss() and the timers); goal < 3 %: "
              f"{'met' if measured['share'] < 0.03 else 'NOT met'}")
    results["net_own_time"] = own_times

    profiled = profile_pass(train, feeds)
    share = sum(profiled["operators_s"].values()) / profiled["wall_s"]
    results["profile"] = profiled | {"operator_share": share}
    print(f"Profiled forward + backward: {profiled['wall_s'] * 1e3:.1f} ms wall (profiler on)")
    for name in OPERATORS:
        seconds = profiled["operators_s"].get(name, 0.0)
        print(f"    {name:44s} {seconds * 1e3:8.2f} ms  {seconds / profiled['wall_s'] * 100:5.2f} %")
    print(f"Correlation1D + warp share of forward + backward: {share * 100:.2f} %; goal < 5 %: "
          f"{'met' if share < 0.05 else 'NOT met'}")

    # The levers, one by one, each against the path without it (in the order they were added), then together.
    old = Path.old()
    steps = [("ReLU: torch.where -> leaky_relu", old, old.but(relu="leaky_relu")),
             ("in-place activations: off -> on", old.but(relu="leaky_relu"), old.but(relu="leaky_relu", in_place=True)),
             ("no_grad -> inference_mode (deploy only)", new.but(mode="no_grad"), new.but(mode="inference_mode")),
             ("all levers: old path -> new path", old, new)]
    levers: dict = {"deploy_forward": {}, "training_forward_backward": {}}
    print(f"New path: {new.describe()}; old path: {old.describe()}")
    print(f"Levers ({lever_rounds} ABBA rounds each, this process's malloc; median ms old, new; speedup = median of "
          f"the per-round old / new ratios, per round in brackets):")
    print(f"  deploy forward (load {load_average()})")
    for label, before, after in steps:
        measured = interleaved(deploy_forward(before), deploy_forward(after), lever_rounds)
        levers["deploy_forward"][label] = measured
        print_lever(label, measured)
    if not args.no_training_levers:
        print(f"  training forward + backward (load {load_average()})")
    for label, before, after in [] if args.no_training_levers else steps:
        if "inference_mode" in label:
            continue
        measured = interleaved(train_step(before), train_step(after), lever_rounds)
        levers["training_forward_backward"][label] = measured
        print_lever(label, measured)
    results["levers"] = levers
    # The new path's best deploy forward of the whole run (the first timings above and every lever run on it): the
    # first passes after building run slower while the heap grows to its working size.
    new_path_runs = [t for label, before, after in steps if vars(after) == vars(new)
                     for t in levers["deploy_forward"][label]["new_s"]]
    fwd = min([fwd] + new_path_runs)

    by_type = layer_type_times(deploy, deploy_feeds, new)
    results["forward_by_type_s"] = by_type
    matmul_rate, copy_rate = machine.matmul.gflops * 1e9, copy.gbytes_per_s * 1e9
    if args.cpu_time:
        matmul_rate, copy_rate = rates_on_clock()
        print(f"On CPU time: float32 matmul {matmul_rate / 1e9:.0f} GFLOP/s, copy bandwidth {copy_rate / 1e9:.1f} GB/s "
              f"(the floor's rates below)")
    floors = layer_floors(deploy, matmul_rate, copy_rate)
    floor_by_type: collections.Counter = collections.Counter()
    bound_by_type: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    for layer in floors:
        floor_by_type[layer["type"]] += layer["floor_s"]
        bound_by_type[layer["type"]][layer["bound"]] += 1
    net_floor = sum(floor_by_type.values())
    results["floor"] = {"net_s": net_floor, "by_type_s": dict(floor_by_type), "layers": floors,
                        "forward_over_floor": fwd / net_floor if net_floor else None}
    print(f"Floor (roofline per layer: max(FLOPs / {matmul_rate / 1e9:.0f} GFLOP/s, bytes / "
          f"{copy_rate / 1e9:.1f} GB/s), float32 bottoms + tops + parameters), deploy forward (new path), one "
          f"timed pass:")
    print(f"    {'layer type':20s} {'layers':>6s} {'bound (c/m)':>11s} {'measured ms':>12s} {'floor ms':>10s} "
          f"{'x floor':>8s}")
    for name in sorted(floor_by_type, key=lambda t: -by_type.get(t, 0.0)):
        measured, floor = by_type.get(name, 0.0), floor_by_type[name]
        if not measured and not floor:
            continue
        bounds = bound_by_type[name]
        print(f"    {name:20s} {sum(bounds.values()):6d} {bounds['compute']:5d}/{bounds['memory']:<5d} "
              f"{measured * 1e3:12.1f} {floor * 1e3:10.2f} {measured / floor if floor else float('nan'):8.1f}")
    layers_sum = sum(by_type.values())
    results["floor"]["timed_pass_layers_s"] = layers_sum
    print(f"Whole deploy forward (new path, best of the run): {fwd * 1e3:.1f} ms against a floor of "
          f"{net_floor * 1e3:.1f} ms: "
          f"{fwd / net_floor:.1f}x the floor (the timed pass's layers: {layers_sum * 1e3:.1f} ms, "
          f"{layers_sum / net_floor:.1f}x); goal <= 2x: {'met' if fwd / net_floor <= 2 else 'NOT met'}")
    concat = by_type.get("Concat", 0.0)
    results["concat_bound"] = {"concat_s": concat, "share": concat / layers_sum if layers_sum else None}
    print(f"Concat without copies, at most: the Concat layers' {concat * 1e3:.1f} ms, "
          f"{concat / layers_sum * 100:.1f} % "
          f"of the pass (their producers, convolutions and in-place ReLUs, would write into the joined buffer; "
          f"torch's convolutions have no out=; not implemented)")

    if not args.no_layouts:
        layouts = convolution_layouts(deploy, lever_rounds)
        results["convolution_layouts"] = layouts
        print(f"Convolution layouts: NCHW against channels-last (conversions in and out included), forward, "
              f"{lever_rounds} ABBA rounds each, median ms (load {load_average()}):")
        print(f"    {'type':14s} {'bottom':>18s} {'weight':>18s} {'s':>2s} {'g':>3s} {'NCHW':>8s} {'chan-last':>9s} "
              f"{'speedup':>8s} {'rel diff':>9s}")
        for case in sorted(layouts, key=lambda c: -c["nchw_s"]):
            print(f"    {case['type']:14s} {'x'.join(map(str, case['bottom'])):>18s} "
                  f"{'x'.join(map(str, case['weight'])):>18s} {case['stride'][0]:2d} {case['group']:3d} "
                  f"{case['nchw_s'] * 1e3:8.2f} {case['channels_last_s'] * 1e3:9.2f} {case['speedup']:7.2f}x "
                  f"{case['relative_difference']:9.1e}")
        for kind in ("Convolution", "Deconvolution"):
            chosen = [c for c in layouts if c["type"] == kind]
            total_nchw = sum(c["nchw_s"] for c in chosen)
            total_cl = sum(c["channels_last_s"] for c in chosen)
            wins = sum(c["speedup"] > 1 for c in chosen)
            print(f"    {kind}: distinct shapes {len(chosen)}, channels-last faster on {wins}; sum NCHW "
                  f"{total_nchw * 1e3:.1f} ms, channels-last {total_cl * 1e3:.1f} ms "
                  f"({total_nchw / total_cl if total_cl else float('nan'):.2f}x)")

    if args.compile:
        run_compile_lever(deploy, deploy_feeds, new, lever_rounds, results)

    if malloc_rounds > 0:
        tuned = args.malloc if args.malloc != "default" else "cache"
        configurations = (("default", "old"), (tuned, "old"), (tuned, "new"))
        runs: dict[tuple[str, str], list[float]] = {c: [] for c in configurations}
        for _ in range(malloc_rounds):
            for malloc, path in configurations:
                done = subprocess.run(child_command(args, "--forward-child", "--malloc", malloc, "--path", path),
                                      capture_output=True, text=True, check=True, env=child_env())
                runs[(malloc, path)] += json.loads(done.stdout.strip().splitlines()[-1])["times_s"]
        medians = {c: statistics.median(t) for c, t in runs.items()}
        results["subprocesses"] = {f"{m}/{p}": t for (m, p), t in runs.items()}
        print(f"Deploy forward in fresh subprocesses ({malloc_rounds} rounds of the three, {args.repeats} forwards "
              f"each; load {load_average()}):")
        for (malloc, path), times in runs.items():
            print(f"    malloc {malloc:7s} path {path}: min {min(times) * 1e3:9.1f} ms, median "
                  f"{medians[(malloc, path)] * 1e3:9.1f} ms")
        allocator = medians[("default", "old")] / medians[(tuned, "old")]
        layer_levers = medians[(tuned, "old")] / medians[(tuned, "new")]
        overall = medians[("default", "old")] / medians[(tuned, "new")]
        best_new = min(runs[(tuned, "new")])
        results["subprocess_ratios"] = {"allocator": allocator, "layer_levers": layer_levers, "overall": overall,
                                        "new_over_floor": best_new / net_floor}
        print(f"Allocator lever ({tuned}, old path): {allocator:.2f}x; the layer levers ({tuned}): "
              f"{layer_levers:.2f}x; "
              f"the whole change, before issue 14 -> now: {overall:.2f}x (median / median); goal >= 2.3x: "
              f"{'met' if overall >= 2.3 else 'NOT met'}; now {best_new * 1e3:.1f} ms (min) = "
              f"{best_new / net_floor:.2f}x the floor")

    memory = {}
    for path in ("old", "new"):
        child = subprocess.run(child_command(args, "--memory-child", "--path", path, "--malloc", args.malloc),
                               capture_output=True, text=True, check=True, env=child_env())
        memory[path] = json.loads(child.stdout.strip().splitlines()[-1])
    results["memory_kib"] = memory
    print(f"Peak memory of forward + backward (fresh process, allocator {args.malloc}, VmHWM): " + "; ".join(
        f"{path} path {m['peak_kib'] / 2**20:.2f} GiB total, {(m['peak_kib'] - m['setup_kib']) / 2**20:.2f} GiB "
        f"above the built net ({m['setup_kib'] / 2**20:.2f} GiB)" for path, m in memory.items()))
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(results, handle, indent=1)


def run_compile_lever(deploy: Net, feeds, path: Path, rounds: int, results: dict) -> None:
    """torch.compile (inductor) of the deploy forward: the first call's time (the compilation), then eager
    against compiled, interleaved; a failure is reported, not raised."""
    path.install(deploy)
    compiled = torch.compile(deploy)

    def eager():
        with path.grad_mode():
            deploy(**feeds)

    def compiled_forward():
        with path.grad_mode():
            compiled(**feeds)

    start = time.perf_counter()
    try:
        compiled_forward()
    except Exception as error:  # noqa: BLE001 - a report line, the benchmark goes on
        results["compile"] = {"error": f"{type(error).__name__}: {error}"[:500]}
        print(f"torch.compile: failed after {time.perf_counter() - start:.1f} s: {results['compile']['error']}")
        return
    compile_s = time.perf_counter() - start
    measured = interleaved(eager, compiled_forward, rounds)
    results["compile"] = {"first_call_s": compile_s} | measured
    print(f"torch.compile (inductor) of the deploy forward: first call {compile_s:.1f} s; eager / compiled "
          f"{measured['ratio']:.2f}x (median ms {statistics.median(measured['old_s']) * 1e3:.1f} / "
          f"{statistics.median(measured['new_s']) * 1e3:.1f}; per round "
          f"{', '.join(f'{r:.2f}' for r in measured['round_ratios'])})")


if __name__ == "__main__":
    main()
