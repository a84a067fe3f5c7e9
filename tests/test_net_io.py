"""net_io: Caffe's CopyTrainedLayersFrom and ToProto on the golden cases recorded with real Caffe."""
from __future__ import annotations

import logging
import re

import numpy as np
import pytest
import torch
from golden import all_cases

from msfnet_caffe.files.caffemodel import (
    CaffeLayer,
    CaffeModel,
    CaffeModelFormatError,
    CaffeWeightsError,
    encode_caffemodel,
    read_caffemodel,
    write_caffemodel,
)
from msfnet_caffe.net import Net
from msfnet_caffe.net_io import copy_from, save

WEIGHT_CASES = [c for c in all_cases() if c.kind == "layer" and (c.path / "weights.caffemodel").exists()]
IDS = [c.name for c in WEIGHT_CASES]


def case_named(name):
    return next(c for c in all_cases() if c.name == name)


@pytest.mark.parametrize("case", WEIGHT_CASES, ids=IDS)
def test_copy_from_matches_caffe_params_bit_for_bit(case):
    net = Net(case.path / "net.prototxt", "TEST")
    summary = copy_from(net, case.path / "weights.caffemodel")
    assert summary.missing == []
    assert sorted(summary.copied) == sorted(net.params)
    z = case.arrays
    for layer, blobs in net.params.items():
        for i, blob in enumerate(blobs):
            expected = z[f"param/{layer}/{i}"]
            got = blob.detach().numpy()
            assert got.dtype == expected.dtype and got.shape == expected.shape
            assert got.tobytes() == expected.tobytes(), f"{case.name}: {layer}/{i}"


@pytest.mark.parametrize("case", WEIGHT_CASES, ids=IDS)
def test_save_round_trips(case, tmp_path):
    net = Net(case.path / "net.prototxt", "TEST")
    copy_from(net, case.path / "weights.caffemodel")
    out = tmp_path / "saved.caffemodel"
    save(net, out)
    model = read_caffemodel(out)
    assert model.name == net.name
    assert model.layer_names == net.layer_names
    for saved, layer in zip(model.layers, net.layers):
        assert saved.type == layer.spec.type
        assert saved.bottoms == list(layer.spec.bottoms) and saved.tops == list(layer.spec.tops)
        assert saved.phase == 1
        assert len(saved.blobs) == len(layer.blobs)
        for blob, param in zip(saved.blobs, layer.blobs):
            assert blob.dtype == np.float32 and blob.tobytes() == param.detach().numpy().tobytes()
    # The Caffe-written original and ours agree on every layer both have.
    original = read_caffemodel(case.path / "weights.caffemodel")
    for layer in model.layers:
        source = original.layer(layer.name)
        assert source.type == layer.type
        if not any(split.type == "Split" for split in original.layers):  # Caffe's Splits rename bottoms
            assert (source.bottoms, source.tops) == (layer.bottoms, layer.tops)
        assert all(a.tobytes() == b.tobytes() for a, b in zip(source.blobs, layer.blobs))
    # And what we wrote loads back into a fresh net.
    fresh = Net(case.path / "net.prototxt", "TEST", seed=7)
    copy_from(fresh, out)
    for name, blobs in fresh.params.items():
        for a, b in zip(blobs, net.params[name]):
            assert torch.equal(a, b)


def test_save_is_atomic_and_leaves_no_temporary(tmp_path):
    case = case_named("conv_k3s1p1")
    net = Net(case.path / "net.prototxt")
    out = tmp_path / "w.caffemodel"
    out.write_bytes(b"old")
    save(net, out)
    assert read_caffemodel(out).layer_names == ["data", "conv"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["w.caffemodel"]


def test_shape_mismatch_names_layer_blob_and_both_shapes():
    case = case_named("conv_k3s1p1")
    text = (case.path / "net.prototxt").read_text().replace("num_output: 6", "num_output: 7")
    net = Net(text, "TEST")
    before = [p.detach().clone() for p in net.params["conv"]]
    with pytest.raises(CaffeWeightsError, match=re.escape(
            "cannot copy blob 0 of layer 'conv': shape mismatch: the net's shape is 7 4 3 3 (252), "
            "the weights file's shape is 6 4 3 3 (216)")):
        copy_from(net, case.path / "weights.caffemodel")
    assert all(torch.equal(a, b) for a, b in zip(before, net.params["conv"]))  # nothing copied
    assert issubclass(CaffeWeightsError, ValueError)


def test_blob_count_mismatch():
    case = case_named("conv_k3s1p1")
    text = (case.path / "net.prototxt").read_text().replace("num_output: 6", "num_output: 6 bias_term: false")
    net = Net(text, "TEST")
    with pytest.raises(CaffeWeightsError, match="incompatible number of blobs for layer 'conv': the net has 1, "
                                                "the weights file has 2"):
        copy_from(net, case.path / "weights.caffemodel")


def test_truncated_file_error_propagates(tmp_path):
    case = case_named("conv_k3s1p1")
    data = (case.path / "weights.caffemodel").read_bytes()
    bad = tmp_path / "cut.caffemodel"
    bad.write_bytes(data[:-7])
    net = Net(case.path / "net.prototxt")
    with pytest.raises(CaffeModelFormatError, match=re.escape(str(bad)) + ".*truncated"):
        copy_from(net, bad)
    with pytest.raises(FileNotFoundError):
        copy_from(net, tmp_path / "none.caffemodel")


def test_ignored_missing_legacy_shapes_and_bytes(caplog):
    case = case_named("conv_k3s1p1")
    net = Net(case.path / "net.prototxt")
    init = [p.detach().clone() for p in net.params["conv"]]
    model = CaffeModel("m", [CaffeLayer("extra", "ReLU"), CaffeLayer("data", "Input")])
    with caplog.at_level(logging.INFO, logger="msfnet_caffe.net_io"):
        summary = copy_from(net, model)
    assert (summary.copied, summary.ignored, summary.missing) == ([], ["extra"], ["conv"])
    assert "Layer conv is not in" in caplog.text and "keeps its initialisation" in caplog.text
    assert all(torch.equal(a, b) for a, b in zip(init, net.params["conv"]))
    # The bias stored with the legacy 4-D (1, 1, 1, N) shape is accepted, as Caffe accepts it.
    weights = read_caffemodel(case.path / "weights.caffemodel")
    conv = weights.layer("conv")
    # (the reader sets blob_legacy_dims when a blob uses num/channels/height/width; set here by hand)
    model = read_caffemodel(encode_caffemodel(
        [CaffeLayer("conv", "Convolution", blobs=[conv.blobs[0], conv.blobs[1].reshape(1, 1, 1, 6)])]))
    assert model.layers[0].blob_legacy_dims == [False, False]
    model.layers[0].blob_legacy_dims = [False, True]
    summary = copy_from(net, model)
    assert summary.copied == ["conv"]
    assert net.params["conv"][1].detach().numpy().tobytes() == conv.blobs[1].tobytes()
    # Without the legacy flag the 4-D shape is a mismatch.
    model.layers[0].blob_legacy_dims = [False, False]
    with pytest.raises(CaffeWeightsError, match="blob 1 of layer 'conv'"):
        copy_from(net, model)
    # Bytes work too.
    assert copy_from(net, (case.path / "weights.caffemodel").read_bytes()).copied == ["conv"]


def test_shared_parameter_takes_the_later_file_layer(tmp_path):
    text = """
name: "shared"
layer { name: "data" type: "Input" top: "data" input_param { shape { dim: 1 dim: 2 dim: 5 dim: 5 } } }
layer { name: "a" type: "Convolution" bottom: "data" top: "a" param { name: "w" }
        convolution_param { num_output: 3 kernel_size: 3 bias_term: false } }
layer { name: "b" type: "Convolution" bottom: "data" top: "b" param { name: "w" }
        convolution_param { num_output: 3 kernel_size: 3 bias_term: false } }
"""
    net = Net(text)
    assert net.params["a"][0] is net.params["b"][0]
    wa = np.full((3, 2, 3, 3), 1.0, np.float32)
    wb = np.full((3, 2, 3, 3), 2.0, np.float32)
    path = tmp_path / "w.caffemodel"
    write_caffemodel(path, [("b", "Convolution", [wb]), ("a", "Convolution", [wa])])
    copy_from(net, path)
    assert (net.params["b"][0] == 1.0).all()  # 'a' comes later in the file
    write_caffemodel(path, [("a", "Convolution", [wa]), ("b", "Convolution", [wb])])
    copy_from(net, path)
    assert (net.params["a"][0] == 2.0).all()


SOLVER_MODEL_FILES = [path for case in all_cases() if case.kind == "solver"
                      for path in sorted(case.path.glob("*.caffemodel"))]


@pytest.mark.parametrize("path", SOLVER_MODEL_FILES, ids=[f"{p.parent.name}/{p.name}" for p in SOLVER_MODEL_FILES])
def test_copy_from_loads_the_solver_cases_files(path):
    """The solver cases' initial weights and snapshots load into their TRAIN nets: every layer of meta.params,
    with its Caffe shapes, bit for bit."""
    case = case_named(path.parent.name)
    net = Net(case.path / "net.prototxt", "TRAIN")
    summary = copy_from(net, path)
    assert summary.missing == [] and sorted(summary.copied) == sorted(case.meta["params"])
    file_blobs = read_caffemodel(path).params()
    for layer, shapes in case.meta["params"].items():
        assert [list(p.shape) for p in net.params[layer]] == [list(s) for s in shapes]
        for param, blob in zip(net.params[layer], file_blobs[layer]):
            assert param.detach().numpy().tobytes() == blob.tobytes()


def test_copy_from_shared_layers_and_parameter_dtype():
    case = case_named("dispnet_mini")
    net = Net(case.path / "net.prototxt", "TEST").double()
    summary = copy_from(net, case.path / "weights.caffemodel")
    assert summary.missing == []
    z = case.arrays
    for layer, blobs in net.params.items():
        for i, blob in enumerate(blobs):
            assert blob.dtype == torch.float64  # converted to the parameter's dtype
            assert torch.equal(blob.detach(), torch.from_numpy(z[f"param/{layer}/{i}"]).double())
    # The shared weights (ParamSpec name) are stored in both layers of the file, identically.
    weights = read_caffemodel(case.path / "weights.caffemodel")
    assert all(a.tobytes() == b.tobytes() for a, b in zip(weights.layer("conv1_l").blobs,
                                                          weights.layer("conv1_r").blobs))


def test_repeated_file_layer_is_checked_every_time_and_the_last_wins():
    case = case_named("conv_k3s1p1")
    net = Net(case.path / "net.prototxt")
    weight, bias = (p.detach().numpy() for p in net.params["conv"])
    zeros = CaffeLayer("conv", "Convolution", blobs=[np.zeros_like(weight), np.zeros_like(bias)])
    ones = CaffeLayer("conv", "Convolution", blobs=[np.ones_like(weight), np.ones_like(bias)])
    summary = copy_from(net, read_caffemodel(encode_caffemodel([zeros, ones])))
    assert summary.copied == ["conv"]
    assert all((p == 1).all() for p in net.params["conv"])
    # An earlier occurrence that does not fit is an error even when the last one fits; nothing is copied.
    bad = CaffeLayer("conv", "Convolution", blobs=[np.zeros((6, 4, 3, 2), np.float32), np.zeros_like(bias)])
    with pytest.raises(CaffeWeightsError, match=re.escape(
            "cannot copy blob 0 of layer 'conv': shape mismatch: the net's shape is 6 4 3 3 (216), the weights "
            "file's shape is 6 4 3 2 (144)")):
        copy_from(net, read_caffemodel(encode_caffemodel([bad, zeros])))
    assert all((p == 1).all() for p in net.params["conv"])
