"""Pictures of disparity maps in the KITTI devkit's colours, and figures like the paper's Fig. 4 (left image,
disparity prediction, error map, side by side), with OpenCV only.

- :func:`disparity_to_color`: the devkit's false-colour map (``DisparityImage::writeFalseColors``, the same map as
  the MATLAB ``disp_to_color``): 8 colours black, blue, red, magenta, green, cyan, yellow, white at
  d / max = 0, .114, .299, .413, .587, .701, .886, 1, linear in between.
- :func:`error_to_color`: the devkit's error image (``DisparityImage::errorImage`` with ``log_colors``, as written
  to ``errors_disp_img_0``): each pixel's normalised error n = min(e / 3, e / (0.05·gt)) = min(e / 3, 20·e / gt)
  picks one of 10 colours (:data:`ERROR_COLOR_BINS`, blue for n < 1/16 up to dark red for n >= 16; n > 1 is a D1
  outlier), halved where only the All ground truth is valid (occluded), each valid pixel painted as a 3×3 block.
- :func:`figure_panels`, :func:`compose_figure`, :func:`write_figure`, :func:`write_image`: the figure, written
  atomically (a temporary file in the destination folder, then ``os.replace``).

Colour images here are ``uint8`` (H, W, 3) in **RGB** order; :func:`write_image` converts to OpenCV's BGR.
Disparity inputs follow :func:`msfnet_caffe.metrics.as_disparity_batch` (one image: (H, W), (1, H, W) or
(1, 1, H, W); torch or numpy). Ground truth is valid where finite and > 0 (the metrics' convention, which
covers KITTI's 0 = missing).
"""
from __future__ import annotations

import os
from collections.abc import Sequence

import cv2
import numpy as np
import torch

from msfnet_caffe.files.atomic import write_atomically
from msfnet_caffe.metrics import as_disparity_batch, valid_ground_truth

__all__ = [
    "DISPARITY_COLOR_MAP",
    "ERROR_COLOR_BINS",
    "FIG4_LABELS",
    "as_uint8_image",
    "compose_figure",
    "disparity_to_color",
    "error_to_color",
    "figure_panels",
    "write_figure",
    "write_image",
]

# (r, g, b in 0/1, weight of the segment that starts at this colour): the devkit's ``map[8][4]``.
DISPARITY_COLOR_MAP = (
    (0, 0, 0, 114), (0, 0, 1, 185), (1, 0, 0, 114), (1, 0, 1, 174),
    (0, 1, 0, 114), (0, 1, 1, 185), (1, 1, 0, 114), (1, 1, 1, 0),
)

# (lower, upper, r, g, b): the devkit's ``LC[10][5]`` (log_colormap.h); a pixel with lower <= n < upper gets the
# colour. The devkit's last upper bound is 1e9; here it is +inf, so a missing prediction (n = inf) is dark red too.
ERROR_COLOR_BINS = (
    (0.0, 0.0625, 49, 54, 149),
    (0.0625, 0.125, 69, 117, 180),
    (0.125, 0.25, 116, 173, 209),
    (0.25, 0.5, 171, 217, 233),
    (0.5, 1.0, 224, 243, 248),
    (1.0, 2.0, 254, 224, 144),
    (2.0, 4.0, 253, 174, 97),
    (4.0, 8.0, 244, 109, 67),
    (8.0, 16.0, 215, 48, 39),
    (16.0, float("inf"), 165, 0, 38),
)

FIG4_LABELS = ("left image", "disparity prediction", "error map")


def _single_image(disparity, name: str) -> np.ndarray:
    batch = as_disparity_batch(disparity, name)
    if batch.shape[0] != 1:
        raise ValueError(f"{name}: expected one disparity map, got a batch of {batch.shape[0]}")
    return batch[0]


def _devkit_color_tables() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The devkit's float32 ``cumsum`` and ``weights`` (computed in its order, so bin edges match bit for bit)."""
    table = np.asarray(DISPARITY_COLOR_MAP, dtype=np.float32)
    total = np.float32(0)
    for weight in table[:, 3]:
        total = np.float32(total + weight)
    weights = np.empty(7, np.float32)
    cumsum = np.zeros(8, np.float32)
    for i in range(7):
        weights[i] = np.float32(total / table[i, 3])
        cumsum[i + 1] = np.float32(cumsum[i] + np.float32(table[i, 3] / total))
    return table[:, :3], cumsum, weights


def disparity_to_color(disparity, max_disparity: float | None = None) -> np.ndarray:
    """The KITTI devkit's disparity colour map; returns uint8 (H, W, 3) RGB.

    v = clamp(d / max_disparity, 0, 1); with c_i the cumulative segment weights (0, .114, ... 1) and colours
    m_i of :data:`DISPARITY_COLOR_MAP`, for c_i <= v < c_{i+1}: w = 1 - (v - c_i) / (c_{i+1} - c_i),
    rgb = trunc(255 · (w·m_i + (1 - w)·m_{i+1})), in the devkit's float32 steps (identical bytes).

    ``max_disparity`` None: the devkit's default, max(largest finite value, 1) (the devkit's evaluation passes
    the ground truth's maximum). Where the devkit is undefined this defines: v = 1 (d >= max) is exactly white (the
    devkit reads past its table there), NaN is black like a missing value (negative), +inf white.
    """
    values = _single_image(disparity, "disparity").astype(np.float32)
    if max_disparity is None:
        finite = values[np.isfinite(values)]
        max_disparity = max(float(finite.max()) if finite.size else -1.0, 1.0)
    elif not (isinstance(max_disparity, (int, float)) and np.isfinite(max_disparity) and max_disparity > 0):
        raise ValueError(f"max_disparity must be a positive finite number or None, got {max_disparity!r}")
    colors, cumsum, weights = _devkit_color_tables()
    with np.errstate(invalid="ignore"):
        v = np.minimum(np.maximum(values / np.float32(max_disparity), np.float32(0)), np.float32(1))
    v = np.where(np.isnan(v), np.float32(0), v)
    # Bin i: the first i < 7 with v < cumsum[i + 1]; the devkit's loop ends with i = 7 (past its table) at v == 1.
    bins = np.searchsorted(cumsum[1:], v, side="right")
    at_end = bins == 7
    bins = np.minimum(bins, 6)
    product = ((v - cumsum[bins]).astype(np.float32) * weights[bins]).astype(np.float32)
    w = (1.0 - product.astype(np.float64)).astype(np.float32)
    rgb = ((w[..., None] * colors[bins]).astype(np.float64)
           + (1.0 - w.astype(np.float64))[..., None] * colors[bins + 1]) * 255.0
    rgb[at_end] = colors[7] * 255.0
    return np.clip(rgb, 0, 255).astype(np.uint8)  # trunc, as the devkit's (uint8_t) cast


def error_to_color(disparity, gt, gt_noc=None, *, log_colors: bool = True) -> np.ndarray:
    """The KITTI devkit's disparity error image; returns uint8 (H, W, 3) RGB.

    Args:
        disparity: the prediction (the devkit passes its background-interpolated one,
            :func:`msfnet_caffe.metrics.interpolate_background`).
        gt: ground truth of all pixels (KITTI's disp_occ_0); only its valid pixels are coloured.
        gt_noc: non-occluded ground truth (disp_noc_0); pixels valid in ``gt`` but not here are shown darker.
            None: every valid pixel counts as non-occluded.
        log_colors: the devkit's log colours (:data:`ERROR_COLOR_BINS` by n = min(e / 3, 20·e / gt)); False: its
            other scheme, grey trunc(255·min(e, 5) / 5), red only (green = blue = 0) where occluded.

    As the devkit: errors in float32, occluded log colours are trunc(c / 2), only pixels not on the image border
    are painted and each paints its 3×3 neighbourhood, later pixels (raster order) over earlier ones; uncovered
    pixels are black. A missing (non-finite) prediction counts as an infinite error.
    """
    pred = _single_image(disparity, "disparity").astype(np.float32)
    truth_64 = _single_image(gt, "gt")
    if pred.shape != truth_64.shape:
        raise ValueError(f"disparity and gt differ in shape: {pred.shape} vs {truth_64.shape}")
    truth = truth_64.astype(np.float32)
    valid = valid_ground_truth(truth_64, max_disparity=None)[0]
    if gt_noc is None:
        occluded = np.zeros_like(valid)
    else:
        noc_64 = _single_image(gt_noc, "gt_noc")
        if noc_64.shape != truth.shape:
            raise ValueError(f"gt_noc and gt differ in shape: {noc_64.shape} vs {truth.shape}")
        occluded = ~valid_ground_truth(noc_64, max_disparity=None)[0]
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        error = np.abs(pred - truth)
        error = np.where(np.isnan(error), np.float32(np.inf), error)
        colors = _log_colors(error, truth, occluded) if log_colors else _linear_colors(error, occluded)
    return _paint_blocks(colors, valid)


def _log_colors(error: np.ndarray, truth: np.ndarray, occluded: np.ndarray) -> np.ndarray:
    normalised = np.minimum(error.astype(np.float64) / 3.0,
                            20.0 * error.astype(np.float64) / np.abs(truth).astype(np.float64)).astype(np.float32)
    normalised = np.where(np.isnan(normalised), np.float32(np.inf), normalised)
    table = np.asarray([row[2:] for row in ERROR_COLOR_BINS], dtype=np.uint8)
    lower = np.asarray([row[0] for row in ERROR_COLOR_BINS], dtype=np.float32)
    colors = table[np.searchsorted(lower, normalised, side="right") - 1]
    colors[occluded] = (colors[occluded] * 0.5).astype(np.uint8)
    return colors


def _linear_colors(error: np.ndarray, occluded: np.ndarray) -> np.ndarray:
    level = (np.minimum(error, np.float32(5.0)).astype(np.float64) / 5.0 * 255.0).astype(np.uint8)
    colors = np.repeat(level[..., None], 3, axis=2)
    colors[occluded, 1:] = 0
    return colors


def _paint_blocks(colors: np.ndarray, valid: np.ndarray) -> np.ndarray:
    height, width = valid.shape
    image = np.zeros((height, width, 3), np.uint8)
    centres = valid.copy()
    centres[[0, -1], :] = False
    centres[:, [0, -1]] = False
    # Pixel (y, x) ends with the colour of the last centre (y + a, x + b) in raster order that covers it:
    # apply the nine offsets in increasing raster order of the centre.
    for a in (-1, 0, 1):
        for b in (-1, 0, 1):
            ys, xs = slice(max(0, -a), height - max(0, a)), slice(max(0, -b), width - max(0, b))
            cys, cxs = slice(max(0, a), height + min(0, a)), slice(max(0, b), width + min(0, b))
            covered = centres[cys, cxs]
            target = image[ys, xs]
            target[covered] = colors[cys, cxs][covered]
    return image


def as_uint8_image(image, name: str = "image") -> np.ndarray:
    """A picture as uint8 (H, W, C), C = 1 or 3, channel order kept.

    numpy: (H, W) or (H, W, C) (OpenCV's layout); torch: (H, W), (C, H, W) or (1, C, H, W) (PyTorch's layout).
    uint8 is taken as is; floating point must be finite and in [0, 1] and becomes round(255·x). Anything else is a
    TypeError / ValueError naming ``name``, its shape and dtype.
    """
    if isinstance(image, torch.Tensor):
        tensor = image.detach().cpu()
        if tensor.dim() == 4 and tensor.shape[0] == 1:
            tensor = tensor[0]
        if tensor.dim() == 3:
            tensor = tensor.permute(1, 2, 0)
        elif tensor.dim() != 2:
            raise ValueError(f"{name}: expected a tensor of shape (H, W), (C, H, W) or (1, C, H, W), "
                             f"got {tuple(image.shape)}")
        array = tensor.numpy()
    elif isinstance(image, np.ndarray):
        array = image
    else:
        raise TypeError(f"{name}: expected a numpy.ndarray or torch.Tensor, got {type(image).__name__}")
    if array.ndim == 2:
        array = array[..., None]
    if array.ndim != 3 or array.shape[2] not in (1, 3) or array.shape[0] == 0 or array.shape[1] == 0:
        raise ValueError(f"{name}: expected a grey or 3-channel image, got shape {tuple(image.shape)}")
    if array.dtype == np.uint8:
        return np.ascontiguousarray(array)
    if array.dtype.kind != "f":
        raise TypeError(f"{name}: expected uint8 or floating point in [0, 1], got dtype {array.dtype}")
    finite = np.isfinite(array)
    if not finite.all():
        raise ValueError(f"{name}: floating-point images must be finite, got {int((~finite).sum())} NaN/inf values")
    if array.min() < 0 or array.max() > 1:
        raise ValueError(f"{name}: floating-point images must be in [0, 1] (uint8 for 0..255), "
                         f"got values in [{float(array.min()):g}, {float(array.max()):g}]")
    return np.rint(array.astype(np.float64) * 255.0).astype(np.uint8)


def _as_rgb(image, name: str) -> np.ndarray:
    array = as_uint8_image(image, name)
    return np.repeat(array, 3, axis=2) if array.shape[2] == 1 else array


def figure_panels(left, disparity, gt=None, gt_noc=None, *, max_disparity: float | None = None) -> list[np.ndarray]:
    """One row of Fig. 4: [left image, colour-mapped disparity, error map] (the error map only with ``gt``).

    ``left``: as :func:`as_uint8_image` (RGB or grey). ``max_disparity`` None: the largest valid ground-truth
    value when ``gt`` is given (as the devkit's result images), else the devkit's default (:func:`disparity_to_color`).
    """
    left_rgb = _as_rgb(left, "left")
    pred = _single_image(disparity, "disparity")
    if left_rgb.shape[:2] != pred.shape:
        raise ValueError(f"left image {left_rgb.shape[:2]} and disparity {pred.shape} differ in size")
    if max_disparity is None and gt is not None:
        truth = _single_image(gt, "gt")
        valid = valid_ground_truth(truth, max_disparity=None)[0]
        max_disparity = max(float(truth[valid].max()), 1.0) if valid.any() else None
    panels = [left_rgb, disparity_to_color(pred, max_disparity)]
    if gt is not None:
        panels.append(error_to_color(pred, gt, gt_noc))
    return panels


def compose_figure(rows: Sequence[Sequence[np.ndarray]], *, labels: Sequence[str] | None = None,
                   gap: int = 4) -> np.ndarray:
    """Panels side by side within a row, rows stacked, ``gap`` white pixels between, optional column labels on a
    header line; returns uint8 RGB. The panels of a row must share their height; shorter rows are padded white."""
    if not rows or any(not row for row in rows):
        raise ValueError("compose_figure: needs at least one row, each with at least one panel")
    if gap < 0:
        raise ValueError(f"compose_figure: gap must be >= 0, got {gap}")
    white = 255
    rgb_rows = [[_as_rgb(panel, f"rows[{r}][{c}]") for c, panel in enumerate(row)] for r, row in enumerate(rows)]
    strips = []
    for r, panels in enumerate(rgb_rows):
        heights = [panel.shape[0] for panel in panels]
        if len(set(heights)) != 1:
            raise ValueError(f"compose_figure: row {r} mixes panel heights {heights}")
        spacer = np.full((heights[0], gap, 3), white, np.uint8)
        pieces = [piece for panel in panels for piece in (panel, spacer)][:-1]
        strips.append(np.concatenate(pieces, axis=1))
    if labels is not None:
        strips.insert(0, _label_strip([panel.shape[1] for panel in rgb_rows[0]], labels, gap))
    width = max(strip.shape[1] for strip in strips)
    padded = []
    for k, strip in enumerate(strips):
        if k:
            padded.append(np.full((gap, width, 3), white, np.uint8))
        padded.append(np.pad(strip, ((0, 0), (0, width - strip.shape[1]), (0, 0)), constant_values=white))
    return np.concatenate(padded, axis=0)


def _label_strip(widths: list[int], labels: Sequence[str], gap: int) -> np.ndarray:
    if len(labels) > len(widths):
        raise ValueError(f"compose_figure: {len(labels)} labels for {len(widths)} panels in the first row")
    font, scale, thickness = cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1
    height = max(cv2.getTextSize(text, font, scale, thickness)[0][1] for text in labels) + 10 if labels else 0
    strip = np.full((height, sum(widths) + gap * (len(widths) - 1), 3), 255, np.uint8)
    x = 0
    for text, width in zip(labels, widths):
        (text_width, text_height), _ = cv2.getTextSize(text, font, scale, thickness)
        origin = (x + max(0, (width - text_width) // 2), (height + text_height) // 2)
        cv2.putText(strip, text, origin, font, scale, (0, 0, 0), thickness, cv2.LINE_AA)
        x += width + gap
    return strip


def write_image(path, image) -> None:
    """Writes a uint8 RGB (H, W, 3) or grey (H, W) / (H, W, 1) picture; the format follows the file extension
    (``.png``, ``.jpg`` ...). Atomic: a temporary file in the same folder is renamed over ``path``."""
    path = os.fspath(path)
    array = np.asarray(image)
    if array.dtype != np.uint8 or not (array.ndim == 2 or (array.ndim == 3 and array.shape[2] in (1, 3))):
        raise ValueError(f"{path}: expected a uint8 (H, W), (H, W, 1) or (H, W, 3) image, "
                         f"got {array.dtype} {tuple(array.shape)}")
    if array.ndim == 3 and array.shape[2] == 3:
        array = cv2.cvtColor(array, cv2.COLOR_RGB2BGR)
    extension = os.path.splitext(path)[1]
    try:
        ok, encoded = cv2.imencode(extension, array)
    except cv2.error as error:
        raise ValueError(f"{path}: OpenCV cannot write this format ({extension or 'no extension'}): {error}") from None
    if not ok:
        raise ValueError(f"{path}: OpenCV failed to encode the image as {extension}")
    write_atomically(path, encoded.tobytes())


def write_figure(path, rows: Sequence[Sequence[np.ndarray]], *, labels: Sequence[str] | None = FIG4_LABELS,
                 gap: int = 4) -> None:
    """:func:`compose_figure` written with :func:`write_image`; ``rows`` typically from :func:`figure_panels`."""
    write_image(path, compose_figure(rows, labels=labels, gap=gap))
