"""Metrics on hand-made maps whose answers are known exactly: EPE, bad-N, D1 (3 px AND 5 %), bg / fg, All / Noc,
invalid ground truth, empty masks, NaN / inf predictions, the devkit's background interpolation, pooling."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from msfnet_caffe.metrics import (
    KittiAccumulator,
    MetricAccumulator,
    as_disparity_batch,
    bad_pixel_percentage,
    d1_percentage,
    end_point_error,
    interpolate_background,
    valid_ground_truth,
)

NAN, INF = math.nan, math.inf


def test_epe_and_bad_n_with_strict_thresholds():
    gt = np.full((2, 3), 10.0, np.float32)
    pred = gt + np.array([[0.0, 0.5, 1.0], [1.5, 2.0, -3.5]], np.float32)  # |e| = 0 .5 1 1.5 2 3.5
    (image,) = MetricAccumulator().update(pred, gt)
    region = image.metrics.all
    assert region.pixels == 6 and region.missing == 0 and region.density == 1.0
    assert region.epe == pytest.approx(8.5 / 6, abs=1e-15)
    # e == 1 is not bad-1, e == 2 not bad-2: the thresholds are strict ("> N px").
    assert region.bad == {1.0: 50.0, 2.0: pytest.approx(100 / 6), 3.0: pytest.approx(100 / 6)}
    assert end_point_error(pred, gt) == region.epe
    assert bad_pixel_percentage(pred, gt, 1.0) == 50.0
    assert bad_pixel_percentage(pred, gt, 0.25) == pytest.approx(500 / 6)


def test_invalid_ground_truth_nan_zero_negative_inf_and_max_disparity():
    gt = np.array([[NAN, 0.0, -1.0, INF, 5.0, 191.5, 192.0, 250.0]])
    pred = np.array([[1.0, 1.0, 1.0, 1.0, 6.0, 193.5, 100.0, 240.0]])
    np.testing.assert_array_equal(valid_ground_truth(gt)[0, 0], [0, 0, 0, 0, 1, 1, 0, 0])
    np.testing.assert_array_equal(valid_ground_truth(gt, max_disparity=None)[0, 0], [0, 0, 0, 0, 1, 1, 1, 1])
    default = MetricAccumulator().update(pred, gt)[0].metrics.all
    assert default.pixels == 2 and default.epe == 1.5  # errors 1 and 2 below 192
    full = MetricAccumulator(max_disparity=None).update(pred, gt)[0].metrics.all
    assert full.pixels == 4 and full.epe == (1 + 2 + 92 + 10) / 4
    assert MetricAccumulator(max_disparity=200).update(pred, gt)[0].metrics.all.pixels == 3
    extra = np.array([[1, 1, 1, 1, 0, 1, 1, 1]], bool)
    assert MetricAccumulator().update(pred, gt, valid=extra)[0].metrics.all.epe == 2.0


def test_d1_needs_both_more_than_3_px_and_more_than_5_percent():
    cases = [  # (gt, pred, outlier?)
        (100.0, 105.0, False),   # 5 px = exactly 5 %: not > 5 %
        (100.0, 105.5, True),    # 5.5 px > 3 and 5.5 % > 5 %
        (50.0, 53.0, False),     # exactly 3 px: not > 3 (6 %)
        (50.0, 53.5, True),      # 3.5 px, 7 %
        (80.0, 83.5, False),     # 3.5 px but 4.375 %
        (60.0, 63.0, False),     # exactly 3 px and exactly 5 %
        (60.0, 56.5, True),      # |-3.5| px, 5.83 %: the sign does not matter
        (20.0, 22.5, False),     # 12.5 % but only 2.5 px
        (200.0, 211.0, True),    # above Scene Flow's 192: D1 has no maximum by default
    ]
    gt = np.array([[c[0] for c in cases]], np.float32)
    pred = np.array([[c[1] for c in cases]], np.float32)
    expected = 100.0 * sum(c[2] for c in cases) / len(cases)
    assert d1_percentage(pred, gt) == pytest.approx(expected)
    region = MetricAccumulator(max_disparity=None).update(pred, gt)[0].metrics.all
    assert region.d1 == pytest.approx(expected) and region.pixels == len(cases)
    for gt_value, pred_value, outlier in cases:
        assert d1_percentage(np.array([[pred_value]]), np.array([[gt_value]])) == (100.0 if outlier else 0.0)


def test_background_foreground_split_by_obj_map():
    gt = np.array([[10.0, 10.0, 10.0, 10.0],
                   [50.0, 50.0, 50.0, 0.0]])
    pred = np.array([[10.0, 20.0, 10.0, 10.0],    # one bg outlier of 3 bg pixels
                     [50.0, 60.0, 40.0, 99.0]])   # two fg outliers of 3 valid fg pixels; (1, 3) invalid
    obj_map = np.array([[0, 0, 0, 2],
                        [1, 1, 1, 1]], np.uint8)
    metrics = MetricAccumulator().update(pred, gt, obj_map=obj_map)[0].metrics
    assert (metrics.bg.pixels, metrics.fg.pixels, metrics.all.pixels) == (3, 4, 7)
    assert metrics.bg.d1 == pytest.approx(100 / 3)
    assert metrics.fg.d1 == 50.0
    assert metrics.all.d1 == pytest.approx(300 / 7)
    row = metrics.as_row()
    assert row["d1_bg"] == metrics.bg.d1 and row["d1_fg"] == 50.0 and row["d1_all"] == metrics.all.d1
    assert list(row) == ["pixels", "missing", "density", "epe", "bad1", "bad2", "bad3", "d1_all", "d1_bg", "d1_fg"]


def test_empty_masks_give_nan_with_zero_count():
    accumulator = MetricAccumulator()
    empty = accumulator.summary().all
    assert empty.pixels == 0 and math.isnan(empty.epe) and math.isnan(empty.d1) and math.isnan(empty.density)
    assert all(math.isnan(v) for v in empty.bad.values())
    gt = np.array([[0.0, NAN], [-1.0, 300.0]])
    (image,) = accumulator.update(np.ones((2, 2)), gt, obj_map=np.zeros((2, 2)))
    for region in (image.metrics.all, image.metrics.bg, image.metrics.fg):
        assert region.pixels == 0 and math.isnan(region.epe) and math.isnan(region.d1)
    # A foreground-free image: fg is empty (NaN) while bg and all are defined.
    (image,) = accumulator.update(np.full((2, 2), 10.0), np.full((2, 2), 10.0), obj_map=np.zeros((2, 2)))
    assert image.metrics.fg.pixels == 0 and math.isnan(image.metrics.fg.d1)
    assert image.metrics.bg.d1 == 0.0 and image.metrics.all.epe == 0.0
    # Empty images neither count in the pooled nor in the per-image mean.
    assert accumulator.summary().all.pixels == 4 and accumulator.image_mean().all.epe == 0.0
    assert accumulator.image_mean().fg.pixels == 0 and math.isnan(accumulator.image_mean().fg.epe)
    assert math.isnan(end_point_error(np.ones((2, 2)), gt))


def test_nan_and_inf_predictions_are_missing_outliers_with_infinite_error():
    gt = np.array([[10.0, 10.0, 10.0, 10.0, 0.0]])
    pred = np.array([[NAN, INF, -INF, 10.0, NAN]])  # the last one is at invalid ground truth: ignored
    region = MetricAccumulator().update(pred, gt)[0].metrics.all
    assert region.pixels == 4 and region.missing == 3 and region.density == 0.25
    assert region.epe == INF
    assert region.bad == {1.0: 75.0, 2.0: 75.0, 3.0: 75.0} and region.d1 == 75.0
    assert MetricAccumulator().update(pred[:, 3:], gt[:, 3:])[0].metrics.all.epe == 0.0


def test_missing_predictions_interpolated_like_the_devkit():
    gt = np.array([[10.0, 10.0, 10.0, 10.0, 10.0, 10.0]])
    pred = np.array([[NAN, 10.0, NAN, NAN, 30.0, NAN]])  # → 10 10 10 10 30 30
    region = MetricAccumulator(interpolate_missing=True).update(pred, gt)[0].metrics.all
    assert region.missing == 4 and region.density == pytest.approx(2 / 6)  # density is of the original
    assert region.epe == pytest.approx(40 / 6) and region.d1 == pytest.approx(200 / 6)


def test_interpolate_background_is_the_devkits_rule():
    image = np.array([
        [NAN, NAN, NAN, NAN, NAN],    # before the first complete row: copied from it
        [NAN, 3.0, NAN, NAN, 5.0],    # left: first value; gap: min of both sides; right: last value
        [4.0, NAN, 2.0, NAN, NAN],
        [NAN, NAN, NAN, NAN, NAN],    # an interior empty row stays missing, as in the devkit
        [7.0, 8.0, 9.0, NAN, 1.0],
        [NAN, NAN, NAN, NAN, NAN],    # after the last: copied from it
    ])
    expected = np.array([
        [3.0, 3.0, 3.0, 3.0, 5.0],
        [3.0, 3.0, 3.0, 3.0, 5.0],
        [4.0, 2.0, 2.0, 2.0, 2.0],
        [NAN, NAN, NAN, NAN, NAN],
        [7.0, 8.0, 9.0, 1.0, 1.0],
        [7.0, 8.0, 9.0, 1.0, 1.0],
    ])
    np.testing.assert_array_equal(interpolate_background(image)[0], expected)
    np.testing.assert_array_equal(interpolate_background(np.full((2, 3), NAN)), np.full((1, 2, 3), NAN))
    batch = np.stack([image, np.ones_like(image)])[:, None]  # (N, 1, H, W)
    np.testing.assert_array_equal(interpolate_background(batch)[0], expected)


def test_pooling_differs_from_the_mean_of_images():
    accumulator = MetricAccumulator()
    accumulator.update(np.array([[20.0]]), np.array([[10.0]]), names="small")  # 1 pixel, outlier, e = 10
    accumulator.update(np.full((1, 3), 10.0), np.full((1, 3), 10.0), names="large")  # 3 pixels, exact
    assert [image.name for image in accumulator.images] == ["small", "large"]
    assert [image.metrics.all.d1 for image in accumulator.images] == [100.0, 0.0]
    pooled, mean = accumulator.summary().all, accumulator.image_mean().all
    assert pooled.d1 == 25.0 and mean.d1 == 50.0
    assert pooled.epe == 2.5 and mean.epe == 5.0
    assert pooled.pixels == mean.pixels == 4


def test_batches_torch_and_numpy_agree():
    generator = torch.Generator().manual_seed(7)
    gt = torch.rand(3, 1, 5, 6, generator=generator) * 100 + 1
    pred = gt + torch.randn(3, 1, 5, 6, generator=generator) * 6
    pred[0, 0, 0, 0] = math.nan
    from_torch = MetricAccumulator(interpolate_missing=True)
    images = from_torch.update(pred, gt)
    assert [image.name for image in images] == ["image_0", "image_1", "image_2"]
    from_numpy = MetricAccumulator(interpolate_missing=True)
    for k in range(3):
        from_numpy.update(pred[k, 0].numpy(), gt[k, 0].numpy())
    assert from_torch.summary() == from_numpy.summary()
    assert [i.metrics for i in from_torch.images] == [i.metrics for i in from_numpy.images]
    assert as_disparity_batch(pred.requires_grad_(), "pred").shape == (3, 5, 6)


def test_merge_equals_one_stream():
    rng = np.random.default_rng(3)
    gts = [rng.uniform(1, 100, (4, 5)) for _ in range(4)]
    preds = [gt + rng.normal(0, 5, gt.shape) for gt in gts]
    objects = [rng.integers(0, 3, (4, 5)) for _ in range(4)]
    whole, first, second = MetricAccumulator(), MetricAccumulator(), MetricAccumulator()
    for k in range(4):
        whole.update(preds[k], gts[k], obj_map=objects[k])
        (first if k < 2 else second).update(preds[k], gts[k], obj_map=objects[k])
    first.merge(second)
    merged, single = first.summary(), whole.summary()
    for name in ("all", "bg", "fg"):
        a, b = getattr(merged, name), getattr(single, name)
        assert (a.pixels, a.missing, a.bad, a.d1) == (b.pixels, b.missing, b.bad, b.d1)
        assert a.epe == pytest.approx(b.epe, rel=1e-15)
    assert len(first.images) == 4
    with pytest.raises(ValueError, match="different settings"):
        first.merge(MetricAccumulator(max_disparity=None))
    plain = MetricAccumulator()
    plain.update(preds[0], gts[0])
    with pytest.raises(ValueError, match="obj_map"):
        first.merge(plain)


def test_kitti_all_and_noc_with_devkit_interpolation():
    gt_occ = np.array([[10.0, 10.0, 10.0, 40.0]])
    gt_noc = np.array([[10.0, 10.0, 10.0, 0.0]])  # the last pixel is occluded
    pred = np.array([[10.0, NAN, 10.0, 10.0]])    # the hole is filled with 10 (min of neighbours)
    obj_map = np.array([[0, 0, 1, 1]])
    accumulator = KittiAccumulator()
    (image,) = accumulator.update(pred, gt_occ, gt_noc, obj_map=obj_map, names="000000_10")
    assert image.name == "000000_10"
    assert image.all.all.d1 == 25.0 and image.all.fg.d1 == 50.0 and image.all.bg.d1 == 0.0
    assert image.noc.all.d1 == 0.0 and image.noc.fg.pixels == 1 and image.noc.all.missing == 1
    row = accumulator.summary().as_row()
    assert row["all_d1_all"] == 25.0 and row["noc_d1_all"] == 0.0 and row["all_density"] == 0.75
    raw = KittiAccumulator(interpolate_missing=False)
    raw.update(pred, gt_occ, gt_noc, obj_map=obj_map)
    assert raw.summary().all.all.d1 == 50.0


@pytest.mark.parametrize("call, error, message", [
    (lambda: MetricAccumulator().update(np.ones((2, 3)), np.ones((2, 4))), ValueError, r"\(1, 2, 3\) vs \(1, 2, 4\)"),
    (lambda: MetricAccumulator().update(np.ones((1, 2, 2, 3)), np.ones((2, 3))), ValueError, r"pred: expected shape"),
    (lambda: MetricAccumulator().update([[1.0]], np.ones((1, 1))), TypeError, "pred: expected a torch.Tensor"),
    (lambda: MetricAccumulator().update(np.ones((1, 1), bool), np.ones((1, 1))), TypeError, "pred: .*dtype bool"),
    (lambda: MetricAccumulator().update(np.ones((1, 2)), np.ones((1, 2)), valid=np.ones((1, 2))), TypeError,
     "valid: expected a boolean mask"),
    (lambda: MetricAccumulator().update(np.ones((1, 2)), np.ones((1, 2)), valid=np.ones((1, 3), bool)), ValueError,
     "valid: shape"),
    (lambda: MetricAccumulator().update(np.ones((1, 2)), np.ones((1, 2)), obj_map=-np.ones((1, 2))), ValueError,
     "obj_map: values must be finite and >= 0"),
    (lambda: MetricAccumulator().update(np.ones((2, 1, 2)), np.ones((2, 1, 2)), names=["a"]), ValueError,
     "1 names for 2 images"),
    (lambda: MetricAccumulator(max_disparity=0), ValueError, "max_disparity must be a positive number"),
    (lambda: MetricAccumulator(thresholds=[1, 1]), ValueError, "thresholds must be distinct"),
])
def test_bad_arguments_raise_clear_errors(call, error, message):
    with pytest.raises(error, match=message):
        call()


def test_obj_map_for_some_images_only_is_an_error():
    accumulator = MetricAccumulator()
    accumulator.update(np.ones((1, 2)), np.ones((1, 2)), obj_map=np.zeros((1, 2)))
    with pytest.raises(ValueError, match="every image or for none"):
        accumulator.update(np.ones((1, 2)), np.ones((1, 2)))
    assert len(accumulator.images) == 1
