#!/usr/bin/env python
"""The same benchmark in two checkouts of this project (each with its extension built in place), run in turns so
that both see the same machine: the ratio of their medians is the speed-up of one tree over the other.

    git worktree add /tmp/old <commit> && (cd /tmp/old && python setup.py build_ext --inplace)
    python benchmarks/compare_checkouts.py /tmp/old . [--rounds 3] [--new-args "--update fused"] \
        -- benchmarks/bench_train.py --iterations 2

Each round runs the command once in each tree (alternating which goes first) with that tree first on
``PYTHONPATH`` and the tree as the current directory, and reads every ``<number> s per iteration`` figure (or,
with ``--pattern``, the first group of another regular expression) from its output: the first one found per run
is the run's figure. ``--new-args`` adds arguments (split as a shell would) to NEW's runs only: options that the
old tree's benchmark does not have, such as ``bench_train.py --update fused``, the command's own update path (the
old tree has no other). Prints the machine header once, each run's figure, the medians and old / new.
"""
from __future__ import annotations

import argparse
import os
import re
import shlex
import statistics
import subprocess
import sys
from pathlib import Path

from msfnet_caffe.cli.timing import describe_machine

DEFAULT_PATTERN = r"(\d+(?:\.\d+)?) s per iteration"


def run(tree: Path, command: list[str], pattern: re.Pattern) -> tuple[float, str]:
    environment = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tree), os.environ.get("PYTHONPATH", "")]))
    result = subprocess.run([sys.executable, *command], cwd=tree, env=environment, capture_output=True, text=True)
    if result.returncode != 0:
        raise SystemExit(f"{tree}: {' '.join(command)} failed ({result.returncode}):\n{result.stderr[-3000:]}")
    match = pattern.search(result.stdout)
    if match is None:
        raise SystemExit(f"{tree}: no figure matching {pattern.pattern!r} in the output:\n{result.stdout[-3000:]}")
    peak = re.search(r"peak memory (\d+(?:\.\d+)?) GiB", result.stdout)
    return float(match.group(1)), peak.group(1) if peak else "?"


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        usage="%(prog)s OLD NEW [--rounds R] [--pattern RE] [--new-args ARGS] -- BENCHMARK [ARGS]")
    parser.add_argument("old", type=Path, help="the baseline checkout")
    parser.add_argument("new", type=Path, help="the checkout compared with it")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--pattern", default=DEFAULT_PATTERN, help="a regular expression whose first group is the "
                                                                   "figure (default: seconds per iteration)")
    parser.add_argument("--new-args", default="", help="arguments added to NEW's runs only (shell-split)")
    argv = sys.argv[1:]
    if "--" not in argv or argv.index("--") == len(argv) - 1:
        parser.error("give the benchmark to run after --")
    split = argv.index("--")
    args, command = parser.parse_args(argv[:split]), argv[split + 1:]
    pattern = re.compile(args.pattern)
    trees = {"old": args.old.resolve(), "new": args.new.resolve()}
    print(describe_machine().describe(), flush=True)
    figures: dict[str, list[float]] = {"old": [], "new": []}
    for round_index in range(args.rounds):
        order = ["old", "new"] if round_index % 2 == 0 else ["new", "old"]
        for name in order:
            extra = shlex.split(args.new_args) if name == "new" else []
            figure, peak = run(trees[name], command + extra, pattern)
            figures[name].append(figure)
            print(f"round {round_index + 1} {name} ({trees[name]}): {figure:g} (peak memory {peak} GiB)", flush=True)
    old, new = statistics.median(figures["old"]), statistics.median(figures["new"])
    print(f"median old {old:g}, new {new:g}: old / new = {old / new:.2f}x over {args.rounds} rounds")
    return 0


if __name__ == "__main__":
    sys.exit(main())
