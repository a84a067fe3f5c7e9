#!/usr/bin/env python
"""Seconds per MSFNet deploy forward (prototxt/msfnet_deploy.prototxt, batch 1, random weights and inputs) in
whichever checkout of this project is first on ``PYTHONPATH``, for ``compare_checkouts.py``:

    python benchmarks/compare_checkouts.py /tmp/old . --pattern 's per iteration \\(min\\), (\\S+) s \\(median\\)' \\
        -- benchmarks/bench_deploy.py [--threads 1 --cpu-time]

It uses only what every checkout since the Net has (``models.render``, ``Net``), so it runs in trees older than
itself. ``--malloc`` (default ``cache``, the command line's caching CPU allocator) is set through
``msfnet_caffe.runtime.allocator.set_allocator`` where the tree has it; trees without it (before commit a8cafcf, e.g.
acef9f7, the tree before issue 14's speed work) run with glibc's defaults, as their benchmarks did. Prints the
machine, then the min and median of ``--repeats`` forwards after one warm-up, under ``torch.no_grad`` (wall
clock, or this process's CPU time with ``--cpu-time``, for a shared machine with ``--threads 1``).
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--height", type=int, default=384)
    parser.add_argument("--width", type=int, default=768)
    parser.add_argument("--repeats", type=int, default=4)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--cpu-time", action="store_true")
    parser.add_argument("--malloc", choices=["cache", "mallopt", "default"], default="cache")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        from msfnet_caffe.runtime.allocator import set_allocator
    except ImportError:  # an older tree: glibc's defaults, as its benchmarks ran
        allocator = "glibc defaults (this tree has no set_allocator)"
    else:
        tuning = set_allocator(args.malloc)
        allocator = tuning.describe() if tuning else "glibc defaults"
    from msfnet_caffe import models
    from msfnet_caffe.net import Net

    try:
        from msfnet_caffe.cli.timing import describe_machine
        print(describe_machine().describe(), flush=True)
    except ImportError:
        pass
    net = Net(models.render("msfnet_deploy.prototxt", batch=1, height=args.height, width=args.width), "TEST", seed=1)
    generator = torch.Generator().manual_seed(0)
    feeds = {name: torch.rand(shape, generator=generator) * 255 for name, shape in net.fed_blobs.items()}
    clock = time.process_time if args.cpu_time else time.perf_counter
    times = []
    with torch.no_grad():
        net(**feeds)
        for _ in range(max(1, args.repeats)):
            start = clock()
            net(**feeds)
            times.append(clock() - start)
    print(f"allocator: {allocator}; {torch.get_num_threads()} threads; "
          f"{'CPU time' if args.cpu_time else 'wall clock'}")
    print(f"MSFNet deploy forward, 1 x 3 x {args.height} x {args.width}: {min(times):.3f} s per iteration (min), "
          f"{statistics.median(times):.3f} s (median) over {len(times)}")


if __name__ == "__main__":
    main()
