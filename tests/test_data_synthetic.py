"""The synthetic generator: exact ground truth and occlusions (a hand-built scene, and random scenes checked by
warping the right view with disparity_warp), determinism, and the set on disk read back by the loader."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from msfnet_caffe.cli import main
from msfnet_caffe.data.datasets import SyntheticStereo
from msfnet_caffe.data.formats import DataError
from msfnet_caffe.data.synthetic import Rectangle, Surface, Texture, generate, render, render_sample
from msfnet_caffe.errors import UsageError
from msfnet_caffe.ops import disparity_warp


def flat(value):
    return Texture(np.full(3, float(value)), np.zeros((2, 3)), np.zeros((1, 2)), np.zeros(1), np.zeros((1, 3)))


def warp(image_hwc, disparity):
    """disparity_warp of an (H, W, C) or (H, W) array by an (H, W) disparity, in float64."""
    image = torch.from_numpy(np.asarray(image_hwc, dtype=np.float64))
    image = image[None, None] if image.dim() == 2 else image.permute(2, 0, 1)[None]
    warped, _ = disparity_warp(image, torch.from_numpy(disparity.astype(np.float64))[None, None])
    return warped[0].permute(1, 2, 0).numpy()


def test_fronto_parallel_square_occludes_exactly_its_disparity_step():
    height, width = 16, 64
    square = Rectangle(32.0, 8.0, 0.0, 12.0, hx=8.0, hy=4.0)  # columns 24..40, rows 4..12
    pair = render([Surface(0.0, 0.0, 4.0, None, flat(50)), Surface(0.0, 0.0, 10.0, square, flat(200))],
                  height, width)
    inside = np.zeros((height, width), bool)
    inside[4:13, 24:41] = True
    np.testing.assert_array_equal(pair.disparity, np.where(inside, 10.0, 4.0))
    np.testing.assert_array_equal(pair.object_map, inside.astype(np.uint8))
    expected = np.zeros((height, width), bool)
    expected[:, :4] = True  # x - 4 < 0: outside the right view
    expected[4:13, 18:24] = True  # the 10 - 4 = 6 background columns left of the square, hidden behind it
    np.testing.assert_array_equal(pair.occlusion, expected)
    right_inside = np.zeros((height, width), bool)
    right_inside[4:13, 14:31] = True  # the square moved left by 10
    np.testing.assert_array_equal(pair.right[:, :, 0], np.where(right_inside, 200, 50))
    np.testing.assert_array_equal(pair.right_surface, right_inside)


def test_slanted_plane_ground_truth_is_exact():
    a, b, c = 0.1, 0.05, 3.25
    pair = render([Surface(a, b, c, None, flat(90))], 8, 32)
    y, x = np.mgrid[0:8, 0:32]
    np.testing.assert_allclose(pair.disparity, a * x + b * y + c, rtol=1e-7)
    # The right pixel x_r sees x_l with x_l - d(x_l) = x_r.
    xl = pair.right_left_x
    np.testing.assert_allclose(xl - (a * xl + b * y + c), x, atol=1e-9)
    np.testing.assert_array_equal(pair.occlusion, x - pair.disparity < 0)


@pytest.mark.parametrize("index", [0, 1, 2])
def test_warping_the_right_view_with_the_ground_truth_reproduces_the_left(index):
    height, width = 64, 128
    pair = render_sample(4, "TRAIN", index, height, width)
    d = pair.disparity
    assert d.min() > 0 and len(np.unique(pair.object_map)) >= 4
    # Pixels whose right-view neighbours floor(x - d), floor(x - d) + 1 see the pixel's own surface.
    x2 = np.arange(width)[None] - d
    rows = np.arange(height)[:, None]
    left_col = np.clip(np.floor(x2).astype(int), 0, width - 1)
    right_col = np.clip(left_col + 1, 0, width - 1)
    same = (pair.right_surface[rows, left_col] == pair.object_map) & (pair.right_surface[rows, right_col] ==
                                                                       pair.object_map)
    visible = ~pair.occlusion
    good = visible & same
    assert good.mean() > 0.7 and (visible & ~same).mean() < 0.1
    # Geometry: the right view's left-view coordinate warped back gives x exactly (it is linear within a surface).
    coordinate = warp(pair.right_left_x, d)[:, :, 0]
    error = np.abs(coordinate - np.arange(width)[None])
    assert error[good].max() < 1e-4
    occluded_in_view = pair.occlusion & (x2 >= 0) & (x2 <= width - 1)
    assert occluded_in_view.mean() > 0.01
    assert (error[occluded_in_view] > 0.5).mean() > 0.95  # the right view shows another point there
    # Images: within 8-bit rounding and linear interpolation of the band-limited texture.
    image_error = np.abs(warp(pair.right, d) - pair.left).max(axis=2)
    assert image_error[good].mean() < 0.6 and image_error[good].max() < 4
    off_by_half = np.abs(warp(pair.right, d + 0.5) - pair.left).max(axis=2)
    assert off_by_half[good].mean() > 1.5 * image_error[good].mean()
    assert image_error[pair.occlusion].mean() > 5 * image_error[good].mean()


def test_samples_are_deterministic_and_independent():
    a = render_sample(1, "TRAIN", 3, 32, 64)
    b = render_sample(1, "TRAIN", 3, 32, 64)
    assert all(np.array_equal(getattr(a, f), getattr(b, f)) for f in ("left", "right", "disparity", "occlusion"))
    assert not np.array_equal(a.left, render_sample(1, "TRAIN", 4, 32, 64).left)
    assert not np.array_equal(a.left, render_sample(1, "TEST", 3, 32, 64).left)
    assert not np.array_equal(a.left, render_sample(2, "TRAIN", 3, 32, 64).left)


def test_render_argument_checks():
    with pytest.raises(ValueError, match="the first surface is the background"):
        render([Surface(0, 0, 1, Rectangle(0, 0, 0, 1), flat(0))], 4, 4)
    with pytest.raises(ValueError, match="a < 1"):
        render([Surface(1.0, 0, 1, None, flat(0))], 4, 4)


def test_generated_set_reads_back_through_the_loader(tmp_path):
    root = tmp_path / "synthetic"
    manifest = generate(root, train=3, test=2, height=24, width=48, seed=9, workers=1)
    assert manifest["splits"] == {"TRAIN": 3, "TEST": 2}
    assert 0 < manifest["stats"]["disparity_min"] < manifest["stats"]["disparity_max"] <= 0.28 * 48 + 1e-3
    assert json.loads((root / "synthetic.json").read_text())["seed"] == 9
    data = SyntheticStereo(root, "TRAIN")
    assert [s.id for s in data.samples] == ["TRAIN/A/0000/0000", "TRAIN/A/0000/0001", "TRAIN/A/0000/0002"]
    assert data.available_targets == ("disparity", "disparity_noc", "obj_map")
    assert len(SyntheticStereo(root, "TEST")) == 2
    sample = data.get(1)
    pair = render_sample(9, "TRAIN", 1, 24, 48)
    assert torch.equal(sample["left"], torch.from_numpy(pair.left.transpose(2, 0, 1).astype(np.float32)))
    assert torch.equal(sample["right"], torch.from_numpy(pair.right.transpose(2, 0, 1).astype(np.float32)))
    assert torch.equal(sample["disparity"][0], torch.from_numpy(pair.disparity))
    noc = np.where(pair.occlusion, np.nan, pair.disparity).astype(np.float32)
    torch.testing.assert_close(sample["disparity_noc"][0], torch.from_numpy(noc), equal_nan=True)
    assert torch.equal(sample["obj_map"][0], torch.from_numpy(pair.object_map.astype(np.float32)))
    # A sample depends on (seed, split, index) only; parallel writing gives the same files; a smaller
    # regeneration replaces the old set.
    again = tmp_path / "again"
    generate(again, train=2, test=0, height=24, width=48, seed=9, workers=2)
    for name in ("frames_cleanpass/TRAIN/A/0000/right/0001.png", "disparity/TRAIN/A/0000/left/0001.pfm"):
        assert (again / name).read_bytes() == (root / name).read_bytes()
    generate(root, train=1, test=0, height=24, width=48, seed=9, workers=1)
    assert len(SyntheticStereo(root, "TRAIN")) == 1


def test_generator_refuses_foreign_folders_and_loader_wants_a_manifest(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="not empty and not a synthetic stereo set"):
        generate(tmp_path, train=1, test=0, height=8, width=16)
    with pytest.raises(DataError, match="no synthetic.json.*msfnet-caffe synthetic --out"):
        SyntheticStereo(tmp_path)
    with pytest.raises(ValueError, match="at least one sample"):
        generate(tmp_path / "x", train=0, test=0)


def test_command_line(tmp_path):
    out = tmp_path / "set"
    done = subprocess.run([sys.executable, "-m", "msfnet_caffe", "synthetic", "--out", str(out), "--train", "2",
                           "--test", "1", "--height", "16", "--width", "32", "--seed", "3", "--workers", "1",
                           "--progress"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "wrote 2 TRAIN + 1 TEST pairs of 16x32" in done.stdout and "[3/3] 100%" in done.stderr
    assert len(SyntheticStereo(out, "TEST")) == 1
    assert main(["synthetic", "--out", str(tmp_path / "set" / "frames_cleanpass"), "--train", "1"]) == 1


@pytest.mark.parametrize("limit", [12.0, 40.0])
def test_max_disparity_scales_the_same_scene_by_one_factor(limit):
    scene = render_sample(3, "TRAIN", 5, 64, 256)
    limited = render_sample(3, "TRAIN", 5, 64, 256, max_disparity=limit)
    assert float(scene.disparity.max()) > limit  # the scene's own reach the limit...
    assert float(limited.disparity.max()) <= limit  # ...which the limited one keeps
    # One factor for every surface: the left view sees the same surfaces, each disparity scaled alike.
    assert np.array_equal(limited.object_map, scene.object_map)
    ratio = limited.disparity / scene.disparity
    assert np.allclose(ratio, ratio.flat[0], rtol=1e-5)
    assert np.array_equal(limited.left, scene.left)  # the left view does not depend on the disparities


def test_max_disparity_leaves_a_scene_within_it_unchanged_and_must_be_positive(tmp_path):
    scene = render_sample(3, "TRAIN", 5, 64, 256)
    same = render_sample(3, "TRAIN", 5, 64, 256, max_disparity=1000.0)
    assert np.array_equal(same.disparity, scene.disparity) and np.array_equal(same.right, scene.right)
    with pytest.raises(UsageError, match="max_disparity must be positive, got 0"):
        generate(tmp_path / "set", train=1, test=0, height=16, width=32, max_disparity=0)
