"""``msfnet-caffe infer`` and the any-size DisparityPredictor: padding to 64 and cropping back, the files written
(read back with the real readers), the metrics against metrics.py, the KITTI submission, the progress bar, and
one-line errors for bad input."""
from __future__ import annotations

import io
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from msfnet_caffe import models
from msfnet_caffe.classical import SGBMConfig, sgbm_disparity
from msfnet_caffe.cli.command_line import main
from msfnet_caffe.data.formats import read_kitti_disparity, read_pfm, write_image, write_pfm
from msfnet_caffe.data.synthetic import render_sample
from msfnet_caffe.data.testing import write_kitti_tree
from msfnet_caffe.runtime.device import DeviceError, select_device
from msfnet_caffe.inference import DisparityPredictor, padded_size
from msfnet_caffe.metrics import MetricAccumulator, interpolate_background
from msfnet_caffe.net import Net
from msfnet_caffe.net_io import save
from msfnet_caffe.cli.predict import ProgressBar, read_pair_list
from msfnet_caffe.visualize import disparity_to_color, error_to_color

pytestmark = pytest.mark.usefixtures("one_thread")

REPO = Path(__file__).resolve().parent.parent

# A small full-resolution stereo net with MSFNet's habits: raw 0..255 BGR inputs scaled by Power, shared towers
# (param names), Correlation1D at 1/2, a Deconvolution back to full resolution, output blob `disp`.
TINY_DEPLOY = """
name: "tiny_stereo"
layer { name: "image_left" type: "Input" top: "image_left" input_param { shape { dim: 1 dim: 3 dim: 64 dim: 64 } } }
layer { name: "image_right" type: "Input" top: "image_right" input_param { shape { dim: 1 dim: 3 dim: 64 dim: 64 } } }
layer { name: "scale_l" type: "Power" bottom: "image_left" top: "scale_l"
        power_param { scale: 0.00392156862745098 shift: -0.5 } }
layer { name: "scale_r" type: "Power" bottom: "image_right" top: "scale_r"
        power_param { scale: 0.00392156862745098 shift: -0.5 } }
layer { name: "conv_l" type: "Convolution" bottom: "scale_l" top: "conv_l"
        param { name: "conv_w" } param { name: "conv_b" }
        convolution_param { num_output: 4 kernel_size: 3 stride: 2 pad: 1 weight_filler { type: "gaussian" std: 0.3 }
                            bias_filler { type: "constant" value: 0.1 } } }
layer { name: "conv_r" type: "Convolution" bottom: "scale_r" top: "conv_r"
        param { name: "conv_w" } param { name: "conv_b" }
        convolution_param { num_output: 4 kernel_size: 3 stride: 2 pad: 1 weight_filler { type: "gaussian" std: 0.3 }
                            bias_filler { type: "constant" value: 0.1 } } }
layer { name: "corr" type: "Correlation1D" bottom: "conv_l" bottom: "conv_r" top: "corr"
        correlation_param { pad: 4 kernel_size: 1 max_displacement: 4 stride_1: 1 stride_2: 1 } }
layer { name: "fuse" type: "Concat" bottom: "corr" bottom: "conv_l" top: "fuse" }
layer { name: "up" type: "Deconvolution" bottom: "fuse" top: "up"
        convolution_param { num_output: 4 kernel_size: 4 stride: 2 pad: 1
                            weight_filler { type: "gaussian" std: 0.3 } } }
layer { name: "relu" type: "ReLU" bottom: "up" top: "up" }
layer { name: "disp" type: "Convolution" bottom: "up" top: "disp"
        convolution_param { num_output: 1 kernel_size: 3 pad: 1 weight_filler { type: "gaussian" std: 0.5 }
                            bias_filler { type: "constant" value: 8 } } }
"""


def write_tiny_net(folder: Path, seed: int = 3) -> tuple[Path, Path]:
    """The tiny deploy net and weights drawn from its fillers with ``seed`` (as a Caffe snapshot)."""
    model, weights = folder / "tiny_deploy.prototxt", folder / "tiny.caffemodel"
    model.write_text(TINY_DEPLOY)
    save(Net(model, "TEST", seed=seed), weights)
    return model, weights


def write_pair(folder: Path, name: str, height: int, width: int, index: int = 0) -> dict:
    """A rendered synthetic pair (uint8 BGR files) with its PFM ground truth."""
    pair = render_sample(0, "TEST", index, height, width)
    paths = {"left": folder / "left" / f"{name}.png", "right": folder / "right" / f"{name}.png",
             "gt": folder / "gt" / f"{name}.pfm"}
    write_image(paths["left"], pair.left)
    write_image(paths["right"], pair.right)
    write_pfm(paths["gt"], pair.disparity)
    return {**paths, "pair": pair}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory, one_thread):
    folder = tmp_path_factory.mktemp("tiny")
    model, weights = write_tiny_net(folder)
    return {"model": model, "weights": weights, "predictor": DisparityPredictor(model, weights), "folder": folder}


def as_blob(image: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1)))[None]


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_padding_to_64_and_cropping_back_equals_the_net_on_the_edge_padded_pair(tiny):
    rng = np.random.default_rng(0)
    left, right = (rng.uniform(0, 255, (50, 70, 3)).astype(np.float32) for _ in range(2))
    assert padded_size(50, 70) == (64, 128)
    predicted = tiny["predictor"].predict(left, right)
    assert predicted.shape == (50, 70) and predicted.dtype == np.float32

    net = tiny["predictor"].net_for(64, 128)
    feeds = {name: as_blob(np.pad(image, ((0, 14), (0, 58), (0, 0)), mode="edge"))
             for name, image in (("image_left", left), ("image_right", right))}
    with torch.no_grad():
        direct = net(**feeds)["disp"][0, 0, :50, :70].numpy()
    np.testing.assert_array_equal(predicted, direct)
    # A size that is already a multiple of 64 is run as it is (here by the net of the prototxt's own size).
    left64, right64 = (rng.uniform(0, 255, (64, 64, 3)).astype(np.float32) for _ in range(2))
    with torch.no_grad():
        direct = tiny["predictor"].net_for(64, 64)(image_left=as_blob(left64), image_right=as_blob(right64))
    np.testing.assert_array_equal(tiny["predictor"].predict(left64, right64), direct["disp"][0, 0].numpy())


def test_a_low_resolution_output_is_refused_not_cropped():
    case = REPO / "tests/data/caffe-reference/cases/dispnet_mini"  # real Caffe's mini DispNet: output at 1/2
    predictor = DisparityPredictor(case / "net.prototxt", case / "weights.caffemodel")
    image = np.zeros((32, 64, 3), np.float32)
    with pytest.raises(ValueError, match=r"output blob 'predict' is \[1, 1, 32, 32\] for inputs of 64x64"):
        predictor.predict(image, image)


def test_msfnet_deploy_runs_through_the_predictor_at_an_odd_size(tmp_path):
    model = tmp_path / "msfnet_1stack_deploy.prototxt"
    model.write_text(models.render("msfnet_1stack_deploy.prototxt", height=64, width=128))
    predictor = DisparityPredictor(model, None, allow_random_weights=True)
    pair = render_sample(0, "TEST", 0, 60, 100)
    disparity = predictor.predict(pair.left.astype(np.float32), pair.right.astype(np.float32))
    assert disparity.shape == (60, 100) and np.isfinite(disparity).all()


def test_infer_writes_files_that_read_back_and_metrics_equal_metrics_py(tiny, tmp_path, capsys):
    files = write_pair(tmp_path, "scene", 64, 128)
    out = tmp_path / "out"
    code, stdout, err = run(capsys, "infer", "--model", tiny["model"], "--weights", tiny["weights"], files["left"],
                            files["right"], "--gt", files["gt"], "--out", out, "--figure")
    assert code == 0, err
    pair = files["pair"]
    expected = tiny["predictor"].predict(pair.left.astype(np.float32), pair.right.astype(np.float32))
    np.testing.assert_array_equal(read_pfm(out / "scene.pfm"), expected)
    kitti = read_kitti_disparity(out / "scene_disp.png")
    np.testing.assert_array_equal(kitti, np.where(expected > 0, np.rint(expected * 256) / 256, np.nan)
                                  .astype(np.float32))
    scale = float(pair.disparity.max())
    np.testing.assert_array_equal(cv2.imread(str(out / "scene_color.png"))[..., ::-1],
                                  disparity_to_color(expected, scale))
    np.testing.assert_array_equal(cv2.imread(str(out / "scene_error.png"))[..., ::-1],
                                  error_to_color(expected, pair.disparity))
    figure = cv2.imread(str(out / "scene_figure.png"))
    assert figure.shape[1] == 3 * 128 + 2 * 4 and figure.shape[0] > 64

    accumulator = MetricAccumulator(max_disparity=None, interpolate_missing=True)
    region = accumulator.update(expected, pair.disparity)[0].metrics.all
    lines = stdout.splitlines()
    assert lines[0].startswith("scene: 64x128, d ")
    assert lines[0].endswith(f"; EPE {region.epe:.4f} px, >3px {region.bad[3.0]:.2f} %, D1 {region.d1:.2f} %")
    assert lines[1].startswith(f"Mean of 1 pair(s) with ground truth: EPE {region.epe:.4f} px")
    assert lines[-1] == f"Wrote 5 file(s) for 1 pair(s) to {out} (tiny_deploy)"
    assert err == ""  # no progress bar when stderr is not a terminal


def test_a_pair_list_and_two_folders_give_the_same_files(tiny, tmp_path, capsys):
    written = [write_pair(tmp_path, f"p{k}", 40, 90, index=k) for k in range(2)]
    listing = tmp_path / "pairs.txt"
    listing.write_text("# left right [gt]\n" + "".join(f"{w['left']} {w['right']}\n" for w in written))
    code, stdout, err = run(capsys, "infer", "--model", tiny["model"], "--weights", tiny["weights"], "--pairs",
                            listing, "--out", tmp_path / "a", "--progress")
    assert code == 0, err
    assert err.splitlines()[-1].startswith("[2/2] 100% |") and err.rstrip().endswith("p1")
    write_image(tmp_path / "left" / "x_11.png", np.zeros((40, 90, 3), np.uint8))  # no right image, no gt
    folders = ["--left-dir", tmp_path / "left", "--right-dir", tmp_path / "right", "--gt-dir", tmp_path / "gt"]
    code, _, err = run(capsys, "infer", "--model", tiny["model"], "--weights", tiny["weights"], *folders, "--out",
                       tmp_path / "b")
    assert code == 1 and re.search(r"right/x_11.png: no such file \(the right image of .*left/x_11.png\)", err)
    code, _, err = run(capsys, "infer", "--model", tiny["model"], "--weights", tiny["weights"], *folders,
                       "--pattern", "p*", "--out", tmp_path / "b")
    assert code == 0, err
    for k in range(2):
        np.testing.assert_array_equal(read_pfm(tmp_path / "a" / f"p{k}.pfm"), read_pfm(tmp_path / "b" / f"p{k}.pfm"))
        assert not (tmp_path / "a" / f"p{k}_error.png").exists() and (tmp_path / "b" / f"p{k}_error.png").exists()


def test_sgbm_infer_keeps_rejected_pixels_missing_in_the_files_and_fills_them_in_pictures(tmp_path, capsys):
    files = write_pair(tmp_path, "s", 64, 128)
    code, stdout, err = run(capsys, "infer", "--method", "sgbm", "--classical-max-disparity", "48", files["left"],
                            files["right"], "--gt", files["gt"], "--out", tmp_path / "out")
    assert code == 0, err
    pair = files["pair"]
    expected = sgbm_disparity(pair.left, pair.right, SGBMConfig(max_disparity=48))
    np.testing.assert_array_equal(read_pfm(tmp_path / "out" / "s.pfm"), expected)  # NaN where rejected, as is
    assert np.isnan(expected).any() and "% missing" in stdout
    filled = interpolate_background(expected)[0]  # the devkit's filling, as its error images
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "out" / "s_error.png"))[..., ::-1],
                                  error_to_color(filled, pair.disparity))
    region = MetricAccumulator(max_disparity=None, interpolate_missing=True).update(expected, pair.disparity)[0]
    assert f"EPE {region.metrics.all.epe:.4f} px" in stdout.splitlines()[0]


def test_kitti_submission_writes_the_200_test_disparities(tiny, tmp_path, capsys):
    root = tmp_path / "kitti"
    rng = np.random.default_rng(1)
    for index in range(200):
        for folder in ("image_2", "image_3"):
            write_image(root / "testing" / folder / f"{index:06d}_10.png", rng.integers(0, 256, (12, 20, 3), np.uint8))
    code, stdout, err = run(capsys, "infer", "--model", tiny["model"], "--weights", tiny["weights"],
                            "--kitti-submission", tmp_path / "sub", "--kitti-root", root)
    assert code == 0, err
    written = sorted((tmp_path / "sub" / "disp_0").iterdir())
    assert [p.name for p in written] == [f"{i:06d}_10.png" for i in range(200)]
    for index in (0, 199):
        raw = cv2.imread(str(written[index]), cv2.IMREAD_UNCHANGED)
        assert raw.dtype == np.uint16 and raw.shape == (12, 20)
        left = cv2.imread(str(root / "testing/image_2" / f"{index:06d}_10.png")).astype(np.float32)
        right = cv2.imread(str(root / "testing/image_3" / f"{index:06d}_10.png")).astype(np.float32)
        expected = tiny["predictor"].predict(left, right)
        np.testing.assert_array_equal(raw, np.clip(np.rint(np.maximum(expected, 0) * 256), 0, 65535).astype(np.uint16))
    assert "zip -r submission.zip disp_0" in stdout.splitlines()[-1]


def test_progress_bar_lines():
    stream = io.StringIO()
    bar = ProgressBar(4, stream, in_place=False, min_interval=0.0)
    bar.update(1, "a")
    bar.update(4, "d")
    bar.close()
    lines = stream.getvalue().splitlines()
    assert lines[0].startswith("[1/4]  25% |######..................| ") and lines[0].endswith(" a")
    assert lines[1].startswith("[4/4] 100% |########################| ") and "ETA 0:00:00" in lines[1]
    in_place = io.StringIO()
    bar = ProgressBar(2, in_place, in_place=True, min_interval=0.0)
    bar.update(2, "b")
    bar.close()
    assert in_place.getvalue().startswith("\r\x1b[K[2/2] 100%") and in_place.getvalue().endswith("\n")


def test_pair_list_errors_name_the_line(tmp_path):
    listing = tmp_path / "pairs.txt"
    listing.write_text("a/x.png b/x.png\n\nc/x.png d/x.png\n")
    with pytest.raises(ValueError, match=r"pairs.txt:3: pair name 'x' .* is used again: first by .*pairs.txt:1"):
        read_pair_list(listing)
    listing.write_text("a.png b.png c.pfm d\n")
    with pytest.raises(ValueError, match=r"pairs.txt:1: expected 'left right \[gt\]', got 4 field\(s\)"):
        read_pair_list(listing)


@pytest.fixture
def broken_inputs(tmp_path):
    files = write_pair(tmp_path, "ok", 32, 64)
    small = tmp_path / "small.png"
    write_image(small, np.zeros((32, 60, 3), np.uint8))
    garbage = tmp_path / "garbage.png"
    garbage.write_bytes(b"not an image at all")
    gt_small = tmp_path / "gt_small.pfm"
    write_pfm(gt_small, np.ones((30, 64), np.float32))
    return {**files, "small": small, "garbage": garbage, "gt_small": gt_small}


@pytest.mark.parametrize("argv, message", [
    (["{left}", "{small}"], r"small.png: the right image is 32x60 \(HxW\), but the left image .*ok.png is 32x64"),
    (["{left}", "{right}", "--gt", "{gt_small}"], r"gt_small.pfm: the ground truth is 30x64 \(HxW\)"),
    (["{garbage}", "{right}"], r"garbage.png: cannot be decoded as an image"),
    (["{left}", "{missing}"], r"missing.png: no such file"),
    (["{left}", "{right}", "--weights", "{missing}.caffemodel"], r"missing.png.caffemodel: no such weights file"),
    (["{left}"], r"expected two images, LEFT RIGHT, got 1"),
    (["{left}", "{right}", "--pairs", "{left}"], r"give one input: .*\(got LEFT RIGHT, --pairs\)"),
])
def test_bad_input_is_one_error_line(tiny, broken_inputs, tmp_path, capsys, argv, message):
    names = {key: str(value) for key, value in broken_inputs.items() if isinstance(value, Path)}
    names["missing"] = str(tmp_path / "missing.png")
    argv = [a.format(**names) for a in argv]
    weights = [] if "--weights" in argv else ["--weights", tiny["weights"]]
    code, stdout, err = run(capsys, "infer", "--model", tiny["model"], *weights, *argv, "--out", tmp_path / "out")
    assert code == 1 and stdout == ""
    assert len(err.splitlines()) == 1 and err.startswith("msfnet-caffe: error: ")
    assert re.search(message, err), err


def test_missing_weights_and_kitti_frames_are_errors(tiny, tmp_path, capsys):
    code, _, err = run(capsys, "infer", "--model", tiny["model"], "a.png", "b.png", "--out", tmp_path)
    assert code == 1 and "--weights is required with a model" in err
    write_kitti_tree(tmp_path / "kitti", training=0, testing=2)
    code, _, err = run(capsys, "infer", "--model", tiny["model"], "--weights", tiny["weights"], "--kitti-submission",
                       tmp_path / "sub", "--kitti-root", tmp_path / "kitti")
    assert code == 1 and "testing/image_2/000002_10.png: no such file: a submission needs all 200 test pairs" in err
    assert not (tmp_path / "sub" / "disp_0").exists()


def test_gpu_option():
    # train, test and infer read --gpu with the same function (msfnet_caffe.runtime.device); one process, one device.
    assert select_device(None, task="inference") == select_device("cpu", task="inference") == torch.device("cpu")
    count = torch.cuda.device_count() if torch.cuda.is_available() else 0
    with pytest.raises(DeviceError, match=rf"--gpu {count}:? (there is no CUDA device {count}|asks for CUDA, but CUDA "
                                          rf"is not available)"):
        select_device(str(count), task="inference")
    with pytest.raises(DeviceError, match=r"--gpu cuda: expected 'cpu', 'all' or device ids"):
        select_device("cuda", task="inference")
