"""The field's disparity metrics: Scene Flow's EPE and bad-N, KITTI 2015's D1 (bg / fg / all, All / Noc).

Inputs are torch tensors (any device, any floating or integer dtype; gradients are not tracked) or numpy arrays.
Both are copied to float64 numpy arrays on the CPU, so the metrics of a float32 map do not depend on where it was
computed, and integer counts are exact. Accepted layouts, the same for the prediction, the ground truth, ``valid``
and ``obj_map`` of one call: ``(H, W)`` (one image), ``(N, H, W)`` or ``(N, 1, H, W)`` (N images, e.g. a Net's
output blob).

Ground truth convention. A ground-truth pixel is **valid** iff it is finite and > 0, and, when ``max_disparity`` is
not ``None``, < ``max_disparity``; and, when a boolean ``valid`` mask is given, that mask is true there. So both
encodings of a missing value are understood: NaN / inf (PFM, or a loader's choice) and 0 (KITTI's 16-bit PNG,
where 0 means "no ground truth" and a valid value is ``png / 256 >= 1/256``); negative values are invalid as in
the devkit (which stores missing values as -1). Scene Flow's usual mask is ``0 < gt < 192`` (``max_disparity=192``,
the default of :class:`MetricAccumulator`); ``max_disparity=None`` gives the full range (the paper's Scene Flow
screening allows disparities up to 300, and KITTI's devkit applies no maximum).

Prediction convention. A non-finite prediction (NaN, ±inf: e.g. a classical matcher's invalid pixel) at a valid
pixel is *missing*: its error is +inf, so it is an outlier of every bad-N and of D1, and it makes EPE +inf. The
alternative, ``interpolate_missing=True``, first fills missing values with the KITTI devkit's
``interpolateBackground`` (:func:`interpolate_background`), which is what the official evaluation does to every
submission; :class:`KittiAccumulator` does this by default. Either way ``missing`` counts the non-finite
predictions and ``density`` is the devkit's density, the fraction of valid pixels with a finite prediction.

Formulas, over the valid pixels P of a region (e = |d - gt|, computed in float64):

- EPE = Σ_P e / |P|
- bad-N = 100 · |{e > N}| / |P|  (percent; N = 1, 2, 3 by default; "> 3 px" of the paper is bad-3)
- D1 = 100 · |{e > 3 and e / gt > 0.05}| / |P|  (percent; the devkit's ABS_THRESH and REL_THRESH, both strict)

Regions: ``all`` (every valid pixel) and, with an ``obj_map``, ``bg`` (obj_map == 0) and ``fg`` (obj_map > 0),
KITTI's D1-bg / D1-fg / D1-all. An empty region has ``pixels == 0`` and NaN for every ratio (the devkit's text
files print 0 there, from ``errors / max(pixels, 1)``); nothing raises.

Pooling. :meth:`MetricAccumulator.summary` pools counts over all images (total outliers / total valid pixels), as
the KITTI devkit computes its leaderboard numbers; :meth:`MetricAccumulator.image_mean` averages per-image values
(over the images whose region is not empty), which is how Scene Flow EPE is usually reported (PSMNet, GwcNet
average per batch). Accumulators stream images (:meth:`MetricAccumulator.update`) and merge
(:meth:`MetricAccumulator.merge`), so an evaluation can be split across workers.
"""
from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

__all__ = [
    "BAD_THRESHOLDS",
    "D1_ABSOLUTE_THRESHOLD",
    "D1_RELATIVE_THRESHOLD",
    "SCENEFLOW_MAX_DISPARITY",
    "DisparityMetrics",
    "ErrorCounts",
    "ImageMetrics",
    "KittiAccumulator",
    "KittiImageMetrics",
    "KittiMetrics",
    "MetricAccumulator",
    "RegionMetrics",
    "as_disparity_batch",
    "bad_pixel_percentage",
    "d1_percentage",
    "end_point_error",
    "interpolate_background",
    "valid_ground_truth",
]

SCENEFLOW_MAX_DISPARITY = 192.0
BAD_THRESHOLDS = (1.0, 2.0, 3.0)
D1_ABSOLUTE_THRESHOLD = 3.0  # the devkit's ABS_THRESH (px)
D1_RELATIVE_THRESHOLD = 0.05  # the devkit's REL_THRESH (fraction of the true disparity)

def as_disparity_batch(value, name: str) -> np.ndarray:
    """``value`` as a float64 numpy array of shape (N, H, W).

    (H, W) → (1, H, W); (N, H, W) stays; (N, 1, H, W) → (N, H, W). Anything else is a ValueError naming ``name``
    and the shape; a non-numeric dtype (bool, complex, object) is a TypeError.
    """
    array = _as_numpy(value, name)
    if array.dtype.kind not in "fiu":
        raise TypeError(f"{name}: expected a real-valued disparity map, got dtype {array.dtype}")
    return _as_batch(array.astype(np.float64, copy=False), name)


def valid_ground_truth(gt, max_disparity: float | None = SCENEFLOW_MAX_DISPARITY, valid=None) -> np.ndarray:
    """The boolean (N, H, W) mask of valid ground truth: finite, > 0, < ``max_disparity`` (unless ``None``), and
    ``valid`` (a boolean mask of the same shape) where given."""
    gt = as_disparity_batch(gt, "gt")
    _check_max_disparity(max_disparity)
    with np.errstate(invalid="ignore"):
        mask = np.isfinite(gt) & (gt > 0)
        if max_disparity is not None:
            mask &= gt < max_disparity
    if valid is not None:
        mask &= _as_bool_batch(valid, "valid", gt.shape)
    return mask


def interpolate_background(disparity) -> np.ndarray:
    """The KITTI devkit's ``DisparityImage::interpolateBackground`` on every image: missing (non-finite) values
    are filled so that each prediction covers every pixel.

    Per row: a gap between two finite values takes the smaller of the two (the background side); the values left
    of the first finite value take it, those right of the last take that. Then per column: rows still missing above
    the first (below the last) finite row take its value. An interior row with no finite value at all stays
    missing, as in the devkit (which leaves -1 there); so does an image without a finite value.

    Input as :func:`as_disparity_batch`; returns float64 (N, H, W).
    """
    filled = as_disparity_batch(disparity, "disparity").copy()
    for image in filled:
        _fill_gaps_along_rows(image)
        _extrapolate_along_columns(image)
    return filled


def _fill_gaps_along_rows(image: np.ndarray) -> None:
    height, width = image.shape
    finite = np.isfinite(image)
    columns = np.broadcast_to(np.arange(width), image.shape)
    # Index of the nearest finite value at or left of / at or right of each pixel (-1 / width where there is none).
    left = np.maximum.accumulate(np.where(finite, columns, -1), axis=1)
    right = np.minimum.accumulate(np.where(finite, columns, width)[:, ::-1], axis=1)[:, ::-1]
    rows = np.arange(height)[:, None]
    left_value = image[rows, np.clip(left, 0, width - 1)]
    right_value = image[rows, np.clip(right, 0, width - 1)]
    has_left, has_right = left >= 0, right < width
    fill = np.where(has_left & has_right, np.minimum(left_value, right_value),
                    np.where(has_left, left_value, right_value))
    missing = ~finite & (has_left | has_right)
    image[missing] = fill[missing]


def _extrapolate_along_columns(image: np.ndarray) -> None:
    row_has_value = np.isfinite(image).any(axis=1)
    rows = np.flatnonzero(row_has_value)
    if rows.size == 0:
        return
    # After the row pass a row is either complete or empty, so the first and last complete rows extend outward.
    image[: rows[0]] = image[rows[0]]
    image[rows[-1] + 1:] = image[rows[-1]]


@dataclass(frozen=True)
class RegionMetrics:
    """Metrics of one region (all / bg / fg) of one image or of a pooled set.

    ``pixels``: valid ground-truth pixels; ``missing``: of those, non-finite predictions (before any
    interpolation); ``epe`` (px), ``bad`` ({threshold: percent}), ``d1`` (percent), ``density`` (fraction of
    pixels with a finite prediction). Ratios are NaN when ``pixels == 0``.
    """

    pixels: int
    missing: int
    epe: float
    bad: Mapping[float, float]
    d1: float
    density: float


@dataclass
class ErrorCounts:
    """Additive counts behind :class:`RegionMetrics`: pooled metrics are ratios of summed counts.

    ``error_sum`` is Σ e in float64 (+inf once a missing prediction is counted without interpolation); ``bad`` maps
    each threshold to its outlier count.
    """

    thresholds: tuple[float, ...]
    pixels: int = 0
    missing: int = 0
    error_sum: float = 0.0
    bad: dict[float, int] = field(default_factory=dict)
    d1_outliers: int = 0

    def __post_init__(self) -> None:
        for threshold in self.thresholds:
            self.bad.setdefault(threshold, 0)

    def add(self, other: ErrorCounts) -> None:
        if other.thresholds != self.thresholds:
            raise ValueError(f"cannot merge error counts with thresholds {other.thresholds} into {self.thresholds}")
        self.pixels += other.pixels
        self.missing += other.missing
        self.error_sum += other.error_sum
        for threshold in self.thresholds:
            self.bad[threshold] += other.bad[threshold]
        self.d1_outliers += other.d1_outliers

    def metrics(self) -> RegionMetrics:
        if self.pixels == 0:
            return RegionMetrics(0, 0, math.nan, {t: math.nan for t in self.thresholds}, math.nan, math.nan)
        return RegionMetrics(
            pixels=self.pixels,
            missing=self.missing,
            epe=self.error_sum / self.pixels,
            bad={t: 100.0 * self.bad[t] / self.pixels for t in self.thresholds},
            d1=100.0 * self.d1_outliers / self.pixels,
            density=(self.pixels - self.missing) / self.pixels,
        )


def _count_errors(errors: np.ndarray, gt: np.ndarray, missing: np.ndarray,
                  thresholds: tuple[float, ...]) -> ErrorCounts:
    """Counts over the given pixels (1-D arrays: errors with +inf for missing predictions, gt > 0, missing)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        d1 = (errors > D1_ABSOLUTE_THRESHOLD) & (errors / gt > D1_RELATIVE_THRESHOLD)
    return ErrorCounts(
        thresholds=thresholds,
        pixels=int(errors.size),
        missing=int(np.count_nonzero(missing)),
        error_sum=float(errors.sum()) if errors.size else 0.0,
        bad={t: int(np.count_nonzero(errors > t)) for t in thresholds},
        d1_outliers=int(np.count_nonzero(d1)),
    )


@dataclass(frozen=True)
class DisparityMetrics:
    """Metrics of all valid pixels and, where an obj_map was given, of background (obj_map == 0) and foreground
    (obj_map > 0)."""

    all: RegionMetrics
    bg: RegionMetrics | None = None
    fg: RegionMetrics | None = None

    def as_row(self) -> dict[str, float | int]:
        """Flat values for a CSV row / table: ``pixels, missing, density, epe, bad1, bad2, bad3, d1_all`` and, with
        bg / fg, ``d1_bg, d1_fg`` (the threshold keys are ``f"bad{t:g}"``)."""
        row: dict[str, float | int] = {
            "pixels": self.all.pixels,
            "missing": self.all.missing,
            "density": self.all.density,
            "epe": self.all.epe,
        }
        row.update({f"bad{t:g}": value for t, value in self.all.bad.items()})
        row["d1_all"] = self.all.d1
        if self.bg is not None and self.fg is not None:
            row["d1_bg"] = self.bg.d1
            row["d1_fg"] = self.fg.d1
        return row


@dataclass(frozen=True)
class ImageMetrics:
    """One image's metrics with its name (``image_<k>`` when :meth:`MetricAccumulator.update` got none)."""

    name: str
    metrics: DisparityMetrics


@dataclass
class _RegionTotals:
    all: ErrorCounts
    bg: ErrorCounts | None
    fg: ErrorCounts | None

    def metrics(self) -> DisparityMetrics:
        return DisparityMetrics(self.all.metrics(),
                                self.bg.metrics() if self.bg is not None else None,
                                self.fg.metrics() if self.fg is not None else None)


class MetricAccumulator:
    """Streams (prediction, ground truth) pairs and keeps per-image metrics and pooled counts.

    Args:
        max_disparity: valid ground truth is < this (Scene Flow's 192 by default); ``None``: the full range.
        thresholds: the N of bad-N, in px.
        interpolate_missing: fill non-finite predictions with :func:`interpolate_background` before measuring
            (the KITTI devkit's rule) instead of counting them as errors of +inf.

    Example::

        acc = MetricAccumulator()
        for left, right, gt in loader:
            acc.update(net(left=left, right=right)["disp"], gt)
        acc.summary().all.epe, acc.image_mean().all.epe, acc.images[0].metrics.all.bad[3.0]
    """

    def __init__(self, *, max_disparity: float | None = SCENEFLOW_MAX_DISPARITY,
                 thresholds: Iterable[float] = BAD_THRESHOLDS, interpolate_missing: bool = False) -> None:
        _check_max_disparity(max_disparity)
        self.max_disparity = max_disparity
        self.thresholds = _check_thresholds(thresholds)
        self.interpolate_missing = bool(interpolate_missing)
        self.images: list[ImageMetrics] = []
        self._totals = _RegionTotals(ErrorCounts(self.thresholds), None, None)
        self._with_objects: bool | None = None  # decided by the first update with at least one image

    def update(self, pred, gt, *, obj_map=None, valid=None,
               names: str | Sequence[str] | None = None) -> list[ImageMetrics]:
        """Adds N images (layouts as :func:`as_disparity_batch`); returns their per-image metrics.

        ``obj_map``: KITTI's object map (0 background, > 0 foreground; non-negative, finite), enables bg / fg; it
        must be given for every image or for none. ``valid``: an extra boolean mask of pixels to evaluate.
        ``names``: one name per image.
        """
        pred_batch = as_disparity_batch(pred, "pred")
        gt_batch = as_disparity_batch(gt, "gt")
        _check_same_shape(pred_batch, "pred", gt_batch, "gt")
        mask = valid_ground_truth(gt_batch, self.max_disparity, valid)
        objects = None if obj_map is None else _as_object_batch(obj_map, gt_batch.shape)
        image_names = _image_names(names, pred_batch.shape[0], len(self.images))
        if pred_batch.shape[0] and self._with_objects is None:
            self._with_objects = objects is not None
            if objects is not None:
                self._totals.bg = ErrorCounts(self.thresholds)
                self._totals.fg = ErrorCounts(self.thresholds)
        if pred_batch.shape[0] and self._with_objects != (objects is not None):
            have = "with" if self._with_objects else "without"
            raise ValueError(f"obj_map must be given for every image or for none: earlier images came {have} one")

        missing = ~np.isfinite(pred_batch)
        evaluated = interpolate_background(pred_batch) if self.interpolate_missing else pred_batch
        with np.errstate(invalid="ignore"):
            errors = np.where(np.isfinite(evaluated), np.abs(evaluated - gt_batch), np.inf)

        results = []
        for k, image_name in enumerate(image_names):
            regions = {"all": mask[k]}
            if objects is not None:
                regions["bg"] = mask[k] & (objects[k] == 0)
                regions["fg"] = mask[k] & (objects[k] > 0)
            counts = {key: _count_errors(errors[k][region], gt_batch[k][region], missing[k][region],
                                         self.thresholds) for key, region in regions.items()}
            totals = _RegionTotals(counts["all"], counts.get("bg"), counts.get("fg"))
            self._add_totals(totals)
            results.append(ImageMetrics(image_name, totals.metrics()))
        self.images.extend(results)
        return results

    def merge(self, other: MetricAccumulator) -> None:
        """Adds another accumulator's images and counts (same settings required)."""
        if (other.max_disparity, other.thresholds, other.interpolate_missing) != (
                self.max_disparity, self.thresholds, self.interpolate_missing):
            raise ValueError(
                "cannot merge accumulators with different settings: "
                f"max_disparity/thresholds/interpolate_missing {other.max_disparity}/{other.thresholds}/"
                f"{other.interpolate_missing} into {self.max_disparity}/{self.thresholds}/{self.interpolate_missing}")
        if other._with_objects is None:
            return
        if self._with_objects is None:
            self._with_objects = other._with_objects
            if other._with_objects:
                self._totals.bg = ErrorCounts(self.thresholds)
                self._totals.fg = ErrorCounts(self.thresholds)
        elif self._with_objects != other._with_objects:
            raise ValueError("cannot merge an accumulator with obj_map (bg / fg) and one without")
        self._add_totals(other._totals)
        self.images.extend(other.images)

    def summary(self) -> DisparityMetrics:
        """Pooled over every pixel of every image: Σ outliers / Σ valid pixels (the KITTI devkit's way)."""
        return self._totals.metrics()

    def image_mean(self) -> DisparityMetrics:
        """Per-image values averaged over the images whose region has valid pixels (``pixels``, ``missing``: sums;
        NaN where no image qualifies)."""
        regions = {"all": [image.metrics.all for image in self.images]}
        if self._with_objects:
            regions["bg"] = [image.metrics.bg for image in self.images]
            regions["fg"] = [image.metrics.fg for image in self.images]
        means = {key: _mean_region(values, self.thresholds) for key, values in regions.items()}
        return DisparityMetrics(means["all"], means.get("bg"), means.get("fg"))

    def _add_totals(self, totals: _RegionTotals) -> None:
        self._totals.all.add(totals.all)
        if totals.bg is not None:
            self._totals.bg.add(totals.bg)
            self._totals.fg.add(totals.fg)


def _mean_region(values: list[RegionMetrics], thresholds: tuple[float, ...]) -> RegionMetrics:
    counted = [v for v in values if v.pixels > 0]
    pixels = sum(v.pixels for v in counted)
    missing = sum(v.missing for v in counted)
    if not counted:
        return RegionMetrics(0, 0, math.nan, {t: math.nan for t in thresholds}, math.nan, math.nan)
    return RegionMetrics(
        pixels=pixels,
        missing=missing,
        epe=_mean([v.epe for v in counted]),
        bad={t: _mean([v.bad[t] for v in counted]) for t in thresholds},
        d1=_mean([v.d1 for v in counted]),
        density=_mean([v.density for v in counted]),
    )


def _mean(values: list[float]) -> float:
    return math.fsum(values) / len(values)  # +inf when an image's EPE is +inf (a missing prediction)


@dataclass(frozen=True)
class KittiImageMetrics:
    """One KITTI image: ``all`` against disp_occ_0 (All pixels), ``noc`` against disp_noc_0 (Non-occluded)."""

    name: str
    all: DisparityMetrics
    noc: DisparityMetrics


@dataclass(frozen=True)
class KittiMetrics:
    """Pooled KITTI 2015 metrics: the leaderboard's D1-bg / D1-fg / D1-all for All and for Noc."""

    all: DisparityMetrics
    noc: DisparityMetrics

    def as_row(self) -> dict[str, float | int]:
        """``all_<key>`` and ``noc_<key>`` for every key of :meth:`DisparityMetrics.as_row`."""
        row = {f"all_{key}": value for key, value in self.all.as_row().items()}
        row.update({f"noc_{key}": value for key, value in self.noc.as_row().items()})
        return row


class KittiAccumulator:
    """KITTI 2015 stereo evaluation as the official devkit (``evaluate_scene_flow.cpp``) does it.

    Each image is measured against both ground truths, disp_occ_0 ("All") and disp_noc_0 ("Noc"), with no maximum
    disparity and, by default, missing predictions filled by :func:`interpolate_background` first, as the devkit
    does with every submission. Summaries pool counts over all images like the devkit's ``stats_disp_*_0.txt``.
    """

    def __init__(self, *, thresholds: Iterable[float] = BAD_THRESHOLDS, interpolate_missing: bool = True) -> None:
        self.occ = MetricAccumulator(max_disparity=None, thresholds=thresholds,
                                     interpolate_missing=interpolate_missing)
        self.noc = MetricAccumulator(max_disparity=None, thresholds=thresholds,
                                     interpolate_missing=interpolate_missing)
        self.images: list[KittiImageMetrics] = []

    def update(self, pred, gt_occ, gt_noc, *, obj_map=None,
               names: str | Sequence[str] | None = None) -> list[KittiImageMetrics]:
        """Adds N images (layouts as :func:`as_disparity_batch`; ``obj_map`` as in
        :meth:`MetricAccumulator.update`)."""
        gt_noc_batch = as_disparity_batch(gt_noc, "gt_noc")
        _check_same_shape(as_disparity_batch(gt_occ, "gt_occ"), "gt_occ", gt_noc_batch, "gt_noc")
        names = _image_names(names, gt_noc_batch.shape[0], len(self.images))
        occ = self.occ.update(pred, gt_occ, obj_map=obj_map, names=names)
        noc = self.noc.update(pred, gt_noc, obj_map=obj_map, names=names)
        results = [KittiImageMetrics(o.name, o.metrics, n.metrics) for o, n in zip(occ, noc)]
        self.images.extend(results)
        return results

    def merge(self, other: KittiAccumulator) -> None:
        self.occ.merge(other.occ)
        self.noc.merge(other.noc)
        self.images.extend(other.images)

    def summary(self) -> KittiMetrics:
        return KittiMetrics(self.occ.summary(), self.noc.summary())


def end_point_error(pred, gt, *, max_disparity: float | None = SCENEFLOW_MAX_DISPARITY, valid=None) -> float:
    """EPE (px) pooled over all valid pixels of the given image(s); NaN without valid pixels."""
    return _pooled(pred, gt, max_disparity, valid, BAD_THRESHOLDS).epe


def bad_pixel_percentage(pred, gt, threshold: float = 3.0, *,
                         max_disparity: float | None = SCENEFLOW_MAX_DISPARITY, valid=None) -> float:
    """bad-N: 100 · |{e > threshold}| / |valid| over the given image(s)."""
    thresholds = _check_thresholds([threshold])
    return _pooled(pred, gt, max_disparity, valid, thresholds).bad[thresholds[0]]


def d1_percentage(pred, gt, *, max_disparity: float | None = None, valid=None) -> float:
    """KITTI's D1: 100 · |{e > 3 and e / gt > 0.05}| / |valid| over the given image(s) (no maximum by default)."""
    return _pooled(pred, gt, max_disparity, valid, BAD_THRESHOLDS).d1


def _pooled(pred, gt, max_disparity, valid, thresholds) -> RegionMetrics:
    accumulator = MetricAccumulator(max_disparity=max_disparity, thresholds=thresholds)
    accumulator.update(pred, gt, valid=valid)
    return accumulator.summary().all


def _as_numpy(value, name: str) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        tensor = value.detach()
        if tensor.is_floating_point():
            tensor = tensor.to("cpu", torch.float64)
        return tensor.cpu().numpy()
    if isinstance(value, np.ndarray):
        return value
    raise TypeError(f"{name}: expected a torch.Tensor or numpy.ndarray, got {type(value).__name__}")


def _as_batch(array: np.ndarray, name: str) -> np.ndarray:
    if array.ndim == 2:
        return array[None]
    if array.ndim == 3:
        return array
    if array.ndim == 4 and array.shape[1] == 1:
        return array[:, 0]
    raise ValueError(f"{name}: expected shape (H, W), (N, H, W) or (N, 1, H, W), got {tuple(array.shape)}")


def _as_bool_batch(value, name: str, shape: tuple[int, ...]) -> np.ndarray:
    array = _as_numpy(value, name)
    if array.dtype != np.bool_:
        raise TypeError(f"{name}: expected a boolean mask, got dtype {array.dtype}")
    batch = _as_batch(array, name)
    if batch.shape != shape:
        raise ValueError(f"{name}: shape {tuple(array.shape)} does not match the disparity maps' {shape} (N, H, W)")
    return batch


def _as_object_batch(value, shape: tuple[int, ...]) -> np.ndarray:
    objects = as_disparity_batch(value, "obj_map")
    if objects.shape != shape:
        raise ValueError(f"obj_map: shape {objects.shape} does not match the disparity maps' {shape} (N, H, W)")
    if not np.isfinite(objects).all() or (objects < 0).any():
        raise ValueError("obj_map: values must be finite and >= 0 (0 background, > 0 foreground)")
    return objects


def _check_same_shape(a: np.ndarray, a_name: str, b: np.ndarray, b_name: str) -> None:
    if a.shape != b.shape:
        raise ValueError(f"{a_name} and {b_name} differ in shape: {a.shape} vs {b.shape} (as N, H, W)")


def _check_max_disparity(max_disparity: float | None) -> None:
    if max_disparity is None:
        return
    if isinstance(max_disparity, bool) or not isinstance(max_disparity, (int, float)) or not max_disparity > 0:
        raise ValueError(f"max_disparity must be a positive number or None (full range), got {max_disparity!r}")


def _check_thresholds(thresholds: Iterable[float]) -> tuple[float, ...]:
    values = tuple(float(t) for t in thresholds)
    if not values or any(not (math.isfinite(t) and t >= 0) for t in values) or len(set(values)) != len(values):
        raise ValueError(f"thresholds must be distinct finite numbers >= 0, got {values}")
    return values


def _image_names(names: str | Sequence[str] | None, count: int, offset: int) -> list[str]:
    if names is None:
        return [f"image_{offset + k}" for k in range(count)]
    listed = [names] if isinstance(names, str) else list(names)
    if len(listed) != count:
        raise ValueError(f"names: got {len(listed)} names for {count} images")
    return listed
