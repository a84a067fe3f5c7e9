"""Convolution against real Caffe's golden cases, plus its shape rules, parameter rules, located errors and
gradients."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from golden import check_single_layer_case, layer_cases_of
from layer_helpers import assert_matches_functional, count_calls

import msfnet_caffe.layers.convolution as convolution_module  # registers Convolution
import msfnet_caffe.layers.deconvolution  # noqa: F401  (registers Deconvolution)
from msfnet_caffe.layers.base import LayerError
from msfnet_caffe.layers.base_conv import CONVOLUTION_PARAMETER
from msfnet_caffe.layers.convolution import ConvolutionLayer
from msfnet_caffe.layers.deconvolution import DeconvolutionLayer
from msfnet_caffe.layers.registry import build_layer, layer_class
from msfnet_caffe.proto import SchemaError, parse
from msfnet_caffe.testing import GradientChecker

CASES = layer_cases_of("Convolution")


def make_layer(body: str, bottoms=("data",), tops=("conv",), type_name="Convolution"):
    """Builds one layer from ``convolution_param { body }`` written in a file named net.prototxt, where the
    layer starts on line 1 and the convolution_param on line 2 (the body's first field on line 3)."""
    text = (f'layer {{ name: "conv" type: "{type_name}" ' + " ".join(f'bottom: "{b}"' for b in bottoms) + " "
            + " ".join(f'top: "{t}"' for t in tops) + "\n  convolution_param {\n" + body + "\n  }\n}\n")
    return build_layer(parse(text, "net.prototxt").get_all("layer")[0])


def error_of(body: str, shapes=((2, 4, 7, 9),), **kwargs) -> LayerError:
    layer = make_layer(body, **kwargs)
    with pytest.raises(LayerError) as info:
        layer.setup(list(shapes))
    return info.value


def test_golden_cases_exist():
    names = {case.name for case in CASES}
    assert {"conv_k3s1p1", "conv_asym", "conv_group2", "conv_dilation2", "conv_nobias"} <= names


@pytest.mark.parametrize("path", ["chosen", "torch"])
@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_golden_case(case, path, monkeypatch):
    """Each case on the path the layer picks for its shapes (Caffe's im2col + GEMM for the cases with one group
    and more than a few outputs), and again with im2col + GEMM switched off."""
    if path == "torch":
        monkeypatch.setattr(convolution_module, "GEMM_COLUMNS_MAX", -1)
    check_single_layer_case(case)


def test_registered_with_the_shared_schema():
    assert layer_class("Convolution", "x", None) is ConvolutionLayer
    assert ConvolutionLayer.param_schema is CONVOLUTION_PARAMETER is DeconvolutionLayer.param_schema
    defaults = CONVOLUTION_PARAMETER.defaults()
    assert (defaults.bias_term, defaults.group, defaults.axis, defaults.pad_h, defaults.stride) == (True, 1, 1, 0, ())
    assert defaults.weight_filler is None and not defaults.force_nd_im2col


@pytest.mark.parametrize("size, kernel, stride, pad, dilation", [
    (7, 3, 1, 1, 1), (7, 3, 2, 0, 1), (8, 3, 2, 0, 1), (9, 4, 3, 2, 1), (13, 7, 2, 3, 1), (9, 3, 1, 2, 2),
    (10, 3, 3, 0, 3), (3, 3, 5, 0, 1), (1, 1, 1, 0, 1), (5, 4, 2, 1, 1),
])
def test_output_size_is_the_floor_formula(size, kernel, stride, pad, dilation):
    layer = make_layer(f"num_output: 2 kernel_size: {kernel} stride: {stride} pad: {pad} dilation: {dilation}")
    expected = (size + 2 * pad - (dilation * (kernel - 1) + 1)) // stride + 1
    (top,) = layer.setup([(1, 3, size, size + 1)])
    expected_w = (size + 1 + 2 * pad - (dilation * (kernel - 1) + 1)) // stride + 1
    assert top == (1, 2, expected, expected_w)
    (y,) = layer(torch.randn(1, 3, size, size + 1))
    assert tuple(y.shape) == top


def test_blobs_in_caffe_order_with_fillers():
    layer = make_layer("num_output: 6 group: 2 kernel_size: 3 weight_filler { type: \"constant\" value: 0.5 }"
                       " bias_filler { type: \"constant\" value: -2 }")
    layer.setup([(2, 4, 5, 5)])
    assert [tuple(b.shape) for b in layer.blobs] == [(6, 2, 3, 3), (6,)]
    assert torch.all(layer.blobs[0] == 0.5) and torch.all(layer.blobs[1] == -2)
    nobias = make_layer("num_output: 6 kernel_size: 3 bias_term: false")
    nobias.setup([(2, 4, 5, 5)])
    assert [tuple(b.shape) for b in nobias.blobs] == [(6, 4, 3, 3)]
    assert torch.all(nobias.blobs[0] == 0)  # Caffe's default filler: constant 0
    assert len(list(nobias.parameters())) == 1 and list(nobias.state_dict()) == ["blobs.0"]


def test_hw_forms_and_per_axis_repeated_values():
    a = make_layer("num_output: 4 kernel_h: 3 kernel_w: 5 stride_h: 1 stride_w: 2 pad_h: 1 pad_w: 2")
    b = make_layer("num_output: 4 kernel_size: 3 kernel_size: 5 stride: 1 stride: 2 pad: 1 pad: 2")
    for layer in (a, b):
        assert layer.setup([(2, 3, 9, 12)]) == [(2, 4, 9, 6)]
        assert (layer.kernel, layer.stride, layer.pad, layer.dilation) == ((3, 5), (1, 2), (1, 2), (1, 1))
        assert tuple(layer.blobs[0].shape) == (4, 3, 3, 5)
    x = torch.randn(2, 3, 9, 12)
    with torch.no_grad():
        b.blobs[0].copy_(a.blobs[0].normal_())
        b.blobs[1].copy_(a.blobs[1].normal_())
        torch.testing.assert_close(a(x)[0], b(x)[0])
        torch.testing.assert_close(a(x)[0], F.conv2d(x, a.blobs[0], a.blobs[1], (1, 2), (1, 2)))


def test_forward_matches_torch_with_groups_and_dilation():
    layer = make_layer("num_output: 6 kernel_size: 3 stride: 2 pad: 2 dilation: 2 group: 3 "
                       "weight_filler { type: \"gaussian\" } bias_filler { type: \"gaussian\" }")
    layer.setup([(2, 3, 11, 10)], torch.Generator().manual_seed(3))
    x = torch.randn(2, 3, 11, 10)
    (y,) = layer(x)
    torch.testing.assert_close(y, F.conv2d(x, layer.blobs[0], layer.blobs[1], 2, 2, 2, 3))


def test_several_bottoms_share_the_weights():
    layer = make_layer("num_output: 2 kernel_size: 3 weight_filler { type: \"gaussian\" }",
                       bottoms=("a", "b"), tops=("ya", "yb"))
    assert layer.setup([(1, 3, 5, 5), (1, 3, 5, 5)]) == [(1, 2, 3, 3)] * 2
    a, b = torch.randn(1, 3, 5, 5), torch.randn(1, 3, 5, 5)
    ya, yb = layer(a, b)
    torch.testing.assert_close(ya, F.conv2d(a, layer.blobs[0], layer.blobs[1]))
    torch.testing.assert_close(yb, F.conv2d(b, layer.blobs[0], layer.blobs[1]))


def test_axis_and_other_numbers_of_spatial_axes():
    # axis 2 of a 5-D blob: two batch axes, 2-D spatial.
    layer = make_layer("num_output: 3 kernel_size: 2 axis: 2 weight_filler { type: \"gaussian\" }")
    assert layer.setup([(2, 5, 4, 6, 7)]) == [(2, 5, 3, 5, 6)]
    x = torch.randn(2, 5, 4, 6, 7)
    (y,) = layer(x)
    torch.testing.assert_close(y, F.conv2d(x.reshape(10, 4, 6, 7), layer.blobs[0], layer.blobs[1])
                               .reshape(2, 5, 3, 5, 6))
    # 1-D (N, C, L): the same as 2-D with a height of 1.
    one = make_layer("num_output: 3 kernel_size: 3 pad: 1 stride: 2 weight_filler { type: \"gaussian\" }")
    assert one.setup([(2, 4, 9)]) == [(2, 3, 5)]
    x = torch.randn(2, 4, 9)
    expected = F.conv2d(x[:, :, None], one.blobs[0][:, :, None], one.blobs[1], (1, 2), (0, 1))[:, :, 0]
    torch.testing.assert_close(one(x)[0], expected)
    # 3-D, with a kernel per axis.
    three = make_layer("num_output: 2 kernel_size: 1 kernel_size: 2 kernel_size: 3")
    assert three.setup([(1, 3, 4, 5, 6)]) == [(1, 2, 4, 4, 4)]
    assert tuple(three.blobs[0].shape) == (2, 3, 1, 2, 3)


# --- located errors -------------------------------------------------------------------------------------------


def test_unknown_field_is_a_located_schema_error():
    with pytest.raises(SchemaError) as info:
        make_layer("num_output: 4\n    kernal_size: 3")
    assert str(info.value).startswith("net.prototxt:4:5: ")
    assert "kernal_size" in str(info.value) and "kernel_size" in str(info.value)


def test_group_must_divide_the_channels():
    error = error_of("num_output: 6 kernel_size: 3\n    group: 3")
    assert str(error).startswith("net.prototxt:4:5: layer 'conv' (Convolution): ")
    assert "4 input channels" in error.reason and "group 3" in error.reason


def test_group_must_divide_num_output():
    error = error_of("num_output: 5 kernel_size: 3\n    group: 2")
    assert error.location.line == 4 and "num_output 5" in error.reason


def test_kernel_size_missing_points_at_the_convolution_param():
    error = error_of("num_output: 4 pad: 1")
    assert str(error).startswith("net.prototxt:2:3: ") and "kernel_size" in error.reason


def test_num_output_missing_or_zero():
    error = error_of("kernel_size: 3")
    assert error.location.line == 2 and "num_output must be > 0" in error.reason
    error = error_of("kernel_size: 3\n    num_output: 0")
    assert error.location.line == 4 and "num_output" in error.reason
    # No convolution_param at all: the layer's own location.
    text = '\nlayer { name: "c" type: "Convolution" bottom: "x" top: "y" }'
    layer = build_layer(parse(text, "n").get_all("layer")[0])
    with pytest.raises(LayerError) as info:
        layer.setup([(1, 1, 3, 3)])
    assert info.value.location == layer.spec.location and info.value.location.line == 2


@pytest.mark.parametrize("body, line, words", [
    ("num_output: 4 kernel_size: 3\n    kernel_h: 3 kernel_w: 3", 3, "not both"),
    ("num_output: 4 kernel_h: 3\n    kernel_w: 0", 4, "nonzero"),
    ("num_output: 4\n    kernel_size: 0", 4, "nonzero"),
    ("num_output: 4\n    kernel_size: 3 kernel_size: 3 kernel_size: 3", 4, "3 times; 2 spatial dims"),
    ("num_output: 4 kernel_size: 3\n    stride: 0", 4, "stride"),
    ("num_output: 4 kernel_size: 3\n    stride_h: 2", 4, "stride_w is not set"),
    ("num_output: 4 kernel_size: 3\n    stride_h: 2 stride_w: 0", 4, "stride dimensions must be nonzero"),
    ("num_output: 4 kernel_size: 3\n    stride: 1 stride_w: 2", 4, "not both"),
    ("num_output: 4\n    kernel_h: 3", 4, "kernel_w is not set"),
    ("num_output: 4 kernel_size: 3\n    pad: 1 pad_h: 1", 4, "either pad or pad_h/pad_w"),
    ("num_output: 4 kernel_size: 3\n    dilation: 0", 4, "dilation"),
    ("num_output: 4 kernel_size: 3\n    axis: 4", 4, "axis 4"),
    ("num_output: 4 kernel_size: 3\n    group: 0", 4, "group must be > 0"),
])
def test_parameter_rules(body, line, words):
    error = error_of(body)
    assert error.location.line == line, str(error)
    assert words in error.reason


def test_kernel_hw_only_in_2d():
    error = error_of("num_output: 4\n    kernel_h: 3 kernel_w: 3", shapes=[(1, 4, 9)])
    assert error.location.line == 4 and "2D" in error.reason


def test_kernel_larger_than_the_padded_input():
    error = error_of("num_output: 4 kernel_size: 5 pad: 1", shapes=[(1, 4, 2, 9)])
    assert "kernel extent 5" in error.reason


def test_wrong_numbers_of_bottoms_and_tops():
    layer = make_layer("num_output: 4 kernel_size: 3", bottoms=())
    with pytest.raises(LayerError, match="at least 1 bottom"):
        layer.setup([])
    layer = make_layer("num_output: 4 kernel_size: 3", bottoms=("a", "b"), tops=("y",))
    with pytest.raises(LayerError, match="as many tops as bottoms"):
        layer.setup([(1, 4, 5, 5), (1, 4, 5, 5)])
    layer = make_layer("num_output: 4 kernel_size: 3", bottoms=("a", "b"), tops=("y", "z"))
    with pytest.raises(LayerError, match="same shape"):
        layer.setup([(1, 4, 5, 5), (1, 4, 5, 6)])


def test_reshape_with_other_channels_is_refused():
    layer = make_layer("num_output: 4 kernel_size: 3")
    layer.setup([(1, 4, 5, 5)])
    assert layer.top_shapes([(3, 4, 8, 6)]) == [(3, 4, 6, 4)]
    with pytest.raises(LayerError, match="incompatible"):
        layer.top_shapes([(1, 5, 5, 5)])


# --- gradients ------------------------------------------------------------------------------------------------


def small_conv(body="num_output: 4 kernel_size: 3 stride: 2 pad: 1 dilation: 1 group: 2", shape=(2, 2, 5, 4)):
    layer = make_layer(body + ' weight_filler { type: "gaussian" std: 0.5 } bias_filler { type: "gaussian" }')
    layer.setup([shape], torch.Generator().manual_seed(7))
    return layer.double()


def test_gradcheck_float64():
    layer = small_conv()
    x = torch.randn(2, 2, 5, 4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: layer(x)[0], (x,))
    # The parameters, through the layer itself.
    weight, bias = (blob.detach().clone().requires_grad_() for blob in layer.blobs)
    assert torch.autograd.gradcheck(
        lambda w, b: torch.func.functional_call(layer, {"blobs.0": w, "blobs.1": b}, (x.detach(),))[0],
        (weight, bias))


@pytest.mark.parametrize("body, shape, exhaustive", [
    ("num_output: 4 kernel_size: 3 stride: 2 pad: 1 group: 2", (2, 2, 5, 4), False),
    ("num_output: 2 kernel_h: 3 kernel_w: 2 pad_h: 2 pad_w: 0 stride_h: 1 stride_w: 2 dilation: 2", (2, 2, 5, 4),
     False),
    ("num_output: 2 kernel_size: 2 stride: 2 pad: 1", (1, 2, 3, 3), True),
])
def test_caffe_gradient_checker(body, shape, exhaustive):
    # Caffe's test_convolution_layer.cpp: GradientChecker(1e-2, 1e-3), CheckGradientExhaustive.
    layer = small_conv(body, shape)
    x = torch.randn(shape, dtype=torch.float64)
    checker = GradientChecker(1e-2, 1e-3)
    check = checker.check_gradient_exhaustive if exhaustive else checker.check_gradient
    result = check(lambda b: layer(*b), [x], list(layer.blobs))
    per_objective = x.numel() + sum(b.numel() for b in layer.blobs)
    assert result.num_checked == per_objective * (result.num_objectives if exhaustive else 1)


def test_caffe_gradient_checker_catches_a_wrong_gradient():
    """The checker is able to fail: a layer whose backward is off by 10 % does not pass."""
    layer = small_conv()

    class Wrong(torch.autograd.Function):
        @staticmethod
        def forward(ctx, y):
            return y.clone()

        @staticmethod
        def backward(ctx, g):
            return 1.1 * g

    x = torch.randn(2, 2, 5, 4, dtype=torch.float64)
    with pytest.raises(AssertionError):
        GradientChecker(1e-2, 1e-3).check_gradient(lambda b: Wrong.apply(layer(*b)[0]), [x], list(layer.blobs))


def test_several_bottoms_accumulate_the_parameter_gradients():
    # DispNetC's conv1/conv2: one Convolution with bottoms (img0, img1) and two tops; Caffe's Backward sums the
    # weight and bias diffs over the tops.
    layer = make_layer('num_output: 2 kernel_size: 3 stride: 2 pad: 1 weight_filler { type: "gaussian" }',
                       bottoms=("a", "b"), tops=("ya", "yb"))
    assert layer.setup([(2, 3, 7, 9), (2, 3, 7, 9)]) == [(2, 2, 4, 5)] * 2
    a = torch.randn(2, 3, 7, 9, requires_grad=True)
    b = torch.randn(2, 3, 7, 9, requires_grad=True)
    ya, yb = layer(a, b)
    (ya.sum() + 2 * yb.sum()).backward()
    weight, bias = layer.blobs
    wa, = torch.autograd.grad(F.conv2d(a, weight, None, stride=2, padding=1).sum(), weight)
    wb, = torch.autograd.grad(F.conv2d(b, weight, None, stride=2, padding=1).sum(), weight)
    torch.testing.assert_close(weight.grad, wa + 2 * wb)
    torch.testing.assert_close(bias.grad, torch.full((2,), 3.0 * 2 * 4 * 5))
    ga, = torch.autograd.grad(F.conv2d(a, weight, bias, stride=2, padding=1).sum(), a)
    torch.testing.assert_close(a.grad, ga)


def functional_of(layer, dims):
    conv = {4: F.conv2d, 5: F.conv3d}[dims]
    return lambda x, weight: conv(x, weight, layer.bias, layer.stride, layer.pad, layer.dilation, layer.group)


@pytest.mark.parametrize("body, shape, takes_operator", [
    ("num_output: 1 kernel_size: 3 pad: 1", (2, 5, 7, 9), True),
    ("num_output: 4 kernel_size: 3 dilation: 2", (1, 3, 9, 9), True),
    ("num_output: 5 kernel_size: 3 pad: 1", (1, 3, 7, 9), False),
    ("num_output: 2 kernel_size: 3 stride: 2", (1, 4, 7, 9), False),
    ("num_output: 2 kernel_size: 3 group: 2", (1, 4, 7, 9), False),
    ("num_output: 1 kernel_size: 3 bias_term: false", (1, 3, 5, 6, 7), False),  # 3-D
])
def test_few_outputs_take_the_operator_with_conv2d_results(body, shape, takes_operator, monkeypatch, generator):
    calls = count_calls(monkeypatch, convolution_module, "few_output_conv2d")
    layer = make_layer(body + ' weight_filler { type: "gaussian" std: 0.5 } bias_filler { type: "gaussian" }')
    layer.setup([shape])
    assert layer.few_outputs == takes_operator
    x = torch.randn(shape, dtype=torch.float64, generator=generator, requires_grad=True)
    layer.double()
    assert_matches_functional(layer, x, functional_of(layer, len(shape)), generator)
    assert len(calls) == int(takes_operator)


@pytest.mark.parametrize("body, shape, takes_im2col", [
    ("num_output: 8 kernel_size: 3 pad: 1", (2, 4, 8, 8), True),  # 128 output pixels in the batch
    ("num_output: 8 kernel_size: 3 pad: 1", (2, 4, 8, 9), False),  # 144
    ("num_output: 8 kernel_size: 3 stride: 2 pad: 1", (1, 4, 21, 21), True),  # 11 x 11 out
    ("num_output: 2 kernel_size: 3 stride: 2", (1, 4, 7, 9), True),  # few outputs but strided
    ("num_output: 2 kernel_size: 3", (1, 4, 7, 9), False),  # the few-output operator
    ("num_output: 6 kernel_size: 3 group: 2", (1, 4, 7, 9), False),
    ("num_output: 6 kernel_size: 3", (1, 3, 5, 6, 7), False),  # 3-D
])
def test_few_output_pixels_take_im2col_gemm_with_conv_results(body, shape, takes_im2col, monkeypatch, generator):
    calls = count_calls(monkeypatch, convolution_module, "im2col_conv2d")
    layer = make_layer(body + ' weight_filler { type: "gaussian" std: 0.5 } bias_filler { type: "gaussian" }')
    layer.setup([shape])
    assert layer.takes_im2col_gemm(shape) == takes_im2col
    layer.double()
    x = torch.randn(shape, dtype=torch.float64, generator=generator, requires_grad=True)
    assert_matches_functional(layer, x, functional_of(layer, len(shape)), generator)
    assert len(calls) == int(takes_im2col)
