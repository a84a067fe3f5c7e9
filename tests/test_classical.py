"""OpenCV's SGBM and BM baselines on synthetic pairs with known disparity: a shifted random texture and a two-plane
scene with an occluding foreground; input layouts, NaN for rejected pixels, and argument errors."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from msfnet_caffe.classical import (
    CLASSICAL_METHODS,
    BMConfig,
    SGBMConfig,
    SGBMMode,
    bm_disparity,
    classical_disparity,
    num_disparities_for,
    sgbm_disparity,
)
from msfnet_caffe.metrics import MetricAccumulator

HEIGHT, WIDTH, MAX_DISPARITY = 64, 176, 32


def texture(rng: np.random.Generator, height: int, width: int, channels: int = 3) -> np.ndarray:
    """Smoothed uniform noise, uint8 (H, W, C): every pixel is locally distinctive."""
    noise = rng.random((height, width, channels)).astype(np.float32)
    blurred = cv2.GaussianBlur(noise, (0, 0), 1.0).reshape(height, width, channels)
    blurred = (blurred - blurred.min()) / (blurred.max() - blurred.min())
    return np.rint(blurred * 255).astype(np.uint8)


def shifted_pair(disparity: int, seed: int = 0):
    """left(x) = right(x - d): one fronto-parallel plane at integer disparity d."""
    base = texture(np.random.default_rng(seed), HEIGHT, WIDTH + disparity)
    return base[:, :WIDTH].copy(), base[:, disparity:WIDTH + disparity].copy()


def two_plane_scene(d_background: int = 6, d_foreground: int = 18, seed: int = 1):
    """A textured background plane and a textured rectangle in front of it (each surface has its own texture, fixed
    in left-image coordinates). Returns left, right, ground truth, and the non-occluded mask."""
    rng = np.random.default_rng(seed)
    background = texture(rng, HEIGHT, WIDTH + d_foreground)
    foreground = texture(rng, HEIGHT, WIDTH + d_foreground)
    y0, y1, x0, x1 = 16, 48, 80, 136
    left = background[:, :WIDTH].copy()
    left[y0:y1, x0:x1] = foreground[y0:y1, x0:x1]
    right = np.empty_like(left)
    columns = np.arange(WIDTH)
    for y in range(HEIGHT):
        right[y] = background[y, columns + d_background]
        if y0 <= y < y1:
            front = (columns + d_foreground >= x0) & (columns + d_foreground < x1)
            right[y, front] = foreground[y, columns[front] + d_foreground]
    gt = np.full((HEIGHT, WIDTH), float(d_background), np.float32)
    gt[y0:y1, x0:x1] = d_foreground
    # Background seen by the left camera but hidden behind the rectangle in the right one.
    occluded = np.zeros((HEIGHT, WIDTH), bool)
    occluded[y0:y1, x0 - (d_foreground - d_background):x0] = True
    return left, right, gt, ~occluded


def interior(margin: int = 4) -> np.ndarray:
    """Pixels with a full search range (x >= the searched disparities) and away from the top / bottom / right."""
    mask = np.zeros((HEIGHT, WIDTH), bool)
    mask[margin:HEIGHT - margin, num_disparities_for(MAX_DISPARITY):WIDTH - margin] = True
    return mask


def measured(disparity: np.ndarray, gt: np.ndarray, mask: np.ndarray):
    """Metrics over the matched (finite) pixels of the mask, and the fraction of the mask that was matched."""
    matched = mask & np.isfinite(disparity)
    metrics = MetricAccumulator(max_disparity=None).update(disparity, gt, valid=matched)[0].metrics.all
    return metrics, matched.sum() / mask.sum()


@pytest.mark.parametrize("disparity", [5, 13])
def test_sgbm_recovers_a_shifted_texture(disparity):
    left, right = shifted_pair(disparity)
    result = sgbm_disparity(left, right, SGBMConfig(max_disparity=MAX_DISPARITY))
    assert result.dtype == np.float32 and result.shape == (HEIGHT, WIDTH)
    metrics, density = measured(result, np.full((HEIGHT, WIDTH), disparity, np.float32), interior())
    assert density > 0.9
    assert metrics.epe < 0.25 and metrics.bad[1.0] < 2.0


@pytest.mark.parametrize("disparity", [7.5, 10.25])
def test_sgbm_finds_sub_pixel_disparities(disparity):
    base = texture(np.random.default_rng(2), HEIGHT, WIDTH + 40)
    right = base[:, 20:20 + WIDTH].copy()
    columns, rows = np.meshgrid(np.arange(WIDTH, dtype=np.float32), np.arange(HEIGHT, dtype=np.float32))
    left = cv2.remap(base, columns + 20 - disparity, rows, cv2.INTER_CUBIC)  # left(x) = right(x - d)
    result = sgbm_disparity(left, right, SGBMConfig(max_disparity=MAX_DISPARITY))
    metrics, density = measured(result, np.full((HEIGHT, WIDTH), disparity, np.float32), interior())
    assert density > 0.9
    assert metrics.epe < 0.25 and metrics.bad[1.0] < 2.0  # rounding to whole pixels alone gives EPE >= 0.25


def test_sgbm_on_a_two_plane_scene_with_occlusion():
    left, right, gt, non_occluded = two_plane_scene()
    result = sgbm_disparity(left, right, SGBMConfig(max_disparity=MAX_DISPARITY))
    metrics, density = measured(result, gt, interior() & non_occluded)
    assert density > 0.85
    assert metrics.epe < 0.5 and metrics.bad[3.0] < 3.0  # an off-by-one map would have EPE ~1
    # Both planes are found where they are: the median in each surface's core is its disparity.
    assert np.nanmedian(result[20:44, 90:130]) == pytest.approx(18, abs=0.5)
    assert np.nanmedian(result[4:12, 40:170]) == pytest.approx(6, abs=0.5)
    # The occluded strip has no correct match: most of it is rejected (NaN) by the left-right check.
    assert np.isnan(result[20:44, 70:78]).mean() > 0.5


def test_bm_recovers_a_shifted_texture_on_grey():
    left, right = shifted_pair(9)
    result = bm_disparity(left, right, BMConfig(max_disparity=MAX_DISPARITY))
    metrics, density = measured(result, np.full((HEIGHT, WIDTH), 9, np.float32), interior(margin=8))
    assert density > 0.5
    assert metrics.epe < 0.5


def test_rejected_pixels_are_nan_and_the_left_band_has_no_match():
    left, right = shifted_pair(9)
    result = sgbm_disparity(left, right, SGBMConfig(max_disparity=MAX_DISPARITY))
    finite = result[np.isfinite(result)]
    assert finite.min() >= 0 and finite.max() < num_disparities_for(MAX_DISPARITY)
    assert np.isnan(result[:, :MAX_DISPARITY - 1]).mean() > 0.9
    np.testing.assert_array_equal(finite * 16, np.rint(finite * 16))  # OpenCV's 1/16 px steps


def test_input_layouts_give_identical_results():
    left, right = shifted_pair(7)
    config = SGBMConfig(max_disparity=MAX_DISPARITY, mode=SGBMMode.SGBM_3WAY)
    reference = sgbm_disparity(left, right, config)
    as_float = sgbm_disparity(left.astype(np.float32) / 255, right.astype(np.float64) / 255, config)
    as_torch = sgbm_disparity(torch.from_numpy(left).permute(2, 0, 1),
                              torch.from_numpy(right).permute(2, 0, 1)[None], config)
    np.testing.assert_array_equal(as_float, reference)
    np.testing.assert_array_equal(as_torch, reference)
    grey = sgbm_disparity(left[..., 0], right[..., 0], config)
    np.testing.assert_array_equal(grey, sgbm_disparity(left[..., :1], right[..., :1], config))


def test_bm_grey_conversion_follows_the_channel_order():
    left, right = shifted_pair(7)
    config = BMConfig(max_disparity=MAX_DISPARITY)
    rgb = bm_disparity(left, right, config)
    np.testing.assert_array_equal(bm_disparity(left[..., ::-1], right[..., ::-1], config, bgr=True), rgb)
    assert not np.array_equal(bm_disparity(left[..., ::-1], right[..., ::-1], config), rgb, equal_nan=True)


def test_classical_dispatch_and_num_disparities():
    assert sorted(CLASSICAL_METHODS) == ["bm", "sgbm"]
    left, right = shifted_pair(5)
    np.testing.assert_array_equal(classical_disparity("sgbm", left, right, max_disparity=MAX_DISPARITY),
                                  sgbm_disparity(left, right, SGBMConfig(max_disparity=MAX_DISPARITY)))
    assert [num_disparities_for(d) for d in (1, 16, 17, 190, 192, 193)] == [16, 16, 32, 192, 192, 208]
    assert SGBMConfig().penalties(3) == (600, 2400)


@pytest.mark.parametrize("call, error, message", [
    (lambda: classical_disparity("sgm", np.zeros((8, 64), np.uint8), np.zeros((8, 64), np.uint8)), ValueError,
     "unknown classical method 'sgm'"),
    (lambda: sgbm_disparity(np.zeros((8, 64), np.uint8), np.zeros((8, 65), np.uint8), SGBMConfig(max_disparity=16)),
     ValueError, "left and right images differ"),
    (lambda: sgbm_disparity(np.zeros((8, 32), np.uint8), np.zeros((8, 32), np.uint8), SGBMConfig(max_disparity=32)),
     ValueError, "width 32 must exceed the 32 disparities"),
    (lambda: sgbm_disparity(np.full((8, 64), 2.0), np.zeros((8, 64)), SGBMConfig(max_disparity=16)), ValueError,
     r"left: floating-point images must be in \[0, 1\]"),
    (lambda: SGBMConfig(block_size=4), ValueError, "block_size must be odd"),
    (lambda: SGBMConfig(max_disparity=0), ValueError, "max_disparity must be a positive integer"),
    (lambda: SGBMConfig(mode=9), ValueError, "SGBMMode"),
    (lambda: BMConfig(block_size=3), ValueError, r"BM block_size must be odd and in \[5, 255\]"),
    (lambda: BMConfig(uniqueness_ratio=-1), ValueError, "BMConfig.uniqueness_ratio must be >= 0"),
])
def test_bad_arguments(call, error, message):
    with pytest.raises(error, match=message):
        call()
