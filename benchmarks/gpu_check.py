#!/usr/bin/env python
"""The prepared GPU check (issue 14 item 4): one short run on a lent CUDA machine, everything it measures printed
with the device's name.

    python benchmarks/gpu_check.py [--device cuda] [--quick]     (benchmarks/gpu_check.sh runs it, with a timeout)

1. **Operators on the device against the CPU kernels**: Correlation1D (MSFNet's two: D = 40 at 1/4 resolution,
   D = 20 at 1/2, at the paper's 384 x 768) and the disparity warp, values and gradients (the largest absolute
   difference, and the largest relative to the CPU's largest magnitude).
2. **One MSFNet training iteration at the paper's setting** (the Solver, Adam, batch 2, 384 x 768, fixed inputs as
   ``bench_train``): seconds per iteration (median after warm-up), peak device memory, and the projected wall time
   of the 350k-iteration Scene Flow schedule.
3. **Deploy inference**: seconds per 384 x 768 pair and per KITTI frame (375 x 1242, padded to 384 x 1280 as
   ``infer`` pads it).
4. **Where the time goes**: the share of the iteration spent in the project's operators (torch.profiler, device
   time), so that "the CUDA operators are the bottleneck" can be said with a number.

``--device cpu --quick`` runs the same steps at 128 x 256 on the CPU, to check the script itself anywhere.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

from msfnet_caffe import models
from msfnet_caffe.inference import DisparityPredictor
from msfnet_caffe.net_io import save
from msfnet_caffe.ops import correlation1d, disparity_warp
from msfnet_caffe.solver import Solver, read_solver_parameter
from msfnet_caffe.cli.timing import describe_machine

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_train import SOLVER  # noqa: E402 - the same solver as the training benchmark

PAPER_ITERATIONS = 350_000


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(function, device: torch.device, repeats: int) -> list[float]:
    times = []
    for _ in range(repeats):
        synchronize(device)
        start = time.perf_counter()
        function()
        synchronize(device)
        times.append(time.perf_counter() - start)
    return times


def compare(name: str, cpu: torch.Tensor, other: torch.Tensor) -> float:
    difference = (cpu - other.cpu()).abs().max().item() if cpu.numel() else 0.0
    scale = cpu.abs().max().item() if cpu.numel() else 0.0
    relative = difference / scale if scale else difference
    print(f"  {name:40s} max |cpu - device| {difference:.3e} (relative to max |cpu| {relative:.3e})")
    return relative


def check_operators(device: torch.device, height: int, width: int) -> float:
    """Both operators at MSFNet's shapes, forward and backward, device against CPU: the worst relative error."""
    print("1. operators, device against the CPU kernels", flush=True)
    generator = torch.Generator().manual_seed(0)
    worst = 0.0
    for channels, scale, displacement in ((128, 4, 40), (64, 2, 20)):  # MSFNet's two cost volumes
        h, w = height // scale, width // scale
        f1 = torch.randn(1, channels, h, w, generator=generator)
        f2 = torch.randn(1, channels, h, w, generator=generator)
        results = []
        for where in (torch.device("cpu"), device):
            a = f1.to(where).requires_grad_()
            b = f2.to(where).requires_grad_()
            out = correlation1d(a, b, max_displacement=displacement, pad=displacement)
            grad = torch.randn(out.shape, generator=torch.Generator().manual_seed(1)).to(where)
            out.backward(grad)
            results.append((out.detach(), a.grad, b.grad))
        label = f"correlation1d D={displacement} {channels}x{h}x{w}"
        for part, cpu, other in zip(("", " d/df1", " d/df2"), results[0], results[1]):
            worst = max(worst, compare(label + part, cpu, other))
    feature = torch.randn(2, 32, height // 2, width // 2, generator=generator)
    disparity = torch.rand(2, 1, height // 2, width // 2, generator=generator) * (width // 4) - 4
    results = []
    for where in (torch.device("cpu"), device):
        f = feature.to(where).requires_grad_()
        d = disparity.to(where).requires_grad_()
        out, valid = disparity_warp(f, d)
        out.backward(torch.randn(out.shape, generator=torch.Generator().manual_seed(2)).to(where))
        results.append((out.detach(), valid, f.grad, d.grad))
    label = f"disparity_warp 32x{height // 2}x{width // 2}"
    for part, cpu, other in zip(("", " valid", " d/dfeature", " d/ddisparity"), results[0], results[1]):
        worst = max(worst, compare(label + part, cpu, other))
    return worst


def training_iteration(device: torch.device, batch: int, height: int, width: int, repeats: int,
                       directory: Path) -> Solver:
    print(f"2. MSFNet training iteration, batch {batch} x 3 x {height} x {width}", flush=True)
    net = directory / "train.prototxt"
    net.write_text(models.render("msfnet_train.prototxt", data=None, batch=batch, height=height, width=width))
    solver_file = directory / "solver.prototxt"
    mode = "GPU" if device.type == "cuda" else "CPU"
    solver_file.write_text(SOLVER.format(net=net, prefix=directory / "snap").replace("solver_mode: CPU",
                                                                                     f"solver_mode: {mode}"))
    generator = torch.Generator().manual_seed(0)
    feeds = {"image_left": (torch.rand(batch, 3, height, width, generator=generator) * 255).to(device),
             "image_right": (torch.rand(batch, 3, height, width, generator=generator) * 255).to(device),
             "disp_gt": (torch.rand(batch, 1, height, width, generator=generator) * 40).to(device)}
    solver = Solver(read_solver_parameter(solver_file), train_feed=lambda iteration, index: feeds, device=device)
    solver.step(1)  # warm-up: allocations, kernel selection
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    times = timed(lambda: solver.step(1), device, repeats)
    median = statistics.median(times)
    peak = (f"peak device memory {torch.cuda.max_memory_allocated(device) / 2**30:.2f} GiB"
            if device.type == "cuda" else "peak device memory: n/a on the CPU")
    days = median * PAPER_ITERATIONS / 86400
    print(f"  {median:.3f} s per iteration (median of {len(times)}, min {min(times):.3f}); {peak}; "
          f"{PAPER_ITERATIONS} iterations project to {days:.1f} days ({days * 24:.0f} h)", flush=True)
    return solver


def operator_share(solver: Solver, device: torch.device) -> None:
    print("4. where a training iteration's time goes", flush=True)
    from torch.profiler import ProfilerActivity, profile

    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    with profile(activities=activities) as profiler:
        solver.step(1)
        synchronize(device)
    events = profiler.key_averages()
    attribute = "self_device_time_total" if device.type == "cuda" else "self_cpu_time_total"
    total = sum(getattr(event, attribute, 0) for event in events)
    ours = {event.key: getattr(event, attribute, 0) for event in events if event.key.startswith("msfnet_caffe::")}
    share = sum(ours.values()) / total if total else 0.0
    print(f"  the project's operators: {100 * share:.1f} % of the {'device' if device.type == 'cuda' else 'CPU'} "
          f"time ({total / 1e3:.0f} ms in all)")
    for key, value in sorted(ours.items(), key=lambda item: -item[1]):
        print(f"    {key:45s} {value / 1e3:9.1f} ms")
    print("  the five largest:")
    for event in sorted(events, key=lambda e: -getattr(e, attribute, 0))[:5]:
        print(f"    {event.key:45s} {getattr(event, attribute, 0) / 1e3:9.1f} ms")


def deploy(device: torch.device, solver: Solver, sizes: list[tuple[str, int, int]], repeats: int,
           directory: Path) -> None:
    print("3. deploy inference (msfnet_deploy.prototxt, the trained net's weights)", flush=True)
    weights = directory / "weights.caffemodel"
    save(solver.net, weights)
    predictor = DisparityPredictor(Path(__file__).resolve().parents[1] / "prototxt" / "msfnet_deploy.prototxt",
                                   weights, device=device)
    generator = torch.Generator().manual_seed(0)
    for label, height, width in sizes:
        left = (torch.rand(height, width, 3, generator=generator) * 255).numpy()
        right = (torch.rand(height, width, 3, generator=generator) * 255).numpy()
        predictor.predict(left, right)  # warm-up: the net for this padded size is built
        times = timed(lambda: predictor.predict(left, right), device, repeats)
        print(f"  {label} ({height} x {width}): {statistics.median(times):.3f} s per pair (median of {len(times)}, "
              f"min {min(times):.3f})", flush=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cuda", help="cuda, cuda:N or cpu (default cuda)")
    parser.add_argument("--quick", action="store_true", help="128 x 256 and 2 repeats: a check of the script")
    args = parser.parse_args()
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        print("gpu_check: no CUDA device is visible to torch (torch.cuda.is_available() is False)", file=sys.stderr)
        return 2
    height, width, repeats = (128, 256, 2) if args.quick else (384, 768, 5)
    print(describe_machine(matmul_repeats=3).describe())
    print(f"device: {torch.cuda.get_device_name(device) if device.type == 'cuda' else 'the CPU'}; torch "
          f"{torch.__version__}, CUDA {torch.version.cuda}", flush=True)
    worst = check_operators(device, height, width)
    print(f"  worst relative difference {worst:.3e}", flush=True)
    with tempfile.TemporaryDirectory() as folder:
        directory = Path(folder)
        solver = training_iteration(device, 2, height, width, repeats, directory)
        kitti = (128, 320) if args.quick else (375, 1242)
        deploy(device, solver, [("Scene Flow crop", height, width), ("KITTI frame", *kitti)], repeats, directory)
        operator_share(solver, device)
    return 0


if __name__ == "__main__":
    sys.exit(main())
