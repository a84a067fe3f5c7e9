"""Batches: the same for 0 and 2 worker processes, exact resumption from a state, batches spanning epochs,
sharding across ranks, skipping bad samples (counted and logged), and the errors of each."""
from __future__ import annotations

import json
import logging
import multiprocessing

import cv2
import numpy as np
import pytest
import torch

from msfnet_caffe.data.datasets import FlyingThings3D
from msfnet_caffe.data.formats import DataError
from msfnet_caffe.data.sampling import epoch_order
from msfnet_caffe.data.stream import BatchPositions, StereoBatches, StereoStream
from msfnet_caffe.runtime.workers import worker_context
from msfnet_caffe.data.testing import write_sceneflow_tree

SEED = 11


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    root = tmp_path_factory.mktemp("sceneflow")
    write_sceneflow_tree(root, {"TRAIN": 5}, height=12, width=20)
    return root


def dataset(root, **options):
    return FlyingThings3D(root, crop_size=(8, 12), random_crop=True, seed=SEED, **options)


def take(batches, count):
    out = [batches.next() for _ in range(count)]
    return out


def assert_same(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x["id"] == y["id"] and torch.equal(x["index"], y["index"])
        for key in ("left", "right", "disparity"):
            assert torch.equal(x[key], y[key]), key


def test_stream_items_follow_the_epoch_order_and_batches_span_epochs(root):
    stream = StereoStream(dataset(root), shuffle=True)
    for item in range(12):
        epoch, position = divmod(item, 5)
        assert stream.locate(item) == (epoch, int(epoch_order(SEED, epoch, 5, True)[position]))
    batches = StereoBatches(dataset(root), 3, shuffle=True)
    got = take(batches, 4)  # 12 items: epochs 0, 1 and two items of epoch 2
    indices = torch.cat([b["index"] for b in got]).tolist()
    expected = [int(epoch_order(SEED, k // 5, 5, True)[k % 5]) for k in range(12)]
    assert indices == expected
    assert sorted(indices[:5]) == list(range(5)) and sorted(indices[5:10]) == list(range(5))
    data = dataset(root)
    assert torch.equal(got[1]["left"][2], data.get(expected[5], epoch=1)["left"])  # item 5: epoch 1's crop
    assert got[0]["left"].shape == (3, 3, 8, 12) and got[0]["disparity"].shape == (3, 1, 8, 12)


def test_same_batches_for_zero_and_two_workers(root):
    # OpenCV's thread pool running in this process: a plain fork of it could hang a worker (hence forkserver).
    cv2.GaussianBlur(np.zeros((1024, 1024), np.float32), (31, 31), 5)
    serial = StereoBatches(dataset(root), 2, shuffle=True, num_workers=0)
    parallel = StereoBatches(dataset(root), 2, shuffle=True, num_workers=2, prefetch=3)
    try:
        assert_same(take(serial, 7), take(parallel, 7))
        assert parallel._loader.multiprocessing_context.get_start_method() != "fork"
        assert worker_context().get_start_method() in ("forkserver", "spawn")
    finally:
        parallel.close()


def test_resume_from_state_gives_the_following_batches(root):
    reference = take(StereoBatches(dataset(root), 2, shuffle=True), 8)
    first = StereoBatches(dataset(root), 2, shuffle=True, num_workers=2)
    try:
        assert_same(take(first, 3), reference[:3])
        state = json.loads(json.dumps(first.state()))  # JSON-serialisable
        assert state == {"format": "msfnet_caffe.stereo_data/1", "seed": SEED, "shuffle": True, "dataset_size": 5,
                         "epoch": 1, "position": 1, "skipped": 0}
        assert_same(take(first, 2), reference[3:5])
        first.load_state(state)  # a running loader drops what it prefetched and starts from the state
        assert_same(take(first, 5), reference[3:8])
    finally:
        first.close()
    resumed = StereoBatches(dataset(root), 2, shuffle=True)
    resumed.load_state(state)
    assert_same(take(resumed, 5), reference[3:8])


@pytest.mark.parametrize("change, message", [
    ({"seed": 3}, "saved with seed 3, this data has 11"),
    ({"shuffle": False}, "saved with shuffle False"),
    ({"dataset_size": 6}, "saved with dataset_size 6"),
    ({"format": "x"}, "not a stereo data state"),
    ({"position": 5}, "position 5 is not below the dataset size 5"),
    ({"epoch": -1}, "'epoch' must be an integer >= 0"),
    ({"skipped": 1.5}, "'skipped' must be an integer >= 0"),
])
def test_bad_states(root, change, message):
    batches = StereoBatches(dataset(root), 2, shuffle=True)
    state = {**batches.state(), **change}
    with pytest.raises(ValueError, match=message):
        batches.load_state(state)


def test_shards_make_up_the_global_batch(root):
    whole = take(StereoBatches(dataset(root), 4, shuffle=True), 3)
    ranks = [StereoBatches(dataset(root), 2, shuffle=True, rank=r, world_size=2) for r in range(2)]
    parts = [take(r, 3) for r in ranks]
    for b in range(3):
        for key in ("index", "left", "disparity"):
            assert torch.equal(torch.cat([parts[0][b][key], parts[1][b][key]]), whole[b][key])
    assert ranks[0].state() == ranks[1].state() and ranks[0].state()["position"] == 12 % 5
    assert list(next(iter(BatchPositions(2, start=6, rank=1, world_size=2)))) == [8, 9]


def test_skip_bad_samples_counts_and_logs(root, tmp_path, caplog):
    write_sceneflow_tree(tmp_path, {"TRAIN": 5}, height=12, width=20)
    broken = FlyingThings3D(tmp_path).samples[2]
    broken.right.write_bytes(b"not an image")
    reference = take(StereoBatches(dataset(root), 5), 2)
    strict = StereoBatches(dataset(tmp_path), 5)
    with pytest.raises(DataError, match=f"{broken.right}: cannot be decoded"):
        strict.next()
    parallel_strict = StereoBatches(dataset(tmp_path), 5, num_workers=2)
    try:
        with pytest.raises(DataError, match=f"{broken.right}: cannot be decoded"):
            parallel_strict.next()  # raised as a DataError, not a worker traceback
    finally:
        parallel_strict.close()
    skipping = StereoBatches(dataset(tmp_path), 5, skip_bad=True, num_workers=2, name="probe")
    try:
        with caplog.at_level(logging.WARNING, logger="msfnet_caffe.data"):
            got = take(skipping, 2)
    finally:
        skipping.close()
    # Item 2 is replaced by item 3 (the next that loads): sample 3 twice per epoch, sample 2 never.
    assert [b["index"].tolist() for b in got] == [[0, 1, 3, 3, 4]] * 2
    assert torch.equal(got[0]["left"][2], reference[0]["left"][3])
    assert skipping.skipped == 2 and skipping.state()["skipped"] == 2
    messages = [r.getMessage() for r in caplog.records]
    assert len(messages) == 2 and f"probe: skipped sample 2 ({broken.id})" in messages[0]
    assert str(broken.right) in messages[0] and messages[1].endswith("2 skipped so far")


def test_every_sample_bad(tmp_path):
    write_sceneflow_tree(tmp_path, {"TRAIN": 2}, height=6, width=8)
    for files in FlyingThings3D(tmp_path).samples:
        files.disparity.write_bytes(b"Pf\n8 6\n-1\n")
    with pytest.raises(DataError, match="every one of the 2 samples failed to load; the last: .*truncated"):
        StereoBatches(FlyingThings3D(tmp_path), 1, skip_bad=True).next()


def test_transform_and_close(root):
    plain = StereoBatches(dataset(root), 2).next()
    scaled = StereoBatches(dataset(root), 2, scale=0.5, mean_value=(10, 20, 30)).next()
    mean = torch.tensor([10.0, 20.0, 30.0]).view(1, 3, 1, 1)
    torch.testing.assert_close(scaled["left"], (plain["left"] - mean) * 0.5)
    assert torch.equal(scaled["disparity"], plain["disparity"])
    one = StereoBatches(dataset(root), 2, mean_value=(7,)).next()
    torch.testing.assert_close(one["right"], plain["right"] - 7)
    with pytest.raises(ValueError, match="mean_value is given once or once per channel"):
        StereoBatches(dataset(root), 2, mean_value=(1, 2))
    before = len(multiprocessing.active_children())
    batches = StereoBatches(dataset(root), 2, num_workers=2)
    batches.next()
    assert len(multiprocessing.active_children()) == before + 2  # persistent workers
    batches.close()
    assert len(multiprocessing.active_children()) == before
    assert np.array_equal(batches.next()["index"].numpy(), [2, 3])  # restarts where it was
    batches.close()
