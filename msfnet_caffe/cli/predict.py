"""Disparity for stereo pairs from files: ``msfnet-caffe infer`` (and the inputs and methods ``test`` shares).

Methods (:data:`METHODS`, picked by name): ``net``, a deploy prototxt with trained weights run by
:class:`~msfnet_caffe.inference.DisparityPredictor` (each pair padded at the bottom and the right, by repeating
the last row and column, to multiples of 64 and the disparity cropped back: pixel units are kept, nothing is
resampled); ``sgbm`` and ``bm``, OpenCV's StereoSGBM / StereoBM (:mod:`msfnet_caffe.classical`, NaN where
they reject a pixel). Every method maps a pair of (H, W, 3) float32 BGR 0 … 255 images (as
:func:`~msfnet_caffe.data.formats.read_image` gives them) to an (H, W) float32 disparity in pixels.

Inputs: one pair (``LEFT RIGHT [--gt GT]``), a pair list (:func:`read_pair_list`: ``left right [gt]`` per
line, ``#`` comments, paths relative to the current directory as Caffe's list files), or two folders
(:func:`pairs_from_dirs`: the left folder's images, each with the right image of the same file name and, with
a ground-truth folder, ``<stem>.pfm`` or ``<stem>.png``). Ground truth is a PFM (non-finite = none) or
KITTI's 16-bit PNG (value / 256, 0 = none). A pair is named after its left file's stem; names must be unique.

Outputs of :func:`infer`, per pair in the output folder:

- ``<name>.pfm``: the disparity, float32 (NaN where a classical method rejected the pixel);
- ``<name>_disp.png``: KITTI's 16-bit PNG, round(256·d), 0 = invalid (NaN and d <= 0), clipped at 65535;
- ``<name>_color.png``: the KITTI devkit's colour map, scaled to the largest valid ground-truth value when
  there is ground truth (as the devkit's result images), else to the largest predicted value, or ``color_max``;
- with ground truth, ``<name>_error.png``: the devkit's log-colour error map, and the metrics (EPE, bad-3,
  D1) per pair and over all pairs (:class:`~msfnet_caffe.metrics.MetricAccumulator`);
- with ``figure``, ``<name>_figure.png``: the paper's Fig. 4 layout (left image, disparity, error map).

Missing predictions (classical methods) are filled with the KITTI devkit's ``interpolateBackground`` before
they are measured and drawn, unless ``interpolate=False`` (then they count as errors of +inf); the files keep
them missing. :func:`kitti_submission` writes the KITTI 2015 stereo leaderboard's ``disp_0/NNNNNN_10.png``
for the 200 test pairs. Every file is written atomically (a temporary file, then ``os.replace``).
"""
from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

import numpy as np
import torch

from msfnet_caffe.classical import classical_disparity
from msfnet_caffe.data.formats import (
    DataError,
    read_image,
    read_kitti_disparity,
    read_list_file,
    read_pfm,
    write_kitti_disparity,
    write_pfm,
)
from msfnet_caffe.errors import UsageError
from msfnet_caffe.metrics import ImageMetrics, MetricAccumulator, interpolate_background
from msfnet_caffe.runtime.progress import ProgressBar, ResultPrinter, progress_bar
from msfnet_caffe.visualize import (
    FIG4_LABELS,
    disparity_to_color,
    error_to_color,
    figure_panels,
    write_figure,
    write_image,
)

__all__ = [
    "IMAGE_SUFFIXES",
    "KITTI_TEST_FRAMES",
    "METHODS",
    "ClassicalMethod",
    "DisparityMethod",
    "InferenceSummary",
    "NetMethod",
    "PairEntry",
    "ProgressBar",
    "StereoSample",
    "infer",
    "kitti_submission",
    "kitti_test_entries",
    "load_pair",
    "make_methods",
    "pairs_from_dirs",
    "parse_method_names",
    "read_ground_truth",
    "read_pair_list",
]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".bmp", ".tif", ".tiff")
KITTI_TEST_FRAMES = 200  # testing/image_2/000000_10.png ... 000199_10.png


# --- inputs ---------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class StereoSample:
    """One pair with its ground truth. Images (H, W, 3) float32 BGR 0 … 255; ``disparity`` (all pixels, KITTI's
    disp_occ_0), ``disparity_noc`` and ``obj_map`` (H, W) float32 or None; NaN where there is no ground truth."""

    name: str
    left: np.ndarray
    right: np.ndarray
    disparity: np.ndarray | None = None
    disparity_noc: np.ndarray | None = None
    obj_map: np.ndarray | None = None


@dataclass(frozen=True)
class PairEntry:
    """The files of one pair; ``where`` says where it was listed (``list.txt:3``, or the left file)."""

    name: str
    left: Path
    right: Path
    gt: Path | None
    where: str


def _check_unique(entries: list[PairEntry]) -> list[PairEntry]:
    seen: dict[str, PairEntry] = {}
    for entry in entries:
        if entry.name in seen:
            raise DataError(entry.where, f"pair name {entry.name!r} (the left file's stem) is used again: first by "
                                         f"{seen[entry.name].where} ({seen[entry.name].left}); output files would "
                                         f"collide")
        seen[entry.name] = entry
    return entries


def read_pair_list(path: str | os.PathLike) -> list[PairEntry]:
    """A pair list: ``left right [gt]`` per line (whitespace-separated; blank lines and ``#`` comments skipped);
    paths relative to the current directory. A line with another number of fields is a DataError naming it."""
    entries = []
    for text, line in read_list_file(path):
        fields = text.split()
        where = f"{path}:{line}"
        if len(fields) not in (2, 3):
            raise DataError(where, f"expected 'left right [gt]', got {len(fields)} field(s): {text!r}")
        left, right = Path(fields[0]), Path(fields[1])
        entries.append(PairEntry(left.stem, left, right, Path(fields[2]) if len(fields) == 3 else None, where))
    if not entries:
        raise DataError(path, "lists no pairs")
    return _check_unique(entries)


def pairs_from_dirs(left_dir: str | os.PathLike, right_dir: str | os.PathLike,
                    gt_dir: str | os.PathLike | None = None, pattern: str = "*") -> list[PairEntry]:
    """Every image of ``left_dir`` whose name matches ``pattern`` (a glob, e.g. ``*_10.png`` for KITTI's frames
    with ground truth; suffixes :data:`IMAGE_SUFFIXES`; sorted by name) with the file of the same name in
    ``right_dir`` and, with ``gt_dir``, its ``<stem>.pfm`` or ``<stem>.png`` there."""
    left_dir, right_dir = Path(left_dir), Path(right_dir)
    for folder in (left_dir, right_dir) + ((Path(gt_dir),) if gt_dir is not None else ()):
        if not folder.is_dir():
            raise DataError(folder, "no such directory")
    lefts = sorted(p for p in left_dir.glob(pattern) if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
    if not lefts:
        raise DataError(left_dir, f"holds no images matching {pattern!r} ({', '.join(IMAGE_SUFFIXES)})")
    entries = []
    for left in lefts:
        right = right_dir / left.name
        if not right.is_file():
            raise DataError(right, f"no such file (the right image of {left})")
        gt = None
        if gt_dir is not None:
            found = [Path(gt_dir) / f"{left.stem}{suffix}" for suffix in (".pfm", ".png")]
            found = [p for p in found if p.is_file()]
            if len(found) != 1:
                raise DataError(Path(gt_dir) / f"{left.stem}.pfm",
                                f"expected exactly one ground truth {left.stem}.pfm or {left.stem}.png for {left}, "
                                f"found {len(found)}")
            gt = found[0]
        entries.append(PairEntry(left.stem, left, right, gt, str(left)))
    return _check_unique(entries)


def read_ground_truth(path: str | os.PathLike) -> np.ndarray:
    """A ground-truth disparity map as float32 (H, W), NaN where there is none: a 1-channel PFM (NaN / inf kept
    as missing) or KITTI's 16-bit PNG."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".pfm":
        disparity = read_pfm(path)
        if disparity.ndim != 2:
            raise DataError(path, "a disparity PFM has one channel (Pf), this one has 3 (PF)")
        return np.where(np.isfinite(disparity), disparity, np.float32(np.nan))
    if suffix == ".png":
        return read_kitti_disparity(path)
    raise DataError(path, f"unknown ground-truth format {path.suffix!r} (known: .pfm, KITTI's 16-bit .png)")


def _check_same_size(reference: np.ndarray, reference_path, array: np.ndarray, path, what: str) -> None:
    if array.shape[:2] != reference.shape[:2]:
        raise DataError(path, f"{what} is {array.shape[0]}x{array.shape[1]} (HxW), but the left image "
                              f"{reference_path} is {reference.shape[0]}x{reference.shape[1]}")


def load_pair(entry: PairEntry) -> StereoSample:
    """Reads a pair (and its ground truth); a size mismatch is a DataError naming both files."""
    left = read_image(entry.left)
    right = read_image(entry.right)
    _check_same_size(left, entry.left, right, entry.right, "the right image")
    disparity = None
    if entry.gt is not None:
        disparity = read_ground_truth(entry.gt)
        _check_same_size(left, entry.left, disparity, entry.gt, "the ground truth")
    return StereoSample(entry.name, left, right, disparity)


# --- methods --------------------------------------------------------------------------------------------------

class DisparityMethod:
    """A way to compute disparity: ``name`` (as on the command line), ``label`` (for tables), ``predict``."""

    name: str
    label: str

    def predict(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """(H, W) float32 disparity in px of the left view for (H, W, 3) float32 BGR 0 … 255 images."""
        raise NotImplementedError


# What infer's and test's work on a pair's disparity takes per pixel at its peak (the colour map, the KITTI PNG,
# the metrics), counted in the net's memory check: 80 bytes measured (VmHWM) for a 3000 x 4000 pair's PFM, KITTI
# PNG and colour map, with a margin.
OUTPUT_BYTES_PER_PIXEL = 96


class NetMethod(DisparityMethod):
    """A deploy net with weights (:func:`~msfnet_caffe.inference.predictor_for`: CRL's deploy files as CRL's test
    script runs them, any other as :class:`~msfnet_caffe.inference.DisparityPredictor`); labelled by the
    prototxt's file stem."""

    name = "net"

    def __init__(self, model: str | os.PathLike, weights: str | os.PathLike | None, *,
                 device: str | torch.device = "cpu", max_pixels: int | None = None):
        from msfnet_caffe.inference import predictor_for

        if weights is None:
            raise UsageError(f"{model}: --weights is required with a model (a .caffemodel, e.g. a msfnet-caffe "
                             f"train snapshot)")
        self.predictor = predictor_for(model, weights, device=device, max_pixels=max_pixels,
                                       extra_bytes_per_pixel=OUTPUT_BYTES_PER_PIXEL)
        self.label = Path(model).stem

    def predict(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        return self.predictor.predict(left, right)


class ClassicalMethod(DisparityMethod):
    """OpenCV's StereoSGBM (``sgbm``) or StereoBM (``bm``) with :mod:`msfnet_caffe.classical`'s parameters,
    searching disparities 0 … 16·ceil(max_disparity / 16) − 1."""

    def __init__(self, name: str, max_disparity: int):
        self.name = name
        self.label = name.upper()
        self.max_disparity = int(max_disparity)

    def predict(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        # The images come from 8-bit files, so rounding restores their bytes exactly.
        left8, right8 = (np.clip(np.rint(image), 0, 255).astype(np.uint8) for image in (left, right))
        return classical_disparity(self.name, left8, right8, max_disparity=self.max_disparity, bgr=True)


# name -> factory(model, weights, device, classical_max_disparity, max_pixels)
METHODS: dict[str, Callable[..., DisparityMethod]] = {
    "net": lambda model, weights, device, classical_max_disparity, max_pixels: NetMethod(model, weights, device=device,
                                                                                          max_pixels=max_pixels),
    "sgbm": lambda model, weights, device, classical_max_disparity, max_pixels: ClassicalMethod(
        "sgbm", classical_max_disparity),
    "bm": lambda model, weights, device, classical_max_disparity, max_pixels: ClassicalMethod(
        "bm", classical_max_disparity),
}


def parse_method_names(values: Sequence[str] | None, *, have_model: bool, have_weights: bool = True) -> list[str]:
    """``--method`` values (repeated and / or comma lists, e.g. ``net,sgbm``) as unique names in order; without
    any, ``net`` when a model is given. A model without ``net``, or ``net`` without a model and weights, is a
    UsageError."""
    names: list[str] = []
    for value in values or []:
        for name in value.split(","):
            name = name.strip().lower()
            if name not in METHODS:
                raise UsageError(f"--method: unknown method {name!r} (known: {', '.join(METHODS)})")
            if name not in names:
                names.append(name)
    if not names:
        if not have_model:
            raise UsageError("nothing to run: give --model and --weights, or --method sgbm|bm")
        names = ["net"]
    if "net" in names and not have_model:
        raise UsageError("--method net needs --model (a deploy prototxt) and --weights")
    if have_model and "net" not in names:
        raise UsageError(f"--model is given but --method {','.join(names)} does not include net")
    if have_model and not have_weights:
        raise UsageError("--weights is required with a model (a .caffemodel, e.g. a msfnet-caffe train snapshot)")
    return names


def make_methods(names: Iterable[str], *, model=None, weights=None, device: str | torch.device = "cpu",
                 classical_max_disparity: int = 192, max_pixels: int | None = None) -> list[DisparityMethod]:
    """The methods of :data:`METHODS` by name (``max_pixels``: the net's, see
    :class:`~msfnet_caffe.inference.DisparityPredictor`)."""
    return [METHODS[name](model, weights, device, classical_max_disparity, max_pixels) for name in names]


# --- infer ----------------------------------------------------------------------------------------------------

@dataclass
class InferenceSummary:
    """What :func:`infer` did: the pairs' names, the files written, and the metrics of the pairs with ground
    truth (``metrics.images`` empty when none had any)."""

    names: list[str]
    files: list[Path]
    metrics: MetricAccumulator


def _bgr_to_rgb_uint8(image: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(image[..., ::-1]), 0, 255).astype(np.uint8)


def _range_text(disparity: np.ndarray) -> str:
    finite = disparity[np.isfinite(disparity)]
    if not finite.size:
        return "no finite disparity"
    text = f"d {float(finite.min()):.2f} … {float(finite.max()):.2f} px"
    missing = disparity.size - finite.size
    return text + (f", {100 * missing / disparity.size:.1f} % missing" if missing else "")


def _metrics_text(metrics: ImageMetrics) -> str:
    region = metrics.metrics.all
    if region.pixels == 0:
        return "no valid ground truth"
    return f"EPE {region.epe:.4f} px, >3px {region.bad[3.0]:.2f} %, D1 {region.d1:.2f} %"


def infer(entries: Sequence[PairEntry], method: DisparityMethod, out_dir: str | os.PathLike, *,
          figure: bool = False, max_disparity: float | None = None, color_max: float | None = None,
          interpolate: bool = True, progress: bool | None = None, out: TextIO | None = None,
          err: TextIO | None = None) -> InferenceSummary:
    """Runs ``method`` on every pair and writes the files of the module docstring to ``out_dir`` (created).

    ``max_disparity``: the metrics count ground truth below it only (None: the full range). ``progress``: draw
    a progress bar on ``err`` (default stderr; None: only when it is a terminal). Prints one line per pair and,
    with ground truth, the mean and pooled metrics to ``out`` (default stdout).
    """
    out, err = out or sys.stdout, err or sys.stderr
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise DataError(out_dir, "exists and is not a directory (--out)")
    out_dir.mkdir(parents=True, exist_ok=True)
    accumulator = MetricAccumulator(max_disparity=max_disparity, interpolate_missing=interpolate)
    bar = progress_bar(len(entries), progress, err)
    say = ResultPrinter(out, bar)
    files: list[Path] = []
    try:
        for done, entry in enumerate(entries, start=1):
            sample = load_pair(entry)
            started = time.perf_counter()
            disparity = method.predict(sample.left, sample.right)
            seconds = time.perf_counter() - started
            shown = interpolate_background(disparity)[0] if interpolate else disparity
            paths = {"pfm": out_dir / f"{entry.name}.pfm", "disp": out_dir / f"{entry.name}_disp.png",
                     "color": out_dir / f"{entry.name}_color.png"}
            write_pfm(paths["pfm"], disparity)
            write_kitti_disparity(paths["disp"], disparity)
            line = f"{entry.name}: {sample.left.shape[0]}x{sample.left.shape[1]}, {_range_text(disparity)}, " \
                   f"{seconds:.3f} s"
            scale = color_max
            if sample.disparity is not None:
                image_metrics = accumulator.update(disparity, sample.disparity, names=[entry.name])[0]
                line += f"; {_metrics_text(image_metrics)}"
                valid = np.isfinite(sample.disparity) & (sample.disparity > 0)
                if scale is None and valid.any():
                    scale = max(float(sample.disparity[valid].max()), 1.0)
                paths["error"] = out_dir / f"{entry.name}_error.png"
                write_image(paths["error"], error_to_color(shown, sample.disparity))
            write_image(paths["color"], disparity_to_color(shown, scale))
            if figure:
                paths["figure"] = out_dir / f"{entry.name}_figure.png"
                panels = figure_panels(_bgr_to_rgb_uint8(sample.left), shown, sample.disparity, max_disparity=scale)
                write_figure(paths["figure"], [panels], labels=FIG4_LABELS[:len(panels)])
            files.extend(paths.values())
            say(line)
            if bar is not None:
                bar.update(done, entry.name)
    finally:
        if bar is not None:
            bar.close()
    if accumulator.images:
        mean, pooled = accumulator.image_mean().all, accumulator.summary().all
        say(f"Mean of {len(accumulator.images)} pair(s) with ground truth: EPE {mean.epe:.4f} px, "
            f">3px {mean.bad[3.0]:.2f} %, D1 {mean.d1:.2f} %; pooled over their pixels: EPE {pooled.epe:.4f} px, "
            f">3px {pooled.bad[3.0]:.2f} %, D1 {pooled.d1:.2f} %")
    say(f"Wrote {len(files)} file(s) for {len(entries)} pair(s) to {out_dir} ({method.label})")
    return InferenceSummary([entry.name for entry in entries], files, accumulator)


def kitti_test_entries(kitti_root: str | os.PathLike) -> list[PairEntry]:
    """The KITTI 2015 test pairs ``testing/image_2|image_3/NNNNNN_10.png``, N = 0 … 199; every one must exist."""
    root = Path(kitti_root)
    if not root.is_dir():
        raise DataError(root, "no such directory (--kitti-root: the KITTI 2015 stereo folder with testing/)")
    entries = []
    for index in range(KITTI_TEST_FRAMES):
        name = f"{index:06d}_10"
        left, right = root / "testing" / "image_2" / f"{name}.png", root / "testing" / "image_3" / f"{name}.png"
        for path in (left, right):
            if not path.is_file():
                raise DataError(path, f"no such file: a submission needs all {KITTI_TEST_FRAMES} test pairs "
                                      f"testing/image_2|image_3/000000_10.png … {KITTI_TEST_FRAMES - 1:06d}_10.png")
        entries.append(PairEntry(name, left, right, None, str(left)))
    return entries


def kitti_submission(method: DisparityMethod, kitti_root: str | os.PathLike, out_dir: str | os.PathLike, *,
                     progress: bool | None = None, out: TextIO | None = None,
                     err: TextIO | None = None) -> list[Path]:
    """Writes ``out_dir/disp_0/NNNNNN_10.png`` for the 200 KITTI 2015 test pairs in the leaderboard's format
    (uint16 PNG, round(256·d), 0 = invalid, which the server fills with its background interpolation) and
    prints how to pack them. Returns the written files."""
    out, err = out or sys.stdout, err or sys.stderr
    entries = kitti_test_entries(kitti_root)
    target = Path(out_dir) / "disp_0"
    if target.exists() and not target.is_dir():
        raise DataError(target, "exists and is not a directory")
    target.mkdir(parents=True, exist_ok=True)
    bar = progress_bar(len(entries), progress, err)
    say = ResultPrinter(out, bar)
    written, invalid = [], 0
    try:
        for done, entry in enumerate(entries, start=1):
            sample = load_pair(entry)
            disparity = method.predict(sample.left, sample.right)
            invalid += int((~(np.isfinite(disparity) & (disparity > 0))).sum())
            path = target / f"{entry.name}.png"
            write_kitti_disparity(path, disparity)
            written.append(path)
            say(f"{path}: {sample.left.shape[0]}x{sample.left.shape[1]}, {_range_text(disparity)}")
            if bar is not None:
                bar.update(done, entry.name)
    finally:
        if bar is not None:
            bar.close()
    say(f"Wrote {len(written)} disparity maps ({method.label}) to {target}: 16-bit PNG, disparity x 256, 0 = "
        f"invalid ({invalid} pixel(s) written as invalid: no prediction or d <= 0; the server interpolates them).")
    say(f"To submit, zip disp_0/ at the archive's top level: (cd {Path(out_dir)} && zip -r submission.zip disp_0)")
    return written
