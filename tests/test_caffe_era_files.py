"""Caffe-era ImageNet-style files: a GoogLeNet-style train/val file (handwritten for these tests, in the layout
and with the fields of BVLC's ``models/bvlc_googlenet/train_val.prototxt``) parses unmodified, and building it
stops at the first layer type Caffe defines but this project does not implement, with one located error naming
that layer and its type; the layers before it that are implemented build with the values the file gives."""
from __future__ import annotations

from pathlib import Path

import pytest

import msfnet_caffe.layers  # noqa: F401  (registers the layer types)
from msfnet_caffe.layers.base import LayerError
from msfnet_caffe.layers.registry import layer_parameter_schema, registered_class
from msfnet_caffe.net import Net
from msfnet_caffe.proto import Message, from_dict, parse_file, to_float32
from msfnet_caffe.proto.caffe import Phase

FIXTURE = Path(__file__).parent / "data" / "prototxt" / "handwritten_googlenet_style_train_val.prototxt"


def _layers(message: Message) -> list[Message]:
    return list(message.get_all("layer"))


def _named(message: Message, name: str) -> Message:
    return next(layer for layer in _layers(message) if layer.get("name") == name)


def _not_implemented(layer: Message) -> str:
    """The error building ``layer`` must give (at the layer's own location)."""
    type_name = layer.get("type")
    return (f"{FIXTURE}:{layer.line}:{layer.column}: layer '{layer.get('name')}' ({type_name}): the layer type "
            f"{type_name} is defined by Caffe but not implemented here")


def _with_stand_ins(message: Message, replaced: dict[str, dict]) -> Message:
    """The net with each layer named in ``replaced`` swapped for the given layer (a dict for from_dict), which
    keeps the original's include rules."""
    net = Message(filename=message.filename)
    net.add("name", message.get("name"))
    for layer in _layers(message):
        if layer.get("name") in replaced:
            stand_in = from_dict(replaced[layer.get("name")])
            for rule in layer.get_all("include"):
                stand_in.add("include", rule)
            layer = stand_in
        net.add("layer", layer)
    return net


# Input in place of the two Data layers (one per phase: the first is the only one in TRAIN), an identity Power in
# place of the LRN layer: then the first type that is not implemented is the auxiliary head's InnerProduct.
INPUT = {"name": "images", "type": "Input", "top": ["images", "labels"],
         "input_param": {"shape": [{"dim": [2, 3, 32, 32]}, {"dim": [2]}]}}
LRN_STAND_IN = {"name": "stem/norm", "type": "Power", "bottom": ["stem/pool"], "top": ["stem/norm"]}


def test_the_file_parses_and_every_layer_reads_through_caffe_proto():
    message = parse_file(FIXTURE)
    schema = layer_parameter_schema()
    layers = [schema.read(layer) for layer in _layers(message)]
    assert len(layers) == 24 and message.get("name") == "TinyInception"
    train, test = layers[0], layers[1]
    assert train.include[0].phase is Phase.TRAIN and test.include[0].phase is Phase.TEST
    assert train.transform_param.mirror is True and test.transform_param.mirror is False
    assert train.transform_param.crop_size == 32 and train.transform_param.mean_value == (110.0, 120.0, 125.0)
    assert train.data_param.source == "datasets/tiny_train_lmdb" and train.data_param.batch_size == 16
    assert train.data_param.backend.name == "LMDB"
    stem = layers[2]
    assert [(p.lr_mult, p.decay_mult) for p in stem.param] == [(1.0, 1.0), (2.0, 0.0)]
    conv = stem.convolution_param
    assert conv.weight_filler.type == "xavier" and conv.bias_filler.value == to_float32(0.1)
    assert (conv.pad, conv.kernel_size, conv.stride) == ((2,), (5,), (2,))
    by_name = {layer.name: layer for layer in layers}
    assert by_name["stem/norm"].lrn_param.alpha == to_float32(0.0002)
    assert by_name["head/pool"].pooling_param.global_pooling is True
    assert by_name["aux/pool"].pooling_param.pool.name == "AVE"
    assert by_name["aux/loss"].loss_weight == (0.25,) and by_name["head/loss"].loss_weight == (1.0,)
    assert by_name["aux/top-3"].accuracy_param.top_k == 3 and not by_name["head/top-1"].is_set("accuracy_param")
    assert by_name["aux/drop"].dropout_param.dropout_ratio == to_float32(0.6)


@pytest.mark.parametrize("phase, data_index", [("TRAIN", 0), ("TEST", 1)])
def test_building_stops_at_the_phases_data_layer(phase, data_index):
    message = parse_file(FIXTURE)
    with pytest.raises(LayerError) as info:
        Net(FIXTURE, phase)
    assert str(info.value) == _not_implemented(_layers(message)[data_index])
    assert info.value.layer_name == "images"


def test_with_an_input_layer_building_stops_at_the_lrn_layer_then_at_the_inner_product():
    message = parse_file(FIXTURE)
    data = {layer.get("name") for layer in _layers(message) if layer.get("type") == "Data"}
    for phase in ("TRAIN", "TEST"):
        with pytest.raises(LayerError) as info:
            Net(_with_stand_ins(message, dict.fromkeys(data, INPUT)), phase)
        assert str(info.value) == _not_implemented(_named(message, "stem/norm"))
        with pytest.raises(LayerError) as info:
            Net(_with_stand_ins(message, {**dict.fromkeys(data, INPUT), "stem/norm": LRN_STAND_IN}), phase)
        assert str(info.value) == _not_implemented(_named(message, "aux/fc"))


def test_the_implemented_layers_build_with_the_files_values():
    """The layers of implemented types (with the stand-ins for Data and LRN), with what they read from the file:
    shapes from pad / kernel / stride, Caffe's ceil rule, the inception Concat, global AVE pooling, and the
    ParamSpec multipliers."""
    message = parse_file(FIXTURE)
    kept = Message(filename=message.filename)
    available: set[str] = set()
    for layer in _with_stand_ins(message, {"images": INPUT, "stem/norm": LRN_STAND_IN}).get_all("layer"):
        implemented = registered_class(layer.get("type")) is not None
        if implemented and set(layer.get_all("bottom")) <= available:
            kept.add("layer", layer)
            available.update(layer.get_all("top"))
    net = Net(kept, "TRAIN", seed=0)
    assert net.layer_names == ["images", "stem/conv5x5", "stem/relu", "stem/pool", "stem/norm", "mix/a_1x1",
                               "mix/b_reduce", "mix/b_3x3", "mix/c_pool", "mix/c_proj", "mix/output", "aux/pool",
                               "head/pool", "head/drop"]
    shapes = net.blob_shapes
    assert shapes["stem/conv5x5"] == (2, 16, 16, 16)  # (32 + 2·2 − 5) / 2 + 1
    assert shapes["stem/pool"] == (2, 16, 9, 9)  # ⌈(16 + 2 − 3) / 2⌉ + 1
    assert shapes["mix/output"] == (2, 8 + 12 + 4, 9, 9)
    assert shapes["aux/pool"] == (2, 24, 4, 4) and shapes["head/pool"] == (2, 24, 1, 1)
    assert [tuple(p.shape) for p in net.params["mix/b_3x3"]] == [(12, 6, 3, 3), (12,)]
    multipliers = {(info.layer, info.index): (info.lr_mult, info.decay_mult) for info in net.learnable_params()}
    assert multipliers[("stem/conv5x5", 0)] == (1.0, 1.0) and multipliers[("stem/conv5x5", 1)] == (2.0, 0.0)
    assert float(net.params["stem/conv5x5"][1].detach()[0]) == pytest.approx(0.1)
