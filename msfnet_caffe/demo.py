"""The main job, ``msfnet-caffe demo``: train MSFNet on the synthetic set on the CPU for a few minutes, then
evaluate the trained snapshot on held-out synthetic pairs next to the untrained network and OpenCV's StereoSGBM.

Steps (each announced on stderr, with the solver's progress line while training):

1. ``data/synthetic`` (200 TRAIN + 40 TEST pairs of 256 × 512, seed 0) is generated unless it is there.
2. ``prototxt/solver_synthetic.prototxt`` trains ``prototxt/msfnet_train_synthetic.prototxt`` (Adam, batch 2,
   128 × 256 random crops) for its ``max_iter`` iterations (``--iterations`` overrides), exactly as
   ``msfnet-caffe train --solver prototxt/solver_synthetic.prototxt`` would, snapshots in ``snapshots/``.
3. The TEST pairs (whole 256 × 512 frames; ``--pairs`` of them) are evaluated with
   ``prototxt/msfnet_deploy.prototxt`` and the final snapshot, with the same net untrained (the solver's
   initialisation, random_seed 0), and with StereoSGBM (:mod:`msfnet_caffe.classical`): EPE and > 3 px (the
   paper's metrics, every pixel with ground truth; the synthetic disparities are all below 192; the mean over
   the pairs) are printed as a table, and a figure of the first pair (left image, predictions, error map) is
   written. StereoSGBM's unmatched pixels are filled by the KITTI devkit's background interpolation.

Paths are relative to the current directory (run it from the repository root, as Caffe's examples).
"""
from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import TextIO

import numpy as np

__all__ = ["run_demo"]

SOLVER = "prototxt/solver_synthetic.prototxt"
DEPLOY = "prototxt/msfnet_deploy.prototxt"
DATA = Path("data/synthetic")


def _say(stream: TextIO, text: str) -> None:
    print(f"[demo] {text}", file=stream, flush=True)


def _ensure_data(stream: TextIO) -> None:
    from msfnet_caffe.data.synthetic import generate

    if (DATA / "synthetic.json").exists():
        _say(stream, f"using the synthetic set in {DATA}")
        return
    _say(stream, f"generating the synthetic set in {DATA} (200 + 40 pairs of 256 x 512) ...")
    start = time.perf_counter()
    generate(DATA, train=200, test=40, height=256, width=512, seed=0)
    _say(stream, f"generated in {time.perf_counter() - start:.1f} s")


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
             progress: bool = True) -> dict[str, dict[str, float]]:
    """Runs the demo (see the module docstring) and returns {method: {"epe": ..., "bad3": ...}}."""
    import torch

    from msfnet_caffe.classical import SGBMConfig, sgbm_disparity
    from msfnet_caffe.data import SyntheticStereo
    from msfnet_caffe.inference import DisparityPredictor
    from msfnet_caffe.metrics import MetricAccumulator
    from msfnet_caffe.net_io import save
    from msfnet_caffe.solver import Solver, read_solver_parameter
    from msfnet_caffe.train import train

    stream = stream if stream is not None else sys.stderr
    for path in (SOLVER, DEPLOY):
        if not Path(path).is_file():
            raise FileNotFoundError(f"{path}: not found; run the demo from the repository root")
    _ensure_data(stream)
    Path("snapshots").mkdir(exist_ok=True)
    solver_source = _solver_with(iterations)
    spec = read_solver_parameter(solver_source)
    max_iter = spec.params.max_iter

    # The untrained net: the solver's own initialisation (same random_seed), saved before any update.
    untrained = Path(f"{spec.snapshot_prefix}_untrained.caffemodel")
    save(Solver(spec, device=torch.device("cpu")).net, untrained)

    _say(stream, f"training MSFNet on {DATA} for {max_iter} iterations on the CPU ({SOLVER}) ...")
    start = time.perf_counter()
    solver = train(solver_source if isinstance(solver_source, str) else _written(solver_source, spec),
                   progress=progress, quiet=True, stream=stream, gpu="cpu")
    seconds = time.perf_counter() - start
    trained = Path(f"{spec.snapshot_prefix}_iter_{solver.iter}.caffemodel")
    _say(stream, f"trained {solver.iter} iterations in {seconds:.0f} s ({seconds / max(solver.iter, 1):.2f} s per "
                 f"iteration); snapshot {trained}")

    test_set = SyntheticStereo(str(DATA), split="TEST", targets=("disparity",))
    count = min(pairs, len(test_set))
    predictors = {"MSFNet trained": DisparityPredictor(DEPLOY, trained),
                  "MSFNet untrained": DisparityPredictor(DEPLOY, untrained)}
    SGBM = SGBMConfig(max_disparity=192)  # noqa: N806 - covers the synthetic set's range at 512 columns
    # SGBM leaves pixels without a match: they are filled by the KITTI devkit's background interpolation, as
    # the benchmark does with every sparse submission (the nets predict every pixel).
    accumulators = {name: MetricAccumulator(max_disparity=None, interpolate_missing=name == "StereoSGBM")
                    for name in [*predictors, "StereoSGBM"]}
    first = None
    _say(stream, f"evaluating on {count} held-out pairs ...")
    for index in range(count):
        sample = test_set[index]
        left = np.ascontiguousarray(sample["left"].numpy().transpose(1, 2, 0))
        right = np.ascontiguousarray(sample["right"].numpy().transpose(1, 2, 0))
        gt = sample["disparity"].numpy()[0]
        outputs = {name: predictor.predict(left, right) for name, predictor in predictors.items()}
        outputs["StereoSGBM"] = sgbm_disparity(left.astype(np.uint8), right.astype(np.uint8), SGBM, bgr=True)
        for name, disparity in outputs.items():
            accumulators[name].update(disparity, gt)
        if first is None:
            first = (left, gt, outputs)
        if progress and stream.isatty():
            print(f"\r[demo] evaluated {index + 1}/{count}", end="", file=stream, flush=True)
    if progress and stream.isatty():
        print(file=stream)
    results = {}
    lines = [f"{'method (' + str(count) + ' held-out synthetic pairs)':42s} {'EPE (px)':>9s} {'>3px (%)':>9s}"]
    for name, accumulator in accumulators.items():
        summary = accumulator.image_mean().all
        results[name] = {"epe": float(summary.epe), "bad3": float(summary.bad[3])}
        lines.append(f"{name:42s} {summary.epe:9.2f} {summary.bad[3]:9.2f}")
    for line in lines:
        print(line, file=sys.stdout if stream is sys.stderr else stream, flush=True)
    _figure(first, Path(f"{spec.snapshot_prefix}_demo.png"), stream)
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
