#!/usr/bin/env python
"""Training throughput of one process using every core against several processes side by side, one core's share
each: what ``msfnet-caffe reproduce --processes N`` trades.

    python benchmarks/bench_side_by_side.py [--processes 2] [--iterations 6] [--height 128 --width 128]

Each configuration runs ``bench_train.py --update fused`` (MSFNet's training iteration, batch 2, fixed random
inputs) in fresh processes: first one process with ``OMP_NUM_THREADS`` = the CPUs, then ``--processes`` at once
with the CPUs split between them, then the single process again, so that a drift of the machine between the
configurations shows. Prints the machine line, each process's median seconds per iteration, each configuration's
iterations per second (summed over its processes) and the ratio side by side / single. Defaults: 128 × 128, the
crop of ``reproduce --scale cpu``.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from msfnet_caffe.cli.timing import describe_machine

BENCH_TRAIN = Path(__file__).resolve().with_name("bench_train.py")


def run_side_by_side(processes: int, threads: int, args, directory: Path) -> list[float]:
    """Starts ``processes`` bench_train.py runs at once with ``threads`` threads each; their median seconds per
    iteration."""
    environment = dict(os.environ, OMP_NUM_THREADS=str(threads))
    outputs = [directory / f"run{index}.json" for index in range(processes)]
    children = [subprocess.Popen([sys.executable, str(BENCH_TRAIN), "--update", "fused", "--iterations",
                                  str(args.iterations), "--height", str(args.height), "--width", str(args.width),
                                  "--json", str(output)], env=environment, stdout=subprocess.DEVNULL)
                for output in outputs]
    codes = [child.wait() for child in children]
    if any(codes):
        sys.exit(f"bench_train.py ended with exit codes {codes}")
    return [statistics.median(json.loads(output.read_text())["paths"]["fused"]["seconds"]) for output in outputs]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--processes", type=int, default=2)
    parser.add_argument("--iterations", type=int, default=6)
    parser.add_argument("--height", type=int, default=128)
    parser.add_argument("--width", type=int, default=128)
    args = parser.parse_args()
    cpus = len(os.sched_getaffinity(0))
    if not 1 < args.processes <= cpus:
        sys.exit(f"--processes must be 2 to the {cpus} CPUs this process may use, got {args.processes}")
    print(describe_machine().describe(), flush=True)
    print(f"MSFNet training, batch 2 x 3 x {args.height} x {args.width}, {args.iterations} iterations per process "
          f"after one warm-up; median seconds per iteration", flush=True)
    configurations = [(1, cpus), (args.processes, cpus // args.processes), (1, cpus)]
    rates = []
    with tempfile.TemporaryDirectory() as directory:
        for processes, threads in configurations:
            medians = run_side_by_side(processes, threads, args, Path(directory))
            rates.append(sum(1 / median for median in medians))
            print(f"  {processes} process{'es' if processes > 1 else ''} x {threads} thread"
                  f"{'s' if threads > 1 else ''}: {', '.join(f'{median:.3f}' for median in medians)} s per "
                  f"iteration; {rates[-1]:.3f} iterations per second in all", flush=True)
    single = statistics.fmean([rates[0], rates[2]])
    print(f"side by side / single (iterations per second; the single runs' mean): {rates[1] / single:.2f}x "
          f"(the single runs differ by {abs(rates[0] - rates[2]) / single:.0%})")


if __name__ == "__main__":
    main()
