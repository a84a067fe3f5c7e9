"""Deconvolution against real Caffe's golden cases, plus its shape rule, blob layout, errors and gradients."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from golden import check_single_layer_case, layer_cases_of
from layer_helpers import assert_matches_functional, count_calls

import msfnet_caffe.layers.convolution  # registers Convolution
import msfnet_caffe.layers.deconvolution as deconvolution_module  # registers Deconvolution
from msfnet_caffe.layers.base import LayerError
from msfnet_caffe.layers.deconvolution import DeconvolutionLayer
from msfnet_caffe.layers.registry import build_layer, layer_class
from msfnet_caffe.proto import SchemaError, parse
from msfnet_caffe.testing import GradientChecker

CASES = layer_cases_of("Deconvolution")


def make_layer(body: str, type_name="Deconvolution", bottoms=("data",), tops=("up",)):
    """One layer whose convolution_param starts on line 2 of net.prototxt (its body on line 3)."""
    text = (f'layer {{ name: "up" type: "{type_name}" ' + " ".join(f'bottom: "{b}"' for b in bottoms) + " "
            + " ".join(f'top: "{t}"' for t in tops) + "\n  convolution_param {\n" + body + "\n  }\n}\n")
    return build_layer(parse(text, "net.prototxt").get_all("layer")[0])


def test_golden_cases_exist():
    assert {"deconv_k4s2p1", "deconv_k8s4p2", "deconv_k4s4p0", "deconv_bilinear_group"} <= {c.name for c in CASES}


@pytest.mark.parametrize("path", ["chosen", "torch"])
@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_golden_case(case, path, monkeypatch):
    """Each case on the path the layer picks for its shapes (Caffe's GEMM + col2im for the cases with one
    group), and on torch's with that path switched off."""
    if path == "torch":
        monkeypatch.setattr(deconvolution_module, "GEMM_COLUMNS_MAX", -1)
    check_single_layer_case(case)


@pytest.mark.parametrize("size, kernel, stride, pad, dilation", [
    (5, 4, 2, 1, 1), (6, 8, 4, 2, 1), (3, 4, 4, 0, 1), (4, 3, 1, 1, 1), (4, 3, 2, 0, 2), (1, 1, 1, 0, 1),
    (7, 5, 3, 2, 1),
])
def test_output_size(size, kernel, stride, pad, dilation):
    layer = make_layer(f"num_output: 3 kernel_size: {kernel} stride: {stride} pad: {pad} dilation: {dilation}")
    expected = stride * (size - 1) + dilation * (kernel - 1) + 1 - 2 * pad
    (top,) = layer.setup([(2, 2, size, size)])
    assert top == (2, 3, expected, expected)
    assert tuple(layer(torch.randn(2, 2, size, size))[0].shape) == top


def test_blob_layout_is_conv_transpose_layout():
    layer = make_layer("num_output: 6 group: 2 kernel_h: 4 kernel_w: 3 stride: 2")
    layer.setup([(1, 4, 5, 5)])
    assert layer_class("Deconvolution", "x", None) is DeconvolutionLayer
    assert [tuple(b.shape) for b in layer.blobs] == [(4, 3, 4, 3), (6,)]


def test_forward_matches_conv_transpose2d():
    layer = make_layer('num_output: 6 group: 3 kernel_size: 3 stride: 2 pad: 1 dilation: 2 '
                       'weight_filler { type: "gaussian" } bias_filler { type: "gaussian" }')
    layer.setup([(2, 3, 5, 4)], torch.Generator().manual_seed(1))
    x = torch.randn(2, 3, 5, 4)
    expected = F.conv_transpose2d(x, layer.blobs[0], layer.blobs[1], stride=2, padding=1, groups=3, dilation=2)
    torch.testing.assert_close(layer(x)[0], expected)


def test_deconvolution_is_the_adjoint_of_convolution():
    """Caffe's Deconvolution forward is Convolution's backward: <deconv(x), y> = <x, conv(y)> with the same
    weight blob (no bias), for the same kernel, stride, pad, dilation and group."""
    body = ('kernel_size: 3 stride: 2 pad: 1 dilation: 1 group: 2 bias_term: false '
            'weight_filler { type: "gaussian" }')
    deconv = make_layer("num_output: 4 " + body)
    (top,) = deconv.setup([(1, 6, 4, 5)], torch.Generator().manual_seed(2))
    conv = make_layer("num_output: 6 " + body, type_name="Convolution")
    assert conv.setup([top]) == [(1, 6, 4, 5)]
    with torch.no_grad():
        conv.blobs[0].copy_(deconv.blobs[0])
    x, y = torch.randn(1, 6, 4, 5, dtype=torch.float64), torch.randn(top, dtype=torch.float64)
    deconv, conv = deconv.double(), conv.double()
    torch.testing.assert_close((deconv(x)[0] * y).sum(), (x * conv(y)[0]).sum())


def test_bilinear_group_upsampling_is_interpolation():
    layer = make_layer('num_output: 2 group: 2 bias_term: false kernel_size: 4 stride: 2 pad: 1 '
                       'weight_filler { type: "bilinear" }')
    layer.setup([(1, 2, 4, 4)])
    x = torch.arange(32.0).reshape(1, 2, 4, 4)
    (y,) = layer(x)
    # Interior outputs of a x2 bilinear upsampling of a linear ramp are the ramp, resampled.
    expected = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)
    torch.testing.assert_close(y[..., 1:-1, 1:-1], expected[..., 1:-1, 1:-1])


def test_errors():
    with pytest.raises(SchemaError, match=r"^net.prototxt:3:\d+: .*no field 'kernelsize'"):
        make_layer("num_output: 2 kernelsize: 4")
    layer = make_layer("num_output: 3 kernel_size: 4\n    group: 2")
    with pytest.raises(LayerError) as info:
        layer.setup([(1, 4, 5, 5)])
    assert str(info.value).startswith("net.prototxt:4:5: layer 'up' (Deconvolution): num_output 3")
    layer = make_layer("num_output: 3 kernel_size: 2 pad: 1")
    with pytest.raises(LayerError, match="not positive"):
        layer.setup([(1, 4, 1, 5)])
    layer = make_layer("num_output: 3")
    with pytest.raises(LayerError) as info:
        layer.setup([(1, 4, 1, 5)])
    assert info.value.location.line == 2 and "kernel_size" in info.value.reason


def test_gradients_float64():
    layer = make_layer('num_output: 4 group: 2 kernel_size: 3 stride: 2 pad: 1 '
                       'weight_filler { type: "gaussian" std: 0.5 } bias_filler { type: "gaussian" }')
    layer.setup([(2, 2, 3, 4)], torch.Generator().manual_seed(5))
    layer = layer.double()
    x = torch.randn(2, 2, 3, 4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: layer(x)[0], (x,))
    result = GradientChecker(1e-2, 1e-3).check_gradient(lambda b: layer(*b), [x.detach()], list(layer.blobs))
    assert result.num_checked == x.numel() + sum(b.numel() for b in layer.blobs)


def test_several_bottoms_share_the_weights_and_accumulate_their_gradients():
    # Caffe's BaseConvolutionLayer: one set of blobs applied to bottom i -> top i; the weight and bias diffs
    # sum the contributions of every top.
    layer = make_layer('num_output: 2 kernel_size: 4 stride: 2 pad: 1 weight_filler { type: "gaussian" }',
                       bottoms=("a", "b"), tops=("ya", "yb"))
    assert layer.setup([(1, 3, 4, 5), (1, 3, 4, 5)]) == [(1, 2, 8, 10)] * 2
    a, b = torch.randn(1, 3, 4, 5), torch.randn(1, 3, 4, 5)
    ya, yb = layer(a, b)
    weight, bias = layer.blobs
    torch.testing.assert_close(ya, F.conv_transpose2d(a, weight, bias, stride=2, padding=1))
    torch.testing.assert_close(yb, F.conv_transpose2d(b, weight, bias, stride=2, padding=1))
    (ya.sum() + 2 * yb.sum()).backward()
    wa, = torch.autograd.grad(F.conv_transpose2d(a, weight, None, stride=2, padding=1).sum(), weight)
    wb, = torch.autograd.grad(F.conv_transpose2d(b, weight, None, stride=2, padding=1).sum(), weight)
    torch.testing.assert_close(weight.grad, wa + 2 * wb)
    torch.testing.assert_close(bias.grad, torch.full((2,), 3.0 * 8 * 10))


@pytest.mark.parametrize("body, shape, takes_im2col", [
    ("num_output: 8 kernel_size: 4 stride: 2 pad: 1", (2, 4, 8, 8), True),  # 128 input pixels in the batch
    ("num_output: 8 kernel_size: 4 stride: 2 pad: 1", (2, 4, 8, 9), False),  # 144
    ("num_output: 3 kernel_size: 8 stride: 4 pad: 2", (1, 5, 3, 4), True),
    ("num_output: 1 kernel_size: 4 stride: 2 pad: 1", (1, 1, 4, 8), True),  # a disparity's upsampling
    ("num_output: 4 kernel_size: 4 stride: 2 pad: 1 group: 4", (1, 4, 4, 8), False),
    ("num_output: 2 kernel_size: 3 stride: 2", (1, 3, 2, 3, 3), False),  # 3-D
])
def test_few_input_pixels_take_gemm_col2im_with_conv_transpose_results(body, shape, takes_im2col, monkeypatch,
                                                                       generator):
    calls = count_calls(monkeypatch, deconvolution_module, "im2col_conv_transpose2d")
    layer = make_layer(body + ' weight_filler { type: "gaussian" std: 0.5 } bias_filler { type: "gaussian" }')
    layer.setup([shape])
    assert layer.takes_im2col_gemm(shape) == takes_im2col
    layer.double()
    x = torch.randn(shape, dtype=torch.float64, generator=generator, requires_grad=True)
    conv = {4: F.conv_transpose2d, 5: F.conv_transpose3d}[len(shape)]
    assert_matches_functional(layer, x, lambda x, weight: conv(x, weight, layer.bias, layer.stride, layer.pad, 0,
                                                               layer.group, layer.dilation), generator)
    assert len(calls) == int(takes_im2col)
