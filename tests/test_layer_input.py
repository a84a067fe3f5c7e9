"""Input: top shapes from input_param, feeding, errors."""
from __future__ import annotations

import golden
import pytest
import torch
from layer_helpers import LAYER_AT, build, layer_text, where

import msfnet_caffe.layers.input  # noqa: F401  (registers Input)
from msfnet_caffe.layers.base import LayerError
from msfnet_caffe.layers.registry import build_layer
from msfnet_caffe.proto import SchemaError


def input_layer(shapes, tops=("data",)):
    body = "  input_param {\n" + "".join(
        "    shape { " + " ".join(f"dim: {d}" for d in s) + " }\n" for s in shapes) + "  }\n"
    text = layer_text("Input", bottoms=(), tops=tops, body=body)
    return text, build(text)


def test_golden_input_layers():
    """Every Input layer of every golden case gives the blob shape Caffe recorded."""
    checked = 0
    for case in golden.all_cases():
        shapes = case.meta.get("blob_shapes", {})
        for message in case.net.get_all("layer"):
            if message.get("type") != "Input" or not shapes:
                continue
            layer = build_layer(message)
            tops = layer.setup([])
            assert [list(t) for t in tops] == [shapes[t] for t in layer.spec.tops], case.name
            fed = [torch.from_numpy(case.arrays[f"input/{t}"]) for t in layer.spec.tops]
            assert all(a is b for a, b in zip(layer(*fed), fed))
            checked += 1
    assert checked > 30


def test_one_shape_per_top_or_one_for_all():
    _, layer = input_layer([(2, 3), (4,)], tops=("a", "b"))
    assert layer.setup([]) == [(2, 3), (4,)]
    _, layer = input_layer([(1, 3, 8, 8)], tops=("a", "b", "c"))
    assert layer.setup([]) == [(1, 3, 8, 8)] * 3
    _, layer = input_layer([()])
    assert layer.setup([]) == [()]
    _, layer = input_layer([(0, 3)])  # an empty blob is allowed, as in Caffe
    assert layer.setup([]) == [(0, 3)]


def test_feeding():
    _, layer = input_layer([(2, 3), (4,)], tops=("a", "b"))
    layer.setup([])
    a, b = torch.randn(2, 3), torch.randn(4)
    out = layer(a, b)
    assert out[0] is a and out[1] is b
    with pytest.raises(LayerError, match="fed by the Net") as info:
        layer()
    assert str(info.value).startswith(LAYER_AT + ": layer 'l' (Input)")
    with pytest.raises(LayerError, match="top 'b' has the shape 4 \\(4\\), but was fed a tensor of shape 5"):
        layer(a, torch.randn(5))
    with pytest.raises(LayerError, match="was fed 1 tensors for its 2 tops"):
        layer(a)


def test_errors():
    text, layer = input_layer([(2,), (3,)], tops=("a", "b", "c"))
    with pytest.raises(LayerError, match="once, once per top blob, or not at all: 3 tops vs. 2 shape") as info:
        layer.setup([])
    assert str(info.value).startswith(where(text, "shape"))
    text, layer = input_layer([])
    with pytest.raises(LayerError, match="without input_param") as info:
        layer.setup([])
    assert str(info.value).startswith(LAYER_AT)
    text, layer = input_layer([(2, -3)])
    with pytest.raises(LayerError, match="negative dim -3") as info:
        layer.setup([])
    assert str(info.value).startswith(where(text, "{ dim: 2"))
    text, layer = input_layer([(1,) * 33])
    with pytest.raises(LayerError, match="at most 32 axes"):
        layer.setup([])
    with pytest.raises(LayerError, match="exactly 0 bottom blobs, got 1") as info:
        build(layer_text("Input", bottoms=("x",), tops=("y",))).setup([(1,)])
    assert str(info.value).startswith(LAYER_AT)
    with pytest.raises(LayerError, match="at least 1 top"):
        build(layer_text("Input", bottoms=(), tops=())).setup([])
    text = layer_text("Input", bottoms=(), body="  input_param {\n    dim: 3\n  }\n")
    with pytest.raises(SchemaError, match="InputParameter has no field 'dim'") as info:
        build(text)
    assert str(info.value).startswith(where(text, "dim"))
