"""Layers without a name, as Caffe treats them (the fork's deploy files leave their Silence layers unnamed).

Caffe's Net::Init never asks for a name: such a layer's name is "" (``layer_names()``), it is logged and named
in split blobs with "", and ``CopyTrainedLayersFrom`` matches file layers to the *first* net layer of the same
name, so every file layer without a name goes to the net's first layer without a name. ``ToProto`` copies the
LayerParameter, whose name was never set, so the saved layer has no name field."""
from __future__ import annotations

import pytest
import torch

import msfnet_caffe.layers  # noqa: F401  (registers the layer types)
from msfnet_caffe.files.caffemodel import CaffeLayer, CaffeWeightsError, encode_caffemodel, read_caffemodel
from msfnet_caffe.layers.base import LayerError
from msfnet_caffe.net import Net
from msfnet_caffe.net_io import copy_from, save
from msfnet_caffe.files.protobuf_wire import length_delimited_field, string_field, varint_field

INPUT = 'layer { name: "data" type: "Input" top: "data" input_param { shape { dim: 2 dim: 3 dim: 6 dim: 6 } } }\n'
CONV = ('layer { type: "Convolution" bottom: "data" top: "conv" '
        'convolution_param { num_output: 4 kernel_size: 3 weight_filler { type: "gaussian" std: 0.5 } '
        'bias_filler { type: "constant" value: 0.25 } } }\n')
RELU = 'layer { name: "relu" type: "ReLU" bottom: "conv" top: "act" }\n'
SILENCE = 'layer { type: "Silence" bottom: "act" }\n'
OUT = ('layer { name: "out" type: "Convolution" bottom: "act" top: "out" '
       'convolution_param { num_output: 2 kernel_size: 1 weight_filler { type: "gaussian" std: 0.5 } } }\n')


def test_nameless_layers_build_and_run_with_the_name_caffe_gives_them():
    net = Net(INPUT + CONV + RELU + SILENCE + 'layer { type: "Silence" bottom: "conv" }\n', "TEST", seed=3)
    assert net.layer_names == ["data", "", "relu", "", ""]
    assert [layer.spec.index for layer in net.layers] == [0, 1, 2, 3, 4]
    assert [layer.spec.subject for layer in net.layers[1:]] == [
        "layer #1 (Convolution)", "layer 'relu' (ReLU)", "layer #3 (Silence)", "layer #4 (Silence)"]
    assert net.outputs == [] and [tuple(p.shape) for p in net.layers[1].blobs] == [(4, 3, 3, 3), (4,)]
    net(data=torch.randn(2, 3, 6, 6))
    assert net.blobs["act"].shape == (2, 4, 4, 4)
    assert net.params[""] == list(net.layers[1].blobs)  # the last nameless layer with blobs, as pycaffe's net.params
    assert [info.layer for info in net.learnable_params()] == ["", ""]


def test_caffes_split_blob_names_use_the_empty_layer_name():
    net = Net(INPUT + CONV + RELU + SILENCE + 'layer { type: "Silence" bottom: "conv" }\n', "TEST")
    assert net.split_blob_names == ["conv__0_split_0", "conv__0_split_1"]


def test_propagate_down_is_kept_per_layer_for_layers_without_a_name():
    text = (INPUT + 'layer { type: "Power" bottom: "data" top: "a" power_param { scale: 2 } propagate_down: false }\n'
            'layer { type: "Power" bottom: "data" top: "b" power_param { scale: 3 } }\n'
            'layer { name: "sum" type: "Eltwise" bottom: "a" bottom: "b" top: "s" }\n')
    net = Net(text, "TEST")
    data = torch.ones(2, 3, 6, 6, requires_grad=True)
    net(data=data)["s"].sum().backward()
    assert torch.all(data.grad == 3.0)  # only the second Power's path reaches the input


@pytest.mark.parametrize("text, message", [
    (INPUT + 'layer { type: "Convolution" bottom: "nothing" top: "c" convolution_param { num_output: 1 } }\n',
     "<string>:2:29: layer #1 (Convolution): unknown bottom blob 'nothing' (blobs so far: data)"),
    (INPUT + 'layer { type: "LRN" bottom: "data" top: "n" }\n',
     "<string>:2:7: layer #1 (LRN): the layer type LRN is defined by Caffe but not implemented here"),
    (INPUT + SILENCE.replace("act", "data") + 'layer { type: "ReLU" bottom: "data" top: "r" pooling_param { } }\n',
     "<string>:3:46: layer #2 (ReLU): sets pooling_param, which ReLU does not read (read by Pooling)"),
    (INPUT + 'layer { type: "ReLU" bottom: "data" top: "r" include { phase: TEST } exclude { phase: TRAIN } }\n',
     "<string>:2:7: layer #1 (ReLU): specify either include rules or exclude rules, not both"),
])
def test_errors_name_a_layer_without_a_name_by_its_index(text, message):
    with pytest.raises(LayerError) as info:
        Net(text, "TEST")
    assert str(info.value) == message
    assert info.value.layer_name == "" and info.value.layer_index is not None


def test_several_layers_may_be_nameless_but_a_name_is_still_given_once():
    with pytest.raises(LayerError, match=r"<string>:4:7: layer 'relu' \(ReLU\): a layer named 'relu' already exists"):
        Net(INPUT + CONV + RELU + RELU.replace('top: "act"', 'top: "act2"'), "TEST")


def test_the_saved_layer_has_no_name_field_as_caffe_writes_it():
    layer = CaffeLayer(name="", type="Silence", bottoms=["x"], phase=1)
    expected = length_delimited_field(100, string_field(2, "Silence", "type") + string_field(3, "x", "bottom")
                                      + varint_field(10, 1))
    assert encode_caffemodel([layer]) == expected
    named = CaffeLayer(name="s", type="Silence", bottoms=["x"], phase=1)
    assert encode_caffemodel([named]) == length_delimited_field(100, string_field(1, "s", "name")
                                                                + string_field(2, "Silence", "type")
                                                                + string_field(3, "x", "bottom") + varint_field(10, 1))


def test_weights_round_trip_through_a_nameless_layer_with_parameters(tmp_path):
    text = INPUT + CONV + RELU + OUT
    source = Net(text, "TEST", seed=1)
    path = tmp_path / "nameless.caffemodel"
    save(source, path)
    model = read_caffemodel(path)
    assert model.layer_names == ["data", "", "relu", "out"]
    target = Net(text, "TEST", seed=2)
    assert not torch.equal(target.layers[1].blobs[0], source.layers[1].blobs[0])
    summary = copy_from(target, path)
    assert summary.copied == ["", "out"] and summary.missing == [] and summary.ignored == []
    for mine, theirs in zip(target.layers, source.layers):
        for a, b in zip(mine.blobs, theirs.blobs):
            assert torch.equal(a, b)
    feed = torch.randn(2, 3, 6, 6)
    assert torch.equal(target(data=feed)["out"], source(data=feed)["out"])


def test_every_nameless_file_layer_goes_to_the_nets_first_nameless_layer_as_in_caffe(tmp_path):
    """With a second nameless layer (a Silence without blobs) the net cannot load its own weights file: the
    file's nameless Silence is matched to the net's first nameless layer, the Convolution, and the blob
    counts differ; Caffe's CHECK fails the same way. Nothing of the net is changed."""
    text = INPUT + CONV + RELU + 'layer { type: "Silence" bottom: "act" }\n'
    source = Net(text, "TEST", seed=1)
    path = tmp_path / "two_nameless.caffemodel"
    save(source, path)
    target = Net(text, "TEST", seed=2)
    before = [p.detach().clone() for p in target.layers[1].blobs]
    with pytest.raises(CaffeWeightsError) as info:
        copy_from(target, path)
    assert str(info.value) == (
        f"{path}: incompatible number of blobs for the layer without a name (copied into the net's first layer "
        f"without a name, #1 (Convolution), as Caffe matches layers by name): the net has 2, the weights file has "
        f"0 (net shapes [[4, 3, 3, 3], [4]], file shapes [])")
    assert all(torch.equal(a, b) for a, b in zip(target.layers[1].blobs, before))


def test_a_nameless_file_layer_is_ignored_by_a_net_without_one(tmp_path):
    path = tmp_path / "nameless.caffemodel"
    save(Net(INPUT + CONV + RELU + OUT, "TEST", seed=1), path)
    named = Net(INPUT + CONV.replace('layer { type', 'layer { name: "conv" type') + RELU + OUT, "TEST", seed=2)
    summary = copy_from(named, path)
    assert summary.ignored == [""] and summary.copied == ["out"] and summary.missing == ["conv"]
