"""Blobs written in the prototxt (``blobs { shape { dim: ... } data: ... }``) are a layer's parameters, as in
Caffe's Layer constructor; a count or shape that does not fit is a located LayerError."""
from __future__ import annotations

import pytest
import torch

import msfnet_caffe.layers  # noqa: F401  (registers the layer types)
from msfnet_caffe.layers.base import LayerError
from msfnet_caffe.net import Net

INPUT = 'layer { name: "d" type: "Input" top: "d" input_param { shape { dim: 2 dim: 3 dim: 1 dim: 1 } } }\n'


def conv(blobs: str) -> str:
    return INPUT + ('layer { name: "c" type: "Convolution" bottom: "d" top: "c"\n'
                    '  convolution_param { num_output: 2 kernel_size: 1 weight_filler { type: "gaussian" } }\n'
                    f'  {blobs} }}\n')


def test_prototxt_blobs_replace_the_filled_ones():
    weights = " ".join(f"data: {v}" for v in (1, 2, 3, 4, 5, 6))
    net = Net(conv(f"blobs {{ shape {{ dim: 2 dim: 3 dim: 1 dim: 1 }} {weights} }} "
                   "blobs { shape { dim: 2 } data: 0.5 data: -1 }"), "TEST")
    weight, bias = net.params["c"]
    assert weight.flatten().tolist() == [1, 2, 3, 4, 5, 6] and bias.tolist() == [0.5, -1]
    out = net(d=torch.ones(2, 3, 1, 1))["c"]
    assert out[0, :, 0, 0].tolist() == [6.5, 14.0]


def test_a_legacy_4d_shape_is_the_blobs_shape_padded_with_ones():
    net = Net(conv("blobs { num: 2 channels: 3 height: 1 width: 1 data: 1 data: 1 data: 1 data: 1 data: 1 data: 1 } "
                   "blobs { num: 1 channels: 1 height: 1 width: 2 data: 7 data: 8 }"), "TEST")
    assert net.params["c"][1].tolist() == [7, 8]


@pytest.mark.parametrize("blobs, message", [
    ("blobs { shape { dim: 2 } data: 1 data: 2 }",
     r"<string>:4:3: layer 'c' \(Convolution\): the prototxt gives 1 blobs \{ \} but the layer has 2 learnable blobs"),
    ("blobs { shape { dim: 3 dim: 2 dim: 1 dim: 1 } } blobs { shape { dim: 2 } data: 1 data: 2 }",
     r"layer 'c' \(Convolution\): blob 0 is 3 2 1 1 \(6\) in the prototxt, but the layer's is 2 3 1 1 \(6\)"),
    ("blobs { shape { dim: 2 dim: 3 dim: 1 dim: 1 } data: 1 } blobs { shape { dim: 2 } data: 1 data: 2 }",
     r"layer 'c' \(Convolution\): blob 0 of shape 2 3 1 1 \(6\) needs 6 values, the prototxt gives 1"),
])
def test_a_blob_that_does_not_fit_is_a_located_error(blobs, message):
    with pytest.raises(LayerError, match=message):
        Net(conv(blobs), "TEST")
