#!/usr/bin/env python
"""Inference on the CPU: MSFNet's deploy net through DisparityPredictor (what ``msfnet-caffe infer`` runs) next to
OpenCV's StereoSGBM on the same pair, time and peak memory, at the paper's 384 x 768 and at a KITTI frame.

Cases (one synthetic pair each, ``msfnet_caffe.data.synthetic.render_sample(0, "TEST", 0, H, W)``, the same
pair for both methods):

- ``384x768``: the paper's size (no padding), SGBM searching 192 disparities (Scene Flow's mask);
- ``375x1242``: KITTI 2015's usual frame, padded to 384 x 1280 for the net (multiples of 64, then cropped
  back: 384 x 1248 is not a size MSFNet can run, its 1/64 level needs a multiple of 64), SGBM searching 256.

Every measurement runs in a fresh subprocess (so that its peak memory is its own): it renders the pair, notes
the peak resident set size (VmHWM from /proc/self/status; not ru_maxrss, which Linux carries over exec from the
parent), builds the predictor (the net's weights are random, drawn by Caffe's fillers: the time of a forward
pass does not depend on their values) or the matcher, then runs one warm-up call and ``--repeats`` timed calls
(time.perf_counter) and notes VmHWM again. The table gives min and median, the net / SGBM ratio of the mins,
and the peaks with their excess over the process before the build. The net is measured twice: as ``infer`` runs
it (a forward without gradients lets go of each blob after its last reader) and with every blob kept
(``keep_blobs=True``, Caffe's behaviour), whose peak is the column ``kept``.

    python benchmarks/bench_infer.py [--quick] [--repeats N] [--threads T] [--model DEPLOY] [--json PATH]

``--quick``: no warm-up and one timed call per case (the first call includes one-off allocation); the default is
one warm-up and 2 timed calls (a few minutes on 2 cores). Nothing is asserted.
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
CASES = (("384x768", 384, 768, 192), ("375x1242", 375, 1242, 256))  # name, height, width, SGBM disparities


def peak_rss_kib() -> int:
    """This process's peak resident set size (VmHWM), KiB."""
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    raise RuntimeError("no VmHWM in /proc/self/status: this benchmark's memory figures need Linux")


def child(args) -> None:
    """One measurement (``--child net|sgbm``): prints a JSON line with the times and peaks."""
    import cv2
    import numpy as np
    import torch

    from msfnet_caffe.classical import SGBMConfig, sgbm_disparity
    from msfnet_caffe.data.synthetic import render_sample
    from msfnet_caffe.inference import DisparityPredictor, padded_size

    if args.threads:
        torch.set_num_threads(args.threads)
        cv2.setNumThreads(args.threads)
    pair = render_sample(0, "TEST", 0, args.height, args.width)
    before = peak_rss_kib()
    if args.child in ("net", "net-kept"):
        predictor = DisparityPredictor(args.model, None, allow_random_weights=True)
        predictor.net.keep_blobs = args.child == "net-kept"
        predictor.net_for(*padded_size(args.height, args.width))
        left, right = pair.left.astype(np.float32), pair.right.astype(np.float32)

        def call():
            return predictor.predict(left, right)
    else:
        config = SGBMConfig(max_disparity=args.disparities)

        def call():
            return sgbm_disparity(pair.left, pair.right, config, bgr=True)
    built = peak_rss_kib()
    for _ in range(args.warmup):
        call()
    times = []
    for _ in range(args.repeats):
        started = time.perf_counter()
        disparity = call()
        times.append(time.perf_counter() - started)
    assert disparity.shape == (args.height, args.width)
    print(json.dumps({"times_s": times, "before_kib": before, "built_kib": built, "peak_kib": peak_rss_kib(),
                      "torch_threads": torch.get_num_threads(), "cv2_threads": cv2.getNumThreads()}))


def measure(what: str, height: int, width: int, disparities: int, args) -> dict:
    command = [sys.executable, __file__, "--child", what, "--height", str(height), "--width", str(width),
               "--disparities", str(disparities), "--repeats", str(args.repeats), "--warmup", str(args.warmup),
               "--model", str(args.model)] + (["--threads", str(args.threads)] if args.threads else [])
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"bench_infer: the {what} measurement at {height}x{width} failed:\n{done.stderr}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def gib(kib: int, sign: str = "") -> str:
    return f"{sign}{kib / 2**20:.2f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="no warm-up, one timed call per case")
    parser.add_argument("--repeats", type=int, default=None, help="timed calls per case (default 2, --quick 1)")
    parser.add_argument("--threads", type=int, default=None, help="torch and OpenCV threads (default: theirs)")
    parser.add_argument("--model", default=str(REPO / "prototxt" / "msfnet_deploy.prototxt"))
    parser.add_argument("--json", default=None, help="also write every figure to this file")
    parser.add_argument("--child", choices=["net", "net-kept", "sgbm"], help=argparse.SUPPRESS)
    parser.add_argument("--height", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--width", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--disparities", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--warmup", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    args.repeats = args.repeats or (1 if args.quick else 2)
    args.warmup = args.warmup if args.warmup is not None else (0 if args.quick else 1)
    if args.child:
        child(args)
        return

    import cv2
    import torch

    from msfnet_caffe.cli.timing import describe_machine

    machine = describe_machine()
    print(f"torch {torch.__version__}, OpenCV {cv2.__version__}; {machine.describe()}")
    print(f"Net: {args.model} (random weights), float32, CPU; SGBM: msfnet_caffe.classical (MODE_HH, 8 paths); "
          f"{args.warmup} warm-up + {args.repeats} timed call(s) per case, each case in a fresh process")
    results = {"model": args.model, "repeats": args.repeats, "warmup": args.warmup, "machine": machine.as_dict(),
               "cases": {}}
    header = (f"{'case':<10}{'net min':>9}{'median':>9}{'SGBM min':>10}{'median':>9}{'net/SGBM':>10}"
              f"{'net peak':>10}{'weights':>9}{'run':>8}{'kept':>7}{'run':>8}{'SGBM peak':>11}{'run':>8}")
    lines = []
    for name, height, width, disparities in CASES:
        started = time.perf_counter()
        net = measure("net", height, width, disparities, args)
        kept = measure("net-kept", height, width, disparities, args)
        sgbm = measure("sgbm", height, width, disparities, args)
        results["cases"][name] = {"height": height, "width": width, "sgbm_disparities": disparities, "net": net,
                                  "net_every_blob_kept": kept, "sgbm": sgbm}
        net_min, sgbm_min = min(net["times_s"]), min(sgbm["times_s"])
        lines.append(f"{name:<10}{net_min:>8.2f}s{statistics.median(net['times_s']):>8.2f}s{sgbm_min:>9.3f}s"
                     f"{statistics.median(sgbm['times_s']):>8.3f}s{net_min / sgbm_min:>9.1f}x"
                     f"{gib(net['peak_kib']):>10}{gib(net['built_kib'] - net['before_kib'], '+'):>9}"
                     f"{gib(net['peak_kib'] - net['built_kib'], '+'):>8}{gib(kept['peak_kib']):>7}"
                     f"{gib(kept['peak_kib'] - kept['built_kib'], '+'):>8}{gib(sgbm['peak_kib']):>11}"
                     f"{gib(sgbm['peak_kib'] - sgbm['before_kib'], '+'):>8}")
        print(f"  {name}: measured in {time.perf_counter() - started:.0f} s (threads: torch {net['torch_threads']}, "
              f"OpenCV {sgbm['cv2_threads']})", flush=True)
    print(header)
    for line in lines:
        print(line)
    print("GiB. weights: the net's build (its parameters); run: the excess of the calls over the process before "
          "them (activations; SGBM's buffers); kept: the net with every blob kept (keep_blobs=True, as Caffe).")
    print("375x1242 runs the net at 384x1280 (padded to multiples of 64) and crops back; SGBM runs at 375x1242.")
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(results, handle, indent=1)


if __name__ == "__main__":
    main()
