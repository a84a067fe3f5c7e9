"""``msfnet-caffe test``: a trained deploy net (and / or OpenCV's SGBM / BM) measured on a stereo dataset the way
the paper reports it, as ``caffe test`` does for a classifier.

Data (:func:`open_dataset`, full frames, in the datasets' order; ``limit`` keeps the first N):

- ``sceneflow``: FlyingThings3D ``split`` TRAIN or TEST (default TEST), ``pass_`` clean (default) or final, or
  the ids of ``list_file`` (e.g. the CRL-filtered TEST list);
- ``synthetic``: the synthetic set (:mod:`msfnet_caffe.data.synthetic`), TRAIN or TEST (default TEST);
- ``kitti2015``: the training frames with ground truth: ``split`` ``val`` (default: the committed 40-frame
  validation list ``prototxt/kitti2015_val.txt``), ``train`` (``prototxt/kitti2015_train.txt``, 160) or
  ``training`` (all 200), or the ids of ``list_file``;
- a pair list (:func:`msfnet_caffe.cli.predict.read_pair_list`) whose lines all have a ground-truth column.

Protocols (:data:`PROTOCOLS`), chosen by the data: KITTI 2015 is measured as the official devkit does
(:class:`~msfnet_caffe.metrics.KittiAccumulator`: D1 against disp_occ_0 "All" and disp_noc_0 "Noc", bg / fg by
obj_map, no maximum disparity, pooled over all pixels of all images), the others as Scene Flow (valid ground
truth 0 < d < ``max_disparity``, 192 by default, or the full range; EPE and bad-3, ">3px", averaged over
images, which is what ``caffe test`` reports: the mean of its per-iteration outputs). Missing predictions
(SGBM / BM reject pixels) are filled with the devkit's background interpolation before measuring, unless
``interpolate=False``; the density column says how much was predicted.

Output: one row per image (the per-image values of every method side by side), then the summary in the
paper's table layout (Table 5: ``>3px(%)``, ``EPE``; Table 6: D1-bg, D1-fg, D1-all for All and Noc), with the
density and the seconds per image. The CSV (:func:`write_csv`, written atomically) holds per-image rows
(``kind`` = image), the image means (``mean``) and the pooled values (``pooled``) of every method, with every
metric of :meth:`~msfnet_caffe.metrics.DisparityMetrics.as_row` (KITTI: prefixed ``all_`` / ``noc_``).
"""
from __future__ import annotations

import csv
import io
import math
import os
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np

from msfnet_caffe.files.atomic import write_atomically
from msfnet_caffe.data.datasets import KITTI2015, FlyingThings3D, StereoDataset, SyntheticStereo
from msfnet_caffe.data.formats import DataError
from msfnet_caffe.errors import UsageError
from msfnet_caffe.metrics import (
    SCENEFLOW_MAX_DISPARITY,
    DisparityMetrics,
    KittiAccumulator,
    KittiMetrics,
    MetricAccumulator,
)
from msfnet_caffe.cli.predict import DisparityMethod, PairEntry, StereoSample, load_pair
from msfnet_caffe.runtime.progress import ResultPrinter, progress_bar

__all__ = [
    "DATASETS",
    "KITTI_SPLIT_FILES",
    "PROTOCOLS",
    "Evaluation",
    "KittiProtocol",
    "OpenedDataset",
    "SceneFlowProtocol",
    "dataset_samples",
    "check_csv_path",
    "check_files",
    "classical_max_disparity_for",
    "evaluate",
    "make_protocol",
    "open_dataset",
    "pair_samples",
    "write_csv",
]

_PROTOTXT = Path(__file__).resolve().parents[2] / "prototxt"
# KITTI split name -> the committed list file (None: every training frame found on disk).
KITTI_SPLIT_FILES = {"val": _PROTOTXT / "kitti2015_val.txt", "train": _PROTOTXT / "kitti2015_train.txt",
                     "training": None}


# --- data -----------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class OpenedDataset:
    """A dataset ready to test on: the dataset, its protocol's name and a description for the header line."""

    dataset: StereoDataset
    protocol: str
    description: str


def _scene_flow_split(dataset: str, split: str | None) -> str:
    split = (split or "TEST").upper()
    if split not in FlyingThings3D.SPLITS:
        raise UsageError(f"--split for {dataset} must be TRAIN or TEST, got {split!r}")
    return split


def _open_sceneflow(root, split, list_file, pass_) -> OpenedDataset:
    split = _scene_flow_split("sceneflow", split)
    pass_ = pass_ or "clean"
    dataset = FlyingThings3D(root, split, pass_, list_file, targets=("disparity",))
    source = f"list {list_file}" if list_file is not None else f"{split}"
    return OpenedDataset(dataset, "sceneflow", f"Scene Flow FlyingThings3D {source}, {pass_} pass, at {root}")


def _open_synthetic(root, split, list_file, pass_) -> OpenedDataset:
    if pass_ not in (None, "clean"):
        raise UsageError(f"--pass: the synthetic set has the clean pass only, got {pass_!r}")
    split = _scene_flow_split("synthetic", split)
    dataset = SyntheticStereo(root, split, list_file, targets=("disparity",))
    source = f"list {list_file}" if list_file is not None else f"{split}"
    return OpenedDataset(dataset, "sceneflow", f"synthetic {source} at {root}")


def _open_kitti(root, split, list_file, pass_) -> OpenedDataset:
    if pass_ is not None:
        raise UsageError(f"--pass applies to Scene Flow only, not to kitti2015 (got {pass_!r})")
    if list_file is not None and split is not None:
        raise UsageError("kitti2015: give --split or --list-file, not both")
    if list_file is None:
        split = split or "val"
        if split == "testing":
            raise UsageError("kitti2015: the testing frames have no ground truth; write the leaderboard's files with "
                             "msfnet-caffe infer --kitti-submission DIR --kitti-root ROOT")
        if split not in KITTI_SPLIT_FILES:
            raise UsageError(f"--split for kitti2015 must be one of {', '.join(KITTI_SPLIT_FILES)}, got {split!r}")
        list_file = KITTI_SPLIT_FILES[split]
        if list_file is not None and not list_file.is_file():
            raise DataError(list_file, f"the committed KITTI split file is missing (pass --list-file for the "
                                       f"{split} frames)")
    dataset = KITTI2015(root, "training", list_file)
    if dataset.samples[0].id.startswith("testing/"):
        raise DataError(list_file, "lists testing frames, which have no ground truth")
    source = f"list {list_file}" if list_file is not None else "all training frames"
    return OpenedDataset(dataset, "kitti", f"KITTI 2015 {source} at {root}")


# --dataset name -> opener(root, split, list_file, pass_)
DATASETS: dict[str, Callable[..., OpenedDataset]] = {"sceneflow": _open_sceneflow, "synthetic": _open_synthetic,
                                                     "kitti2015": _open_kitti}


def open_dataset(name: str, root: str | os.PathLike, *, split: str | None = None,
                 list_file: str | os.PathLike | None = None, pass_: str | None = None) -> OpenedDataset:
    """One of :data:`DATASETS` (see the module docstring for the splits)."""
    if name not in DATASETS:
        raise UsageError(f"--dataset: unknown dataset {name!r} (known: {', '.join(DATASETS)})")
    return DATASETS[name](root, split, list_file, pass_)


def _numpy_map(sample: dict, target: str) -> np.ndarray | None:
    value = sample.get(target)
    return None if value is None else value[0].numpy()


def check_files(dataset: StereoDataset, limit: int | None = None) -> None:
    """Every file of the first ``limit`` samples exists (a DataError names the first that does not): checked
    before a long evaluation rather than found missing at its end."""
    for files in dataset.samples[:limit]:
        for path in (files.left, files.right, files.disparity, files.disparity_noc, files.occlusion, files.obj_map):
            if path is not None and not path.is_file():
                raise DataError(path, f"no such file (of sample {files.id})")


def dataset_samples(dataset: StereoDataset, limit: int | None = None) -> Iterator[StereoSample]:
    """The first ``limit`` (default all) samples of a dataset as :class:`~msfnet_caffe.cli.predict.StereoSample`;
    their files are checked first (:func:`check_files`)."""
    check_files(dataset, limit)  # now, not at the first next()
    count = len(dataset) if limit is None else min(limit, len(dataset))
    return (_stereo_sample(dataset.get(index)) for index in range(count))


def _stereo_sample(sample: dict) -> StereoSample:
    return StereoSample(sample["id"], sample["left"].numpy().transpose(1, 2, 0),
                        sample["right"].numpy().transpose(1, 2, 0), _numpy_map(sample, "disparity"),
                        _numpy_map(sample, "disparity_noc"), _numpy_map(sample, "obj_map"))


def pair_samples(entries: Sequence[PairEntry], limit: int | None = None) -> Iterator[StereoSample]:
    """The pairs of a pair list with their ground truth (every entry must have one: checked before reading)."""
    without = [entry for entry in entries if entry.gt is None]
    if without:
        raise DataError(without[0].where, "no ground-truth column: testing needs 'left right gt' on every line")
    for entry in entries[:limit]:
        for path in (entry.left, entry.right, entry.gt):
            if not path.is_file():
                raise DataError(entry.where, f"{path}: no such file")
    return (load_pair(entry) for entry in entries[:limit])


# --- protocols ------------------------------------------------------------------------------------------------

def _cell(value: float, digits: int, width: int = 9) -> str:
    if math.isnan(value):
        text = "-"
    elif math.isinf(value):
        text = "inf" if value > 0 else "-inf"
    else:
        text = f"{value:.{digits}f}"
    return text.rjust(width)


class SceneFlowProtocol:
    """Scene Flow's measure (Table 5): valid ground truth 0 < d < ``max_disparity`` (None: full range); the
    summary is the mean of the per-image values."""

    name = "sceneflow"
    image_columns = (">3px(%)", "EPE")

    def __init__(self, *, max_disparity: float | None = SCENEFLOW_MAX_DISPARITY, interpolate: bool = True):
        self.max_disparity = max_disparity
        self.interpolate = interpolate

    def accumulator(self) -> MetricAccumulator:
        return MetricAccumulator(max_disparity=self.max_disparity, interpolate_missing=self.interpolate)

    def update(self, accumulator: MetricAccumulator, disparity: np.ndarray, sample: StereoSample) -> DisparityMetrics:
        return accumulator.update(disparity, sample.disparity, names=[sample.name])[0].metrics

    @staticmethod
    def image_cells(metrics: DisparityMetrics) -> list[str]:
        return [_cell(metrics.all.bad[3.0], 2), _cell(metrics.all.epe, 3)]

    def describe(self) -> str:
        mask = "full range" if self.max_disparity is None else f"0 < d < {self.max_disparity:g} px"
        return f"valid ground truth {mask}"

    def summary_lines(self, labels: Sequence[str], accumulators: Sequence[MetricAccumulator],
                      seconds: Sequence[float]) -> list[str]:
        images = len(accumulators[0].images)
        width = max(len("Method"), *(len(label) for label in labels))
        lines = [f"Summary: mean of {images} image(s), as caffe test averages its iterations (Table 5 layout)",
                 f"{'Method':<{width}}{'>3px(%)':>9}{'EPE':>9}{'Density(%)':>12}{'s/image':>9}"]
        for label, accumulator, total in zip(labels, accumulators, seconds):
            mean = accumulator.image_mean().all
            lines.append(f"{label:<{width}}{_cell(mean.bad[3.0], 2)}{_cell(mean.epe, 3)}"
                         f"{_cell(100 * mean.density, 2, 12)}{_cell(total / max(images, 1), 3)}")
        return lines

    @staticmethod
    def csv_rows(label: str, accumulator: MetricAccumulator) -> list[dict]:
        rows = [{"kind": "image", "image": image.name, "method": label, **image.metrics.as_row()}
                for image in accumulator.images]
        rows.append({"kind": "mean", "image": "", "method": label, **accumulator.image_mean().as_row()})
        rows.append({"kind": "pooled", "image": "", "method": label, **accumulator.summary().as_row()})
        return rows


class KittiProtocol:
    """KITTI 2015's measure (Table 6), as the devkit: D1-bg / D1-fg / D1-all against disp_occ_0 (All) and
    disp_noc_0 (Noc), pooled over all pixels of all images."""

    name = "kitti"
    image_columns = ("D1 All", "D1 Noc")
    max_disparity = None  # the devkit's: none

    def __init__(self, *, interpolate: bool = True):
        self.interpolate = interpolate

    def accumulator(self) -> KittiAccumulator:
        return KittiAccumulator(interpolate_missing=self.interpolate)

    def update(self, accumulator: KittiAccumulator, disparity: np.ndarray, sample: StereoSample) -> KittiMetrics:
        if sample.disparity_noc is None or sample.obj_map is None:
            raise UsageError(f"{sample.name}: the KITTI measure needs disp_noc_0 and obj_map")
        image = accumulator.update(disparity, sample.disparity, sample.disparity_noc, obj_map=sample.obj_map,
                                   names=[sample.name])[0]
        return KittiMetrics(image.all, image.noc)

    @staticmethod
    def image_cells(metrics: KittiMetrics) -> list[str]:
        return [_cell(metrics.all.all.d1, 2), _cell(metrics.noc.all.d1, 2)]

    @staticmethod
    def describe() -> str:
        return "D1 (> 3 px and > 5 %) against disp_occ_0 (All) and disp_noc_0 (Noc), no maximum disparity"

    @staticmethod
    def summary_lines(labels: Sequence[str], accumulators: Sequence[KittiAccumulator],
                      seconds: Sequence[float]) -> list[str]:
        images = len(accumulators[0].images)
        width = max(len("Method"), *(len(label) for label in labels))
        columns = "".join(f"{name:>9}" for name in ("D1-bg", "D1-fg", "D1-all"))
        lines = [f"Summary: pooled over all pixels of {images} image(s), as the KITTI devkit (Table 6 layout)",
                 f"{'':<{width}}{'All':^27}{'Noc':^27}",
                 f"{'Method':<{width}}{columns}{columns}{'Density(%)':>12}{'s/image':>9}"]
        for label, accumulator, total in zip(labels, accumulators, seconds):
            pooled = accumulator.summary()
            cells = "".join(_cell(region.d1, 2) for metrics in (pooled.all, pooled.noc)
                            for region in (metrics.bg, metrics.fg, metrics.all))
            lines.append(f"{label:<{width}}{cells}{_cell(100 * pooled.all.all.density, 2, 12)}"
                         f"{_cell(total / max(images, 1), 3)}")
        return lines

    @staticmethod
    def csv_rows(label: str, accumulator: KittiAccumulator) -> list[dict]:
        rows = [{"kind": "image", "image": image.name, "method": label,
                 **KittiMetrics(image.all, image.noc).as_row()} for image in accumulator.images]
        mean = KittiMetrics(accumulator.occ.image_mean(), accumulator.noc.image_mean())
        rows.append({"kind": "mean", "image": "", "method": label, **mean.as_row()})
        rows.append({"kind": "pooled", "image": "", "method": label, **accumulator.summary().as_row()})
        return rows


PROTOCOLS = {"sceneflow": SceneFlowProtocol, "kitti": KittiProtocol}


def make_protocol(name: str, *, max_disparity: float | None = None, full_range: bool = False,
                  interpolate: bool = True) -> SceneFlowProtocol | KittiProtocol:
    """The protocol ``name`` of :data:`PROTOCOLS`. Scene Flow: ``max_disparity`` (default 192) or
    ``full_range``; KITTI takes neither (the devkit applies no maximum), and either is a ValueError."""
    if max_disparity is not None and full_range:
        raise UsageError("--max-disparity and --full-range exclude each other")
    if name == KittiProtocol.name:
        if max_disparity is not None or full_range:
            raise UsageError("KITTI 2015 is measured as the devkit does, without a maximum disparity: drop "
                             "--max-disparity / --full-range")
        return KittiProtocol(interpolate=interpolate)
    if name != SceneFlowProtocol.name:
        raise UsageError(f"unknown protocol {name!r} (known: {', '.join(PROTOCOLS)})")
    limit = None if full_range else (SCENEFLOW_MAX_DISPARITY if max_disparity is None else float(max_disparity))
    return SceneFlowProtocol(max_disparity=limit, interpolate=interpolate)


def classical_max_disparity_for(protocol: SceneFlowProtocol | KittiProtocol) -> int:
    """The disparity range SGBM / BM search by default: the Scene Flow mask's maximum (rounded up), else 256
    (KITTI's true disparities reach about 230; the full range)."""
    return 256 if protocol.max_disparity is None else math.ceil(protocol.max_disparity)


# --- the evaluation -------------------------------------------------------------------------------------------

@dataclass
class Evaluation:
    """The result of :func:`evaluate`: per method (in order) its label, accumulator and total predict time."""

    protocol: SceneFlowProtocol | KittiProtocol
    labels: list[str]
    accumulators: list[MetricAccumulator | KittiAccumulator]
    seconds: list[float] = field(default_factory=list)

    def csv_rows(self) -> list[dict]:
        return [row for label, accumulator in zip(self.labels, self.accumulators)
                for row in self.protocol.csv_rows(label, accumulator)]


def _unique_labels(methods: Sequence[DisparityMethod]) -> list[str]:
    labels = [method.label for method in methods]
    if len(set(labels)) != len(labels):
        raise UsageError(f"methods with the same label cannot share a table: {labels}")
    return labels


def evaluate(samples: Iterable[StereoSample], methods: Sequence[DisparityMethod],
             protocol: SceneFlowProtocol | KittiProtocol, *, title: str = "", total: int | None = None,
             out: TextIO | None = None, csv_path: str | os.PathLike | None = None, progress: bool | None = None,
             err: TextIO | None = None) -> Evaluation:
    """Runs every method on every sample, printing a row per image and the summary to ``out`` (default stdout);
    with ``csv_path`` writes the CSV (see the module docstring). ``total``: the number of samples (for the
    header and the progress bar). ``progress``: a bar of pairs done, rate and ETA on ``err`` (default stderr;
    None: only when it is a terminal, True: also elsewhere, as a plain line every few seconds; needs ``total``)."""
    out, err = out or sys.stdout, err or sys.stderr
    if not methods:
        raise ValueError("evaluate: no methods")
    labels = _unique_labels(methods)
    if csv_path is not None:
        check_csv_path(csv_path)  # before the work, not after it
    result = Evaluation(protocol, labels, [protocol.accumulator() for _ in methods], [0.0] * len(methods))
    group = 9 * len(protocol.image_columns)
    name_width = 24
    count = f"{total} image(s)" if total is not None else "images"
    print(f"Testing {', '.join(labels)} on {count} of {title}; {protocol.describe()}"
          f"{'' if protocol.interpolate else '; missing predictions count as errors'}", file=out)
    print(f"{'image':<{name_width}}" + "".join(f"  {label[:group]:>{group}}" for label in labels), file=out)
    print(f"{'':<{name_width}}" + "".join("  " + "".join(f"{c:>9}" for c in protocol.image_columns)
                                          for _ in labels), file=out, flush=True)
    seen = 0
    bar = progress_bar(total, progress, err) if total is not None else None
    say = ResultPrinter(out, bar)  # the rows pass above the bar when both are on one terminal
    try:
        for sample in samples:
            cells = []
            for k, method in enumerate(methods):
                started = time.perf_counter()
                disparity = method.predict(sample.left, sample.right)
                result.seconds[k] += time.perf_counter() - started
                cells.append("".join(protocol.image_cells(protocol.update(result.accumulators[k], disparity,
                                                                          sample))))
            seen += 1
            name = sample.name if len(sample.name) <= name_width else "…" + sample.name[-(name_width - 1):]
            say(f"{name:<{name_width}}" + "".join(f"  {c}" for c in cells))
            if bar is not None:
                bar.update(seen, sample.name)
    finally:
        if bar is not None:
            bar.close()
    if not seen:
        raise UsageError(f"{title}: no images to test")
    for line in protocol.summary_lines(labels, result.accumulators, result.seconds):
        print(line, file=out)
    if csv_path is not None:
        write_csv(csv_path, result.csv_rows())
        print(f"Wrote {csv_path}: {seen} image row(s), mean and pooled rows per method", file=out)
    return result


def check_csv_path(path: str | os.PathLike) -> Path:
    """``path`` as a Path if a CSV file can be written there (its folder exists, it is not a folder)."""
    path = Path(path)
    if not path.parent.is_dir():
        raise DataError(path.parent, "no such directory for the CSV file")
    if path.is_dir():
        raise DataError(path, "is a directory, not a CSV file")
    return path


def _csv_value(value) -> str:
    if isinstance(value, float):
        return repr(value)  # shortest text that reads back as the same float (nan, inf included)
    return str(value)


def write_csv(path: str | os.PathLike, rows: Sequence[dict]) -> None:
    """Rows (dicts with the same keys) as CSV with a header, written atomically."""
    if not rows:
        raise ValueError(f"{path}: no rows to write")
    columns = list(rows[0])
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        if list(row) != columns:
            raise ValueError(f"{path}: rows have different columns: {list(row)} vs {columns}")
        writer.writerow([_csv_value(row[column]) for column in columns])
    path = check_csv_path(path)
    write_atomically(path, buffer.getvalue().encode("utf-8"))
