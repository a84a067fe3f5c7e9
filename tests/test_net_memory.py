"""The memory a net needs, known before the work: Net.memory_estimate against the rules worked by hand and against
the real peak (the caching CPU allocator's, in a fresh process); the commands' check before the work; and
``infer --max-pixels`` on a pair too large for the free memory."""
from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_infer import run, write_pair, write_tiny_net

import msfnet_caffe.layers  # noqa: F401  (registers the layer types)
from msfnet_caffe.runtime import memory
from msfnet_caffe.data.formats import read_pfm
from msfnet_caffe.errors import OutOfMemoryError, UsageError
from msfnet_caffe.inference import DisparityPredictor
from msfnet_caffe.net import Net
from msfnet_caffe.cli.predict import OUTPUT_BYTES_PER_PIXEL

pytestmark = pytest.mark.usefixtures("one_thread")

REPO = Path(__file__).resolve().parent.parent

NET = """
name: "chain"
layer { name: "data" type: "Input" top: "data" input_param { shape { dim: 1 dim: 2 dim: 32 dim: 32 } } }
layer { name: "conv" type: "Convolution" bottom: "data" top: "conv"
        convolution_param { num_output: 8 kernel_size: 3 pad: 1 weight_filler { type: "gaussian" std: 0.1 } } }
layer { name: "relu" type: "ReLU" bottom: "conv" top: "conv" }
layer { name: "pred" type: "Convolution" bottom: "conv" top: "pred"
        convolution_param { num_output: 1 kernel_size: 3 pad: 1 weight_filler { type: "gaussian" std: 0.1 } } }
"""
PIXELS = 32 * 32


def test_the_estimate_follows_the_forwards_plan_worked_by_hand():
    estimate = Net(NET, "TEST").memory_estimate()
    data, conv, pred = 2 * PIXELS * 4, 8 * PIXELS * 4, PIXELS * 4
    assert estimate.parameters == (8 * 2 * 9 + 8 + 8 * 9 + 1) * 4
    # conv: oneDNN's copy of the larger of its input and output beside data and its top; the ReLU writes over
    # conv's top; pred (one output: the few-output kernel, no workspace) after conv is read: data, conv, pred.
    assert estimate.forward == max(data + conv + conv, data + conv + pred)
    # Forward + backward: every blob (the ReLU in place), conv's workspace at its forward; in the backward, at the
    # ReLU, the gradients of its top and its bottom (conv's size each) and pred's weight gradients (conv's come
    # after the ReLU's top gradient is freed).
    activations = data + conv + pred
    backward = 2 * conv + (8 * 9 + 1) * 4
    assert estimate.training == activations + max(conv, backward)
    # At another size (the net is not changed), and with every blob kept as Caffe keeps them.
    assert Net(NET, "TEST").memory_estimate(data=(2, 2, 64, 64)).forward == 8 * estimate.forward
    assert Net(NET, "TEST", keep_blobs=True).memory_estimate().forward == data + conv + conv  # conv kept anyway
    assert Net(NET, "TEST").blob_shapes["data"] == (1, 2, 32, 32)


MEASURE = r"""
import json, sys, torch
from msfnet_caffe import models
from msfnet_caffe.runtime.allocator import cache_large_blocks, caching_allocator_stats
from msfnet_caffe.net import Net
from msfnet_caffe.cli.predict import OUTPUT_BYTES_PER_PIXEL

cache_large_blocks()
report = []
for kind, height, width in [("deploy", 128, 256), ("deploy", 192, 448), ("train", 128, 256), ("train", 192, 320)]:
    if kind == "deploy":
        net = Net("prototxt/msfnet_deploy.prototxt", "TEST", seed=1)
        net.reshape(**{name: (1, 3, height, width) for name in net.fed_blobs})
    else:
        net = Net(models.render("msfnet_train.prototxt", data=None, batch=1, height=height, width=width), "TRAIN",
                  seed=1)
    estimate = net.memory_estimate()
    feeds = {name: torch.rand(shape) * 255 for name, shape in net.fed_blobs.items()}
    before = caching_allocator_stats()
    if kind == "deploy":
        with torch.no_grad():
            net(**feeds)
    else:
        net(**feeds)
        net.loss().backward()
    peak = caching_allocator_stats().peak_in_use_bytes - before.in_use_bytes
    report.append([kind, height, width, estimate.forward if kind == "deploy" else estimate.training, peak])
    del net, feeds
print(json.dumps(report))
"""


def test_the_estimate_is_within_15_percent_of_msfnets_real_peak():
    # The caching allocator's peak counts the blocks of 1 MiB and more (at these sizes the blobs are): in a fresh
    # process, after the net's build, so that the figure is the pass's own. Its peak only grows, so the sizes
    # go from small to large within each kind.
    done = subprocess.run([sys.executable, "-c", MEASURE], cwd=REPO, capture_output=True, text=True, timeout=900,
                          env={**os.environ, "OMP_NUM_THREADS": "1",
                               "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])})
    assert done.returncode == 0, done.stderr[-3000:]
    for kind, height, width, estimate, peak in json.loads(done.stdout.strip().splitlines()[-1]):
        assert 0.85 <= estimate / peak <= 1.15, (kind, height, width, estimate, peak)


FREE = 30 * 2 ** 20


@pytest.fixture
def little_memory(monkeypatch):
    """The machine as one with 30 MiB free (MemAvailable; no cgroup limit)."""
    monkeypatch.setattr(memory, "_mem_available", lambda: FREE)
    monkeypatch.setattr(memory, "_cgroup_room", lambda: None)
    monkeypatch.delenv(memory.CHECK_ENV, raising=False)


def test_a_pair_too_large_for_the_free_memory_stops_before_the_work_naming_max_pixels(tmp_path, little_memory,
                                                                                      capsys):
    model, weights = write_tiny_net(tmp_path)
    pair = write_pair(tmp_path, "big", 400, 600)
    code, _, err = run(capsys, "infer", "--model", model, "--weights", weights, pair["left"], pair["right"],
                       "--out", tmp_path / "out")
    assert code == 1
    line = err.strip().splitlines()[-1]
    assert line.startswith("msfnet-caffe: error: tiny_deploy.prototxt: a 400 x 600 pair (padded to 448 x 640) needs "
                           "about "), line
    assert "is free (MemAvailable): run it resized with --max-pixels " in line, line
    assert not (tmp_path / "out" / "big.pfm").exists()
    fitting = int(line.split("--max-pixels ")[1].split()[0])
    # The largest that leaves a tenth spare, with what infer writes per pixel counted.
    def need(max_pixels):
        return DisparityPredictor(model, weights, max_pixels=max_pixels,
                                  extra_bytes_per_pixel=OUTPUT_BYTES_PER_PIXEL).pair_bytes(400, 600)

    assert 1000 < fitting < 400 * 600 and need(fitting) <= 0.9 * FREE < need(fitting + 1000)
    # The size it names runs; its disparity comes back at the pair's size.
    code, out, err = run(capsys, "infer", "--model", model, "--weights", weights, pair["left"], pair["right"],
                         "--out", tmp_path / "out", "--max-pixels", fitting)
    assert code == 0, err
    assert read_pfm(tmp_path / "out" / "big.pfm").shape == (400, 600)


def test_the_check_can_be_turned_off(tmp_path, little_memory, monkeypatch):
    model, weights = write_tiny_net(tmp_path)
    left = np.zeros((400, 600, 3), np.float32)
    with pytest.raises(OutOfMemoryError, match="needs about"):
        DisparityPredictor(model, weights, extra_bytes_per_pixel=OUTPUT_BYTES_PER_PIXEL).predict(left, left)
    huge = np.zeros((4000, 6000, 3), np.float32)  # untouched pages: the check comes before any work
    with pytest.raises(OutOfMemoryError, match="its outputs alone do not fit at any size: run it where more memory"):
        DisparityPredictor(model, weights, extra_bytes_per_pixel=OUTPUT_BYTES_PER_PIXEL).predict(huge, huge)
    monkeypatch.setenv(memory.CHECK_ENV, "off")
    assert DisparityPredictor(model, weights, extra_bytes_per_pixel=OUTPUT_BYTES_PER_PIXEL).predict(
        left, left).shape == (400, 600)
    monkeypatch.setenv(memory.CHECK_ENV, "maybe")
    with pytest.raises(UsageError, match="MSFNET_CAFFE_MEMORY_CHECK='maybe': expected on or off"):
        DisparityPredictor(model, weights)


def test_max_pixels_runs_the_pair_resized_and_scales_the_disparity_back(tmp_path, caplog):
    model, weights = write_tiny_net(tmp_path)
    rng = np.random.default_rng(0)
    left, right = (rng.uniform(0, 255, (120, 200, 3)).astype(np.float32) for _ in range(2))
    predictor = DisparityPredictor(model, weights, max_pixels=60 * 100)
    assert predictor.run_size(120, 200) == (60, 100) and predictor.run_size(50, 100) == (50, 100)
    with caplog.at_level(logging.WARNING, logger="msfnet_caffe.inference"):
        disparity = predictor.predict(left, right)
    assert "a 120 x 200 pair runs resized to 60 x 100 (max_pixels 6000)" in caplog.text
    assert disparity.shape == (120, 200) and predictor.last_run_size == (60, 100)
    # What it computes: the net on the INTER_AREA-resized pair, resized back (INTER_LINEAR) and doubled.
    import cv2

    small = DisparityPredictor(model, weights).predict(*(cv2.resize(image, (100, 60), interpolation=cv2.INTER_AREA)
                                                         for image in (left, right)))
    expected = cv2.resize(small, (200, 120), interpolation=cv2.INTER_LINEAR) * np.float32(2.0)
    np.testing.assert_array_equal(disparity, expected)


def test_a_training_run_that_cannot_fit_stops_before_the_first_iteration(tmp_path, monkeypatch, capsys):
    from training_helpers import STEREO_NET, make_synthetic_set

    make_synthetic_set(tmp_path / "data")
    (tmp_path / "net.prototxt").write_text(STEREO_NET.format(root=tmp_path / "data", workers=0))
    (tmp_path / "solver.prototxt").write_text(
        f'net: "{tmp_path / "net.prototxt"}"\nbase_lr: 0.01\nlr_policy: "fixed"\nmax_iter: 2\nsnapshot: 1\n'
        f'snapshot_prefix: "{tmp_path / "snap"}"\n')
    monkeypatch.setattr(memory, "_mem_available", lambda: 1024)  # less than one 32 x 64 crop's blobs
    monkeypatch.setattr(memory, "_cgroup_room", lambda: None)
    monkeypatch.delenv(memory.CHECK_ENV, raising=False)
    code, _, err = run(capsys, "train", "--solver", tmp_path / "solver.prototxt")
    assert code == 1
    assert err.strip().splitlines()[-1].startswith(
        "msfnet-caffe: error: an iteration of net 'tiny_stereo' (forward + backward, and a test pass) needs about "
        "0.00 GiB of memory, and 0.00 GiB is free (MemAvailable): lower the batch_size or the crop"), err
    assert not list(tmp_path.glob("snap_iter_*"))
