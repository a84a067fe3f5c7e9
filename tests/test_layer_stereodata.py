"""StereoData in nets built from prototxt: tops and shapes, TRAIN random crops and TEST centred crops, the same
batches with and without worker processes, resumption through data_state, an end-to-end loss on NaN-masked
ground truth, and every configuration error with its file:line:column."""
from __future__ import annotations

import multiprocessing

import numpy as np
import pytest
import torch
from layer_helpers import where

import msfnet_caffe.layers  # noqa: F401  (registers the layer types)
from msfnet_caffe.data.datasets import KITTI2015, SyntheticStereo
from msfnet_caffe.data.formats import DataError
from msfnet_caffe.data.sampling import centre_origin, crop_origin, epoch_order
from msfnet_caffe.data.synthetic import generate
from msfnet_caffe.data.testing import write_kitti_tree, write_sceneflow_tree
from msfnet_caffe.layers.base import LayerError
from msfnet_caffe.net import Net
from msfnet_caffe.proto import SchemaError, parse

HEIGHT, WIDTH = 24, 48


@pytest.fixture(scope="module")
def synthetic_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic")
    generate(root, train=5, test=2, height=HEIGHT, width=WIDTH, seed=1, workers=1)
    return root


def data_layer(root, body="", tops=("left", "right", "disp"), extra=""):
    lines = "".join(f'  top: "{t}"\n' for t in tops)
    return (f'layer {{\n  name: "data"\n  type: "StereoData"\n{lines}{extra}  stereo_data_param {{\n'
            f'    root: "{root}"\n{body}  }}\n}}\n')


def net_of(text, phase="TRAIN"):
    return Net(parse(text, "net.prototxt"), phase)


def expected_sample(dataset, index, epoch, crop, random):
    full = dataset.get(index)
    frame = tuple(full["left"].shape[1:])
    y0, x0 = crop_origin(7, epoch, index, frame, crop) if random else centre_origin(frame, crop)
    return {k: v[:, y0:y0 + crop[0], x0:x0 + crop[1]] for k, v in full.items() if torch.is_tensor(v)}


def test_train_random_crops_test_centred_crops(synthetic_root):
    body = "    batch_size: 2\n    crop_height: 16\n    crop_width: 32\n    shuffle: true\n    seed: 7\n" \
           "    num_workers: 0\n"
    text = data_layer(synthetic_root, body, tops=("left", "right", "disp", "noc", "obj"))
    net = net_of(text, "TRAIN")
    assert net.blob_shapes == {"left": (2, 3, 16, 32), "right": (2, 3, 16, 32), "disp": (2, 1, 16, 32),
                               "noc": (2, 1, 16, 32), "obj": (2, 1, 16, 32)}
    assert sorted(net.outputs) == ["disp", "left", "noc", "obj", "right"] and not net.fed_blobs
    full = SyntheticStereo(synthetic_root)
    order = list(epoch_order(7, 0, 5, True)) + list(epoch_order(7, 1, 5, True))
    for batch in range(3):
        out = net()
        for j in range(2):
            item = 2 * batch + j
            expected = expected_sample(full, int(order[item]), item // 5, (16, 32), random=True)
            for top, key in (("left", "left"), ("right", "right"), ("disp", "disparity"),
                             ("noc", "disparity_noc"), ("obj", "obj_map")):
                torch.testing.assert_close(out[top][j], expected[key], equal_nan=True, rtol=0, atol=0)
    test_body = body.replace("shuffle: true", "split: TEST")
    test_net = net_of(data_layer(synthetic_root, test_body, extra="  include { phase: TEST }\n"), "TEST")
    out = test_net()
    full_test = SyntheticStereo(synthetic_root, "TEST")
    for j in range(2):
        expected = expected_sample(full_test, j, 0, (16, 32), random=False)
        assert torch.equal(out["left"][j], expected["left"]) and torch.equal(out["disp"][j], expected["disparity"])
    assert torch.equal(test_net()["left"], out["left"])  # TEST: 2 samples, batch 2, centred: the same again


def test_full_frames_and_phase_selection(synthetic_root):
    both = (data_layer(synthetic_root, "    num_workers: 0\n", extra="  include { phase: TRAIN }\n")
            .replace('name: "data"', 'name: "train_data"')
            + data_layer(synthetic_root, "    split: TEST\n    num_workers: 0\n", extra="  include { phase: TEST }\n"))
    net = net_of(both, "TEST")
    assert net.layer_names == ["data"] and net.blob_shapes["left"] == (1, 3, HEIGHT, WIDTH)
    out = net()
    assert torch.equal(out["disp"][0], SyntheticStereo(synthetic_root, "TEST").get(0)["disparity"])


def test_workers_give_the_same_batches_and_start_lazily(synthetic_root):
    body = "    batch_size: 2\n    crop_height: 16\n    crop_width: 32\n    shuffle: true\n    seed: 3\n"
    before = len(multiprocessing.active_children())
    parallel = net_of(data_layer(synthetic_root, body + "    num_workers: 2\n"))
    assert len(multiprocessing.active_children()) == before  # building a net starts no process
    serial = net_of(data_layer(synthetic_root, body + "    num_workers: 0\n"))
    try:
        for _ in range(4):
            a, b = parallel(), serial()
            assert all(torch.equal(a[k], b[k]) for k in ("left", "right", "disp"))
        assert len(multiprocessing.active_children()) == before + 2
    finally:
        parallel.layer("data").close()
    assert len(multiprocessing.active_children()) == before


def test_data_state_resumes_the_following_batches(synthetic_root):
    text = data_layer(synthetic_root, "    batch_size: 2\n    crop_height: 8\n    crop_width: 16\n    shuffle: true\n"
                                      "    num_workers: 0\n")
    reference = net_of(text)
    batches = [reference()["left"] for _ in range(6)]
    first = net_of(text)
    for _ in range(4):
        first()
    state = first.layer("data").data_state()
    assert (state["epoch"], state["position"], state["seed"], state["dataset_size"]) == (1, 3, 0, 5)
    resumed = net_of(text)
    resumed.layer("data").load_data_state(state)
    assert torch.equal(resumed()["left"], batches[4]) and torch.equal(resumed()["left"], batches[5])
    other = net_of(text.replace("shuffle: true", "shuffle: true\n    seed: 1"))
    with pytest.raises(LayerError, match="the data state was saved with seed 0, this data has 1") as info:
        other.layer("data").load_data_state(state)
    assert str(info.value).startswith("net.prototxt:1:7: layer 'data' (StereoData): the data state")


def test_loss_on_nan_masked_ground_truth_end_to_end(tmp_path):
    write_kitti_tree(tmp_path, training=3, testing=0, height=16, width=24)
    listing = tmp_path / "train.txt"
    listing.write_text("training/000000_10\ntraining/000002_10\n")
    text = data_layer(tmp_path, f'    dataset: KITTI2015\n    list_file: "{listing}"\n    batch_size: 2\n'
                                '    num_workers: 0\n    scale: 0.00392156862745098\n') + """
layer { name: "conv" type: "Convolution" bottom: "left" top: "pred"
  convolution_param { num_output: 1 kernel_size: 1 weight_filler { type: "constant" value: 30 } } }
layer { name: "loss" type: "L1Loss" bottom: "pred" bottom: "disp" top: "loss" }
layer { name: "silence" type: "Silence" bottom: "right" }
"""
    net = net_of(text)
    out = net()
    data = KITTI2015(tmp_path, list_file=listing)
    disparity = torch.stack([data.get(i)["disparity"] for i in range(2)])
    assert torch.equal(torch.isnan(net.blobs["disp"]), torch.isnan(disparity)) and torch.isnan(disparity).any()
    prediction = 30 * net.blobs["left"].sum(1, keepdim=True)
    valid = ~torch.isnan(disparity)
    expected = (prediction - disparity)[valid].abs().sum() / 2  # the fork's L1Loss: sum over valid / batch
    torch.testing.assert_close(out["loss"], expected)
    assert net.blobs["left"].max() <= 1.0  # scale applied
    net.loss().backward()
    assert torch.isfinite(net.params["conv"][0].grad).all()


def test_sceneflow_and_kitti_tops(tmp_path):
    arrays = write_sceneflow_tree(tmp_path / "sf")
    net = net_of(data_layer(tmp_path / "sf", "    dataset: SCENEFLOW\n    pass: FINAL\n    num_workers: 0\n"))
    out = net()
    first = sorted(i for i in arrays if i.startswith("TRAIN"))[0]
    expected = 255 - torch.from_numpy(arrays[first]["left"].transpose(2, 0, 1).astype(np.float32))
    assert torch.equal(out["left"][0], expected)
    write_kitti_tree(tmp_path / "kitti")
    net = net_of(data_layer(tmp_path / "kitti", "    dataset: KITTI2015\n    split: TEST\n    num_workers: 0\n",
                            tops=("l", "r")))
    assert net.blob_shapes["l"] == (1, 3, 20, 36) and set(net()) == {"l", "r"}
    five = net_of(data_layer(tmp_path / "kitti", "    dataset: KITTI2015\n    num_workers: 0\n",
                             tops=("l", "r", "d", "noc", "obj")))
    assert torch.equal(five()["obj"][0], KITTI2015(tmp_path / "kitti").get(0)["obj_map"])


def test_bad_sample_in_forward_and_skipping(synthetic_root, tmp_path):
    root = tmp_path / "copy"
    generate(root, train=3, test=0, height=HEIGHT, width=WIDTH, seed=1, workers=1)
    broken = SyntheticStereo(root).samples[0].disparity
    broken.write_bytes(b"PF\n1 1\n-1\n" + bytes(12))  # three channels
    body = "    num_workers: 0\n    crop_height: 8\n    crop_width: 8\n"
    net = net_of(data_layer(root, body))
    with pytest.raises(DataError, match=f"{broken}: a disparity PFM has one channel"):
        net()
    skipping = net_of(data_layer(root, body + "    skip_bad_samples: true\n"))
    skipping()
    assert skipping.layer("data").skipped == 1 and skipping.layer("data").data_state()["skipped"] == 1


def error_of(text, phase="TRAIN"):
    with pytest.raises((LayerError, SchemaError)) as info:
        net_of(text, phase)
    return str(info.value)


def test_configuration_errors_name_the_place(synthetic_root, tmp_path):
    root = synthetic_root
    text = 'layer {\n  name: "data"\n  type: "StereoData"\n  top: "a"\n  top: "b"\n  stereo_data_param { }\n}\n'
    assert error_of(text).startswith(f"{where(text, 'stereo_data_param')}: layer 'data' (StereoData): "
                                     "stereo_data_param needs root")
    cases = [
        ("    split: TEST\n    list_file: \"x.txt\"\n", "split: TEST", "give list_file or split, not both"),
        ("    pass: FINAL\n", "pass: FINAL", "SYNTHETIC has only the pass CLEAN"),
        ("    dataset: KITTI2015\n    pass: CLEAN\n", "pass: CLEAN", "KITTI2015 has no pass"),
        ("    crop_height: 8\n", "crop_height", "crop_height and crop_width are both set or both 0"),
        ("    batch_size: 0\n", "batch_size", "batch_size must be at least 1"),
        ("    mean_value: 1\n    mean_value: 2\n", "mean_value", "mean_value is given once or once per channel"),
    ]
    for body, field, message in cases:
        text = data_layer(root, body)
        assert error_of(text).startswith(f"{where(text, field)}: layer 'data' (StereoData): {message}"), body
    too_small = net_of(data_layer(root, "    crop_height: 32\n    crop_width: 8\n    num_workers: 0\n"))
    with pytest.raises(DataError, match="is 24x48 \\(HxW\\), smaller than the crop 32x8"):
        too_small()  # frames are read at the first forward
    text = data_layer(tmp_path / "missing")
    assert error_of(text).startswith(f"{where(text, 'root:')}: layer 'data' (StereoData): {tmp_path / 'missing'}: "
                                     "no such directory")
    listing = tmp_path / "bad.txt"
    listing.write_text("TRAIN/A/0000/0000\nnonsense\n")
    text = data_layer(root, f'    list_file: "{listing}"\n')
    assert error_of(text).startswith(f"{where(text, 'list_file')}: layer 'data' (StereoData): {listing}:2: "
                                     "'nonsense' is not a sample id")
    write_sceneflow_tree(tmp_path / "sf", {"TRAIN": 1})
    text = data_layer(tmp_path / "sf", "    dataset: SCENEFLOW\n", tops=("l", "r", "d", "noc"))
    assert error_of(text).startswith(f"{where(text, 'top:')}: layer 'data' (StereoData): 4 tops, but SCENEFLOW here "
                                     "has disparity: at most 3 tops (left, right, disparity)")
    write_kitti_tree(tmp_path / "kitti", training=0, testing=1)
    text = data_layer(tmp_path / "kitti", "    dataset: KITTI2015\n    split: TEST\n")
    assert "KITTI2015 here has no ground truth: at most 2 tops (left, right)" in error_of(text)
    assert "takes at least 2 top blobs, got 1" in error_of(data_layer(root, tops=("a",)))
    assert "takes exactly 0 bottom blobs" in error_of(data_layer(root, extra='  bottom: "x"\n').replace(
        'layer {\n', 'layer { name: "in" type: "Input" top: "x" input_param { shape { dim: 1 } } }\nlayer {\n', 1))
    text = data_layer(root, "    crop: 3\n")
    assert error_of(text).startswith(f"{where(text, 'crop: 3')}: StereoDataParameter has no field 'crop'")
    text = data_layer(root, "    dataset: MIDDLEBURY\n")
    assert "must be one of SYNTHETIC, SCENEFLOW, KITTI2015, got MIDDLEBURY" in error_of(text)


def test_shards_across_ranks_make_up_the_global_batch(synthetic_root):
    body = "    crop_height: 8\n    crop_width: 16\n    shuffle: true\n    num_workers: 0\n"
    whole = net_of(data_layer(synthetic_root, body + "    batch_size: 4\n"))
    ranks = [net_of(data_layer(synthetic_root, body + "    batch_size: 2\n")) for _ in range(2)]
    for rank, net in enumerate(ranks):
        net.layer("data").shard(rank, 2)
    for _ in range(2):
        expected = whole()["left"]
        assert torch.equal(torch.cat([net()["left"] for net in ranks]), expected)
    assert ranks[1].layer("data").data_state() == whole.layer("data").data_state()
    with pytest.raises(LayerError, match="shard\\(\\) goes between setup and the first forward"):
        ranks[0].layer("data").shard(0, 2)
