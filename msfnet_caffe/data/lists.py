"""Sample lists computed once and written to list files: the paper's (CRL's) Scene Flow filter and the paper's
random 160/40 split of the KITTI 2015 training frames.

- CRL filter (Pang et al. 2017, used by MSFNet): a FlyingThings3D sample is dropped when more than 25 % of its
  disparity values exceed 300 px, i.e. kept iff ``mean(d > 300) <= 0.25``. It reads every disparity PFM of a
  split, so :func:`write_crl_list` runs it once and writes the kept ids; ``FlyingThings3D(list_file=...)``
  reads them. The paper reports 22258 TRAIN / 4349 TEST samples kept (of 22390 / 4370).
- KITTI 2015 split: of the 200 training frames ``training/000000_10`` ... ``training/000199_10``, the 160 whose
  ``sha256(f"{seed}:{id}")`` hex digests sort first train, the other 40 validate; each list is then sorted by
  id. A hash rather than a library RNG, so the split is the same on every platform and NumPy version; the
  committed files (``prototxt/kitti2015_train.txt``, ``prototxt/kitti2015_val.txt``) use
  :data:`KITTI2015_SPLIT_SEED`.
"""
from __future__ import annotations

import hashlib
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ..runtime.workers import parallel_map
from .datasets import FlyingThings3D, _read_disparity
from .formats import DataError, write_list_file

__all__ = ["CRL_MAX_FRACTION", "CRL_THRESHOLD", "KITTI2015_SPLIT_SEED", "CrlResult", "crl_filter", "crl_keeps",
           "kitti2015_split", "write_crl_list", "write_kitti2015_split"]

log = logging.getLogger("msfnet_caffe.data")

CRL_THRESHOLD = 300.0
CRL_MAX_FRACTION = 0.25
KITTI2015_SPLIT_SEED = 2018  # the paper's year
KITTI2015_TRAINING_FRAMES = 200
KITTI2015_TRAIN_FRAMES = 160


def crl_keeps(disparity: np.ndarray, threshold: float = CRL_THRESHOLD, max_fraction: float = CRL_MAX_FRACTION) -> bool:
    """CRL's rule: keep the sample iff at most ``max_fraction`` of its disparities exceed ``threshold``."""
    return float(np.mean(disparity > threshold)) <= max_fraction


@dataclass
class CrlResult:
    """The outcome of :func:`crl_filter`: kept and dropped ids, and the unreadable ones as (id, message)."""

    kept: list[str] = field(default_factory=list)
    dropped: list[str] = field(default_factory=list)
    bad: list[tuple[str, str]] = field(default_factory=list)


def _judge(task: tuple[str, str, float, float]) -> tuple[str, bool | None, DataError | None]:
    sample_id, path, threshold, max_fraction = task
    try:
        return sample_id, crl_keeps(_read_disparity(Path(path)), threshold, max_fraction), None
    except DataError as error:
        return sample_id, None, error


def crl_filter(root: str | os.PathLike, split: str, *, threshold: float = CRL_THRESHOLD,
               max_fraction: float = CRL_MAX_FRACTION, skip_bad: bool = False, workers: int = 1,
               progress: Callable[[int, int], None] | None = None) -> CrlResult:
    """Applies CRL's filter to every disparity map of a FlyingThings3D split (found under ``root/disparity``).

    An unreadable disparity map raises its DataError, or with ``skip_bad`` is left out of both lists, recorded in
    ``bad`` and logged. ``workers`` > 1 reads in that many processes; ``progress(done, total)`` is called as
    maps are judged.
    """
    root = Path(root)
    ids = FlyingThings3D.scan(root, split, "disparity", ".pfm")
    tasks = [(i, str(FlyingThings3D.files_of(root, i, "clean").disparity), threshold, max_fraction) for i in ids]
    result = CrlResult()
    judged = parallel_map((__name__, "_judge"), tasks, processes=workers, job="the CRL filter", chunksize=16)
    for done, (sample_id, keep, error) in enumerate(judged, start=1):
        if error is not None:
            if not skip_bad:
                raise error
            log.warning("CRL filter: skipped %s: %s", sample_id, error)
            result.bad.append((sample_id, str(error)))
        else:
            (result.kept if keep else result.dropped).append(sample_id)
        if progress is not None:
            progress(done, len(tasks))
    return result


def write_crl_list(root: str | os.PathLike, split: str, out: str | os.PathLike, **options) -> CrlResult:
    """Runs :func:`crl_filter` and writes the kept ids to the list file ``out`` (atomically), with a header that
    records the rule and the counts."""
    result = crl_filter(root, split, **options)
    threshold = options.get("threshold", CRL_THRESHOLD)
    max_fraction = options.get("max_fraction", CRL_MAX_FRACTION)
    total = len(result.kept) + len(result.dropped) + len(result.bad)
    header = [f"FlyingThings3D {split}, CRL filter: kept iff at most {max_fraction:g} of the disparities exceed "
              f"{threshold:g} px",
              f"kept {len(result.kept)} of {total} (dropped {len(result.dropped)}, unreadable {len(result.bad)})",
              "written by: msfnet-caffe crl-filter"]
    write_list_file(out, result.kept, header)
    return result


def kitti2015_split(seed: int = KITTI2015_SPLIT_SEED) -> tuple[list[str], list[str]]:
    """(train, val): the 160 / 40 ids of the KITTI 2015 training frames by the rule in the module docstring."""
    ids = [f"training/{i:06d}_10" for i in range(KITTI2015_TRAINING_FRAMES)]
    ranked = sorted(ids, key=lambda sample_id: hashlib.sha256(f"{seed}:{sample_id}".encode()).hexdigest())
    return sorted(ranked[:KITTI2015_TRAIN_FRAMES]), sorted(ranked[KITTI2015_TRAIN_FRAMES:])


def write_kitti2015_split(out_dir: str | os.PathLike, seed: int = KITTI2015_SPLIT_SEED) -> tuple[Path, Path]:
    """Writes ``kitti2015_train.txt`` and ``kitti2015_val.txt`` into ``out_dir``; returns their paths."""
    train, val = kitti2015_split(seed)
    paths = (Path(out_dir) / "kitti2015_train.txt", Path(out_dir) / "kitti2015_val.txt")
    for path, ids, role in zip(paths, (train, val), ("training", "validation")):
        header = [f"KITTI 2015 stereo: the {len(ids)} {role} frames of the paper's random 160/40 split of the 200 "
                  f"training frames",
                  f"rule: the 160 ids whose sha256('{seed}:<id>') hex digests sort first train, the rest validate",
                  f"regenerate: msfnet-caffe kitti-split --seed {seed} --out-dir <folder>"]
        write_list_file(path, ids, header)
    return paths
