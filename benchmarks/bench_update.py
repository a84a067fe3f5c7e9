#!/usr/bin/env python
"""Seconds per solver update (Solver.apply_update) over MSFNet's parameters: the fused C++ kernel against the
reference path (whole-tensor torch operations), interleaved in one run, with the memory floor of the fused pass.

    python benchmarks/bench_update.py [--rule Adam] [--rounds 7] [--weight-decay 0.0004] [--iter-size 1]

Builds the Solver of benchmarks/bench_train.py (prototxt/msfnet_train.prototxt at 128 x 256: MSFNet's 140
learnable blobs, 51.4 M parameters; the rule's settings as in the demo's solver) without running the net: each
round gives every parameter the same fixed random gradient (a copy, not timed), then times one apply_update
with the fused path and one with the reference path, alternating which goes first. Both paths give the same
bits, so they can take turns on one Solver. After each fused update it also times the Solver's check that every
parameter is finite (``stop_on_nonfinite``, run once per training iteration), reported against the fused update;
and at the end one snapshot (the three files written as one group, with their SHA-256 digests) against the
digests alone over the same bytes.

Prints the machine line (msfnet_caffe.cli.timing.describe_machine), the load average before and after, the min and
median seconds of each path and the ratio of the medians; the bytes the fused pass must move (weight, gradient
and history blobs, each read and written once) and the floor they give at the copy bandwidth measured in the
same run. Never asserts, always exits 0.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import os
import statistics
import tempfile
import time
from pathlib import Path

import torch

from msfnet_caffe import models
from msfnet_caffe.solver import UPDATE_RULES, Solver, read_solver_parameter
from msfnet_caffe.cli.timing import describe_machine, measure_copy

RULE_SETTINGS = {
    "SGD": "momentum: 0.9",
    "Nesterov": "momentum: 0.9",
    "AdaGrad": "delta: 1e-8",
    "RMSProp": "rms_decay: 0.98 delta: 1e-8",
    "AdaDelta": "momentum: 0.95 delta: 1e-6",
    "Adam": "momentum: 0.9 momentum2: 0.999",
}

SOLVER = """net: "{net}"
type: "{rule}"
{settings}
base_lr: 0.0001
lr_policy: "fixed"
weight_decay: {weight_decay}
iter_size: {iter_size}
max_iter: 1000000
display: 0
snapshot_prefix: "{prefix}"
solver_mode: CPU
"""


def load_average() -> str:
    try:
        return "load average " + " ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:
        return "load average unknown"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rule", choices=sorted(UPDATE_RULES), default="Adam")
    parser.add_argument("--rounds", type=int, default=7, help="timed updates per path (after one warm-up each)")
    parser.add_argument("--weight-decay", type=float, default=0.0004)
    parser.add_argument("--iter-size", type=int, default=1)
    args = parser.parse_args()
    print(describe_machine().describe(), flush=True)
    print(f"before: {load_average()}", flush=True)
    with tempfile.TemporaryDirectory() as directory:
        net = Path(directory) / "net.prototxt"
        net.write_text(models.render("msfnet_train.prototxt", data=None, batch=1, height=128, width=256))
        solver_file = Path(directory) / "solver.prototxt"
        solver_file.write_text(SOLVER.format(net=net, rule=args.rule, settings=RULE_SETTINGS[args.rule],
                                             weight_decay=args.weight_decay, iter_size=args.iter_size,
                                             prefix=Path(directory) / "snap"))
        solver = Solver(read_solver_parameter(solver_file), train_feed=lambda iteration, index: {},
                        device=torch.device("cpu"))
    generator = torch.Generator().manual_seed(0)
    gradients = [torch.randn(info.parameter.shape, generator=generator) * 1e-3 for info in solver.learnable]
    elements = sum(info.parameter.numel() for info in solver.learnable)
    fused_everywhere = all(solver.uses_fused_update(i, g) for i, g in enumerate(gradients))

    def update(fused: bool) -> float:
        for info, gradient in zip(solver.learnable, gradients):
            info.parameter.grad = gradient.clone()
        solver.fused_update = fused
        start = time.perf_counter()
        solver.apply_update()
        seconds = time.perf_counter() - start
        solver.iter += 1
        return seconds

    def finite_check() -> float:
        start = time.perf_counter()
        solver._check_finite_parameters()
        return time.perf_counter() - start

    update(True)
    update(False)
    finite_check()
    times: dict[bool, list[float]] = {True: [], False: []}
    checks: list[float] = []
    for round_index in range(args.rounds):
        order = (True, False) if round_index % 2 == 0 else (False, True)
        for fused in order:
            times[fused].append(update(fused))
        checks.append(finite_check())
    with tempfile.TemporaryDirectory() as directory:
        solver.spec = dataclasses.replace(solver.spec, snapshot_prefix=f"{directory}/snap")
        start = time.perf_counter()
        files = solver.snapshot()
        snapshot_s = time.perf_counter() - start
        contents = [Path(name).read_bytes() for name in (files.caffemodel, files.solverstate, files.resume_state)]
        start = time.perf_counter()
        for data in contents:
            hashlib.sha256(data).hexdigest()
        digest_s = time.perf_counter() - start
        snapshot_bytes = sum(len(data) for data in contents)
    copy = measure_copy()
    print(f"after: {load_average()}")
    # Weight, gradient and histories: each read once and written once by the fused pass.
    arrays = 2 + solver.rule.histories
    floor_s = 2 * 4 * arrays * elements / (copy.gbytes_per_s * 1e9)
    print(f"{args.rule} update of {len(solver.learnable)} blobs, {elements / 1e6:.1f} M parameters, "
          f"weight_decay {args.weight_decay:g}, iter_size {args.iter_size}, {torch.get_num_threads()} threads; "
          f"fused path on every blob: {fused_everywhere}")
    for fused, label in ((False, "reference"), (True, "fused")):
        print(f"  {label:9s}: {min(times[fused]):.3f} s (min), {statistics.median(times[fused]):.3f} s (median) "
              f"over {len(times[fused])}")
    ratio = statistics.median(times[False]) / statistics.median(times[True])
    print(f"  reference / fused (medians): {ratio:.1f}x")
    check_ratio = statistics.median(checks) / statistics.median(times[True])
    print(f"  finite-parameter check: {min(checks):.4f} s (min), {statistics.median(checks):.4f} s (median): "
          f"{check_ratio:.2f}x the fused update (medians)")
    print(f"  snapshot ({snapshot_bytes / 1e6:.0f} MB in 3 files, one group with digests): {snapshot_s:.2f} s; "
          f"the SHA-256 digests alone over the same bytes {digest_s:.2f} s ({digest_s / snapshot_s:.0%})")
    print(f"  fused pass moves {arrays} arrays x 2 x 4 B = {8 * arrays} B per parameter "
          f"({8 * arrays * elements / 1e9:.2f} GB); at the copy bandwidth ({copy.gbytes_per_s:.1f} GB/s, measured "
          f"now) that is {floor_s:.3f} s: fused min = {min(times[True]) / floor_s:.2f}x floor")


if __name__ == "__main__":
    main()
