"""Batches from a :class:`~msfnet_caffe.data.datasets.StereoDataset`, loaded in worker processes, deterministic
and resumable.

The data is an endless stream of items: item ``k`` belongs to epoch ``e = k // n`` at position ``p = k % n``
(``n`` samples) and is sample ``epoch_order(seed, e, n, shuffle)[p]``, with that sample's crop for epoch ``e``.
Batch ``b`` of rank ``r`` (of ``world_size``, ``batch_size`` items each) holds the items ``start + b·B·W + r·B``
... ``+ B - 1``. A batch may therefore span two epochs, as Caffe's data layers wrap around. Everything is a pure
function of (seed, k), never of a worker's RNG: the batches are the same for any ``num_workers``, and a state
(the number of items consumed) resumes the stream exactly.

Skipping (``skip_bad``): an item whose sample raises DataError is replaced by the next item of the stream that
loads (so a batch may repeat a sample); every skip is counted and logged with the file and reason.

Each image is transformed as Caffe's TransformationParameter does: ``(pixel - mean_value[c]) · scale``.
"""
from __future__ import annotations

import functools
import logging
import math
import os
from typing import Iterator, Sequence

import cv2
import numpy as np
import torch

from ..runtime.workers import Deferred, WorkerError, start_worker, worker_context
from .datasets import TARGETS, StereoDataset
from .formats import DataError
from .sampling import epoch_order

__all__ = ["STATE_FORMAT", "BatchPositions", "StereoBatches", "StereoStream", "collate"]

log = logging.getLogger("msfnet_caffe.data")

STATE_FORMAT = "msfnet_caffe.stereo_data/1"


class StereoStream(torch.utils.data.Dataset):
    """Item ``k`` of the endless stream (see the module docstring): a sample dict plus ``skipped``, a list of
    (index, id, message) of the samples skipped to deliver it."""

    def __init__(self, dataset: StereoDataset, *, shuffle: bool = False, skip_bad: bool = False,
                 scale: float = 1.0, mean_value: Sequence[float] = ()):
        if len(mean_value) not in (0, 1, 3):
            raise ValueError(f"mean_value is given once or once per channel (3), got {len(mean_value)} values")
        self.dataset = dataset
        self.shuffle = bool(shuffle)
        self.skip_bad = bool(skip_bad)
        self.scale = float(scale)
        self.mean = None if not len(mean_value) else torch.tensor(
            [float(m) for m in mean_value] * (3 if len(mean_value) == 1 else 1)).view(3, 1, 1)
        self._order: tuple[int, np.ndarray] | None = None

    @property
    def seed(self) -> int:
        return self.dataset.seed

    def locate(self, item: int) -> tuple[int, int]:
        """(epoch, sample index) of stream item ``item``."""
        size = len(self.dataset)
        epoch, position = divmod(item, size)
        if self._order is None or self._order[0] != epoch:
            self._order = (epoch, epoch_order(self.seed, epoch, size, self.shuffle))
        return epoch, int(self._order[1][position])

    def __getitem__(self, item: int) -> dict:
        skipped = []
        for attempt in range(len(self.dataset)):
            epoch, index = self.locate(item + attempt)
            try:
                sample = self.dataset.get(index, epoch)
                break
            except DataError as error:
                if not self.skip_bad:
                    raise
                skipped.append((index, self.dataset.samples[index].id, str(error)))
        else:
            raise DataError(self.dataset.samples[0].left.parent, f"every one of the {len(self.dataset)} samples "
                                                                 f"failed to load; the last: {skipped[-1][2]}")
        for view in ("left", "right"):
            image = sample[view]
            if self.mean is not None:
                image = image - self.mean
            sample[view] = image * self.scale if self.scale != 1.0 else image
        sample["skipped"] = skipped
        return sample


class _LoaderItems(torch.utils.data.Dataset):
    """The stream as the DataLoader reads it: a DataError becomes the item ``{"error": error}``, so that
    :class:`StereoBatches` raises it as it is (the DataLoader would re-raise it as a RuntimeError holding a
    worker's traceback). In a worker process, the first item sets the worker's thread counts."""

    def __init__(self, stream: StereoStream):
        self.stream = stream
        self._threads_set = False

    def __getitem__(self, item: int) -> dict:
        if not self._threads_set and torch.utils.data.get_worker_info() is not None:
            # One thread per worker process: the workers already run in parallel, and OpenCV's or torch's own
            # thread pools inside each would oversubscribe the cores.
            torch.set_num_threads(1)
            cv2.setNumThreads(1)
            self._threads_set = True
        try:
            return self.stream[item]
        except DataError as error:
            return {"error": error}


def collate(items: list[dict]) -> dict:
    """Stacks the tensors of the items (``index`` into an int64 tensor); ``id`` and ``skipped`` become lists. An
    item that failed makes the batch ``{"error": its DataError}``."""
    for item in items:
        if "error" in item:
            return {"error": item["error"]}
    batch = {key: torch.stack([item[key] for item in items]) for key in ("left", "right", *TARGETS)
             if key in items[0]}
    batch["index"] = torch.tensor([item["index"] for item in items], dtype=torch.int64)
    batch["id"] = [item["id"] for item in items]
    batch["skipped"] = [entry for item in items for entry in item["skipped"]]
    return batch


class BatchPositions(torch.utils.data.Sampler):
    """The endless sequence of batches of stream items for one rank (see the module docstring); ``start`` is
    read when iteration begins, so a resumed loader starts anew from it."""

    def __init__(self, batch_size: int, start: int = 0, rank: int = 0, world_size: int = 1):
        if batch_size < 1 or world_size < 1 or not 0 <= rank < world_size:
            raise ValueError(f"need batch_size >= 1 and 0 <= rank < world_size, got {batch_size}, {rank}, "
                             f"{world_size}")
        self.batch_size, self.start, self.rank, self.world_size = batch_size, start, rank, world_size

    def __iter__(self) -> Iterator[list[int]]:
        first = self.start + self.rank * self.batch_size
        step = self.batch_size * self.world_size
        batch = 0
        while True:
            base = first + batch * step
            yield list(range(base, base + self.batch_size))
            batch += 1


class StereoBatches:
    """Batches of a dataset for one rank, from a torch DataLoader with ``num_workers`` persistent worker
    processes (0: in the calling process) keeping about ``prefetch`` batches in flight (Caffe's
    DataParameter.prefetch).

    ``next()`` gives a dict as :func:`collate` makes it; ``state()`` / ``load_state()`` save and restore the
    position (JSON-serialisable: the items consumed by all ranks together, as epoch and position, plus the
    seed, the order, the dataset size and the skip count); ``close()`` stops the workers.
    """

    def __init__(self, dataset: StereoDataset, batch_size: int, *, shuffle: bool = False, skip_bad: bool = False,
                 num_workers: int = 0, prefetch: int = 4, scale: float = 1.0, mean_value: Sequence[float] = (),
                 rank: int = 0, world_size: int = 1, pin_memory: bool = False, name: str = "StereoData"):
        self.stream = StereoStream(dataset, shuffle=shuffle, skip_bad=skip_bad, scale=scale, mean_value=mean_value)
        self.positions = BatchPositions(batch_size, 0, rank, world_size)
        self.batch_size, self.world_size = batch_size, world_size
        self.num_workers, self.prefetch, self.pin_memory = num_workers, max(1, prefetch), pin_memory
        self.name = name
        self.consumed = 0  # stream items consumed by all ranks
        self.skipped = 0
        self._loader: torch.utils.data.DataLoader | None = None
        self._iterator = None

    @property
    def started(self) -> bool:
        """True once ``next()`` has run (the loader exists)."""
        return self._iterator is not None

    def set_shard(self, rank: int, world_size: int) -> None:
        """Loads rank ``rank``'s share of each global batch of ``world_size · batch_size`` items from now on;
        only before the first ``next()``."""
        if self.started:
            raise RuntimeError(f"{self.name}: set_shard() after the first batch")
        self.positions = BatchPositions(self.batch_size, 0, rank, world_size)
        self.world_size = world_size

    def _start(self) -> None:
        self.positions.start = self.consumed
        if self._loader is None:
            workers = self.num_workers
            items, init = _LoaderItems(self.stream), None
            if workers:
                # What the workers receive is msfnet_caffe.runtime.workers' (see there): they watch this process, leave
                # signals to it, and report a failed import as an error item instead of dying silently at start.
                items = Deferred.of_object(items, failure_key="error")
                init = functools.partial(start_worker, os.getpid())
            # The items are collated here, so that a worker needs none of this module's code but the items'.
            self._loader = torch.utils.data.DataLoader(
                items, batch_sampler=self.positions, num_workers=workers, collate_fn=list,
                pin_memory=self.pin_memory, worker_init_fn=init,
                multiprocessing_context=worker_context() if workers else None,
                persistent_workers=workers > 0,
                prefetch_factor=math.ceil(self.prefetch / workers) if workers else None)
        self._iterator = iter(self._loader)

    def next(self) -> dict:
        """The next batch; a DataError of a sample as it was raised, a failed or dead worker as one WorkerError
        naming this loader and carrying the worker's own error."""
        if self._iterator is None:
            self._start()
        try:
            items = next(self._iterator)
        except RuntimeError as error:
            if not self.num_workers or isinstance(error, WorkerError):
                raise
            # The DataLoader's word for a worker that died (killed, crashed) or raised an error it re-raises as
            # RuntimeError.
            raise WorkerError(f"{self.name}: a data worker failed: {error}") from None
        batch = collate(items)
        if isinstance(batch.get("error"), WorkerError):
            error = batch["error"]
            raise WorkerError(f"{self.name}: {error}", error.worker_traceback)
        if "error" in batch:
            raise batch["error"]
        self.consumed += self.batch_size * self.world_size
        for index, sample_id, message in batch["skipped"]:
            self.skipped += 1
            log.warning("%s: skipped sample %d (%s): %s; %d skipped so far", self.name, index, sample_id, message,
                        self.skipped)
        return batch

    def __iter__(self):
        return self

    def __next__(self) -> dict:
        return self.next()

    def state(self) -> dict:
        size = len(self.stream.dataset)
        epoch, position = divmod(self.consumed, size)
        return {"format": STATE_FORMAT, "seed": self.stream.seed, "shuffle": self.stream.shuffle,
                "dataset_size": size, "epoch": epoch, "position": position, "skipped": self.skipped}

    def load_state(self, state: dict) -> None:
        """Restores a :meth:`state`; ValueError if it is malformed or was saved for another seed, order or
        dataset size (resuming would then not continue the same stream)."""
        if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
            raise ValueError(f"not a stereo data state (expected format {STATE_FORMAT!r}): {state!r}")
        expected = {"seed": self.stream.seed, "shuffle": self.stream.shuffle, "dataset_size": len(self.stream.dataset)}
        for key, value in expected.items():
            if state.get(key) != value:
                raise ValueError(f"the data state was saved with {key} {state.get(key)!r}, this data "
                                 f"has {value!r}")
        for key in ("epoch", "position", "skipped"):
            if not isinstance(state.get(key), int) or isinstance(state.get(key), bool) or state[key] < 0:
                raise ValueError(f"data state field {key!r} must be an integer >= 0, got "
                                 f"{state.get(key)!r}")
        if state["position"] >= expected["dataset_size"]:
            raise ValueError(f"data state position {state['position']} is not below the dataset size "
                             f"{expected['dataset_size']}")
        self.consumed = state["epoch"] * expected["dataset_size"] + state["position"]
        self.skipped = state["skipped"]
        if self._iterator is not None:
            self._start()  # drops the batches prefetched from the old position

    def close(self) -> None:
        """Stops the worker processes (a later ``next()`` starts new ones)."""
        iterator, self._iterator, self._loader = self._iterator, None, None
        if iterator is not None and hasattr(iterator, "_shutdown_workers"):
            iterator._shutdown_workers()

    def __del__(self):
        try:
            self.close()
        except Exception:  # interpreter shutdown: the workers are daemonic and go with the process
            pass
