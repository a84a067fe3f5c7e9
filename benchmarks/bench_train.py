#!/usr/bin/env python
"""Seconds per MSFNet training iteration on the CPU: the Solver (Adam, weight decay, batch 2) on
prototxt/msfnet_train.prototxt's layers with Input layers fed fixed random data, so data loading is not timed.

    python benchmarks/bench_train.py [--height 128 --width 256] [--iterations 5] [--update both|fused|reference]

Prints the machine (CPU model, instruction set, float32 matmul rate: msfnet_caffe.cli.timing.describe_machine), then
the min and median seconds per iteration after one warm-up iteration, and the process's peak resident set size
(VmHWM). Defaults: 128 x 256 (the demo's crop when issue 14 was filed); ``--height 384 --width 768`` is the
paper's setting. The allocator is set as ``msfnet-caffe train`` sets it
(:func:`msfnet_caffe.runtime.allocator.cli_tuning`: the caching CPU allocator; ``MSFNET_CAFFE_MALLOC=mallopt`` takes glibc's mallopt thresholds instead,
``MSFNET_CAFFE_MALLOC=default`` neither).

``--json PATH`` also writes every iteration's seconds there (``bench_side_by_side.py`` reads it).

``--update`` picks the solver's update path (Solver's ``fused_update``): ``fused`` (the C++ kernel, the
default of the Solver), ``reference`` (whole-tensor torch operations) or ``both`` (the default here): the
iterations alternate between the two on one Solver (they give the same bits), ``--iterations`` of each, and the
line per path (with the time of its apply_update calls, the update's share) is followed by the ratios of the
medians.
"""
from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import torch

from msfnet_caffe import models
from msfnet_caffe.runtime.allocator import cli_tuning
from msfnet_caffe.solver import Solver, read_solver_parameter
from msfnet_caffe.cli.timing import describe_machine

SOLVER = """net: "{net}"
type: "Adam"
base_lr: 0.0001
momentum: 0.9
momentum2: 0.999
lr_policy: "fixed"
weight_decay: 0.0004
max_iter: 1000000
display: 0
snapshot_prefix: "{prefix}"
solver_mode: CPU
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--height", type=int, default=128)
    parser.add_argument("--width", type=int, default=256)
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--iterations", type=int, default=5)
    parser.add_argument("--update", choices=["both", "fused", "reference"], default="both")
    parser.add_argument("--json", metavar="PATH", help="also write the figures to PATH")
    args = parser.parse_args()
    h, w, n = args.height, args.width, args.batch
    # The allocator as `msfnet-caffe train` sets it (MSFNET_CAFFE_MALLOC picks another), so that the figure is
    # the command's.
    print(f"allocator: {cli_tuning().describe()}", flush=True)
    print(describe_machine().describe(), flush=True)  # the figure below means little without it
    with tempfile.TemporaryDirectory() as directory:
        net = Path(directory) / "net.prototxt"
        net.write_text(models.render("msfnet_train.prototxt", data=None, batch=n, height=h, width=w))
        solver = Path(directory) / "solver.prototxt"
        solver.write_text(SOLVER.format(net=net, prefix=Path(directory) / "snap"))
        generator = torch.Generator().manual_seed(0)
        feeds = {"image_left": torch.rand(n, 3, h, w, generator=generator) * 255,
                 "image_right": torch.rand(n, 3, h, w, generator=generator) * 255,
                 "disp_gt": torch.rand(n, 1, h, w, generator=generator) * 40}
        model = Solver(read_solver_parameter(solver), train_feed=lambda iteration, index: feeds,
                       device=torch.device("cpu"))
        paths = {"both": [True, False], "fused": [True], "reference": [False]}[args.update]
        times: dict[bool, list[float]] = {fused: [] for fused in paths}
        update_times: dict[bool, list[float]] = {fused: [] for fused in paths}
        apply_update = model.apply_update

        def timed_apply_update() -> None:  # the update's share of the iteration, less noisy than the whole
            start = time.perf_counter()
            apply_update()
            update_times[model.fused_update].append(time.perf_counter() - start)

        model.apply_update = timed_apply_update
        for fused in paths:  # a warm-up iteration per path
            model.fused_update = fused
            model.step(1)
            update_times[fused].clear()
        for iteration in range(args.iterations):
            # Alternate which path goes first, so that neither always follows the other.
            for fused in paths if iteration % 2 == 0 else paths[::-1]:
                model.fused_update = fused
                start = time.perf_counter()
                model.step(1)
                times[fused].append(time.perf_counter() - start)
    with open("/proc/self/status") as status:
        peak = next(int(line.split()[1]) for line in status if line.startswith("VmHWM:"))
    print(f"MSFNet training, batch {n} x 3 x {h} x {w}, {torch.get_num_threads()} threads; "
          f"peak memory {peak / 2**20:.2f} GiB (of the whole run)")
    for fused in paths:
        print(f"  {'fused' if fused else 'reference'} update: {min(times[fused]):.2f} s per iteration (min), "
              f"{statistics.median(times[fused]):.2f} s (median) over {len(times[fused])}; of which the update "
              f"{min(update_times[fused]):.3f} s (min), {statistics.median(update_times[fused]):.3f} s (median)")
    if args.json:
        figures = {"threads": torch.get_num_threads(), "batch": n, "height": h, "width": w, "peak_gib": peak / 2**20,
                   "paths": {("fused" if fused else "reference"): {"seconds": times[fused],
                                                                    "update_seconds": update_times[fused]}
                             for fused in paths}}
        Path(args.json).write_text(json.dumps(figures, indent=1))
    if len(paths) == 2:
        print(f"  reference / fused (medians): iteration "
              f"{statistics.median(times[False]) / statistics.median(times[True]):.2f}x, update "
              f"{statistics.median(update_times[False]) / statistics.median(update_times[True]):.1f}x")


if __name__ == "__main__":
    main()
