"""Correlation1D layer: the operator's values and gradients, the shape rule, located errors."""
from __future__ import annotations

import logging

import pytest
import torch
from layer_helpers import LAYER_AT, build, layer_text, make, where

import msfnet_caffe.layers.correlation1d  # noqa: F401  (registers Correlation1D)
from msfnet_caffe.layers.base import LayerError
from msfnet_caffe.ops import correlation1d, correlation1d_reference
from msfnet_caffe.proto import SchemaError

DISPNET = ("  correlation_param {\n    pad: 40\n    kernel_size: 1\n    max_displacement: 40\n    stride_1: 1\n"
           "    stride_2: 1\n  }\n")


def corr_text(body=DISPNET, bottoms=("a", "b")):
    return layer_text("Correlation1D", bottoms=bottoms, body=body)


def test_dispnet_params_match_operator_and_reference():
    shape = (2, 3, 4, 12)
    layer, tops = make(corr_text(), shape, shape)
    assert tops == [(2, 81, 4, 12)]
    g = torch.Generator().manual_seed(0)
    f1 = torch.randn(shape, generator=g, requires_grad=True)
    f2 = torch.randn(shape, generator=g, requires_grad=True)
    (out,) = layer(f1, f2)
    assert tuple(out.shape) == tops[0]
    op = correlation1d(f1, f2, max_displacement=40, kernel_size=1, pad=40)
    ref = correlation1d_reference(f1.detach(), f2.detach(), 1, 40, 40, 1, 1, 0, 0, False)
    torch.testing.assert_close(out, op)
    torch.testing.assert_close(out.detach(), ref)
    # out[c, y, x] = mean_ch f1[ch, y, x] f2[ch, y, x + c - 40]
    c, x = 42, 5
    expected = (f1[:, :, :, x] * f2[:, :, :, x + c - 40]).mean(dim=1)
    torch.testing.assert_close(out[:, c, :, x], expected.detach())
    grad = torch.randn(out.shape, generator=g)
    g1, g2 = torch.autograd.grad(out, (f1, f2), grad)
    r1, r2 = torch.autograd.grad(op, (f1, f2), grad)
    torch.testing.assert_close(g1, r1)
    torch.testing.assert_close(g2, r2)


@pytest.mark.parametrize("body, shape, expected", [
    ("  correlation_param { kernel_size: 3 max_displacement: 4 pad: 4 stride_1: 2 stride_2: 2 }\n",
     (1, 2, 9, 20), (1, 5, 4, 9)),
    ("  correlation_param { kernel_size: 1 max_displacement: 4 single_direction: 1 }\n",
     (1, 2, 3, 10), (1, 5, 3, 2)),
    ("  correlation_param { kernel_size: 1 max_displacement: 3 pad: 3 correlation_type: SUBTRACT do_abs: true }\n",
     (2, 2, 3, 5), (2, 7, 3, 5)),
])
def test_shape_rule_and_forward_shape(body, shape, expected):
    layer, tops = make(corr_text(body), shape, shape)
    assert tops == [expected]
    f = torch.randn(shape, dtype=torch.float64)
    (out,) = layer(f, f.flip(-1))
    assert tuple(out.shape) == expected


def test_gradcheck_float64():
    body = "  correlation_param { kernel_size: 3 max_displacement: 2 pad: 2 stride_2: 1 }\n"
    layer, _ = make(corr_text(body), (1, 2, 4, 6), (1, 2, 4, 6))
    g = torch.Generator().manual_seed(3)
    f1 = torch.randn(1, 2, 4, 6, dtype=torch.float64, generator=g, requires_grad=True)
    f2 = torch.randn(1, 2, 4, 6, dtype=torch.float64, generator=g, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b: layer(a, b)[0], (f1, f2))


def test_even_kernel_size_is_located():
    text = corr_text("  correlation_param {\n    kernel_size: 2\n    max_displacement: 4\n  }\n")
    layer = build(text)
    with pytest.raises(LayerError, match="kernel_size must be odd") as info:
        layer.setup([(1, 2, 5, 16), (1, 2, 5, 16)])
    assert str(info.value).startswith(where(text, "kernel_size: 2") + ": layer 'l' (Correlation1D)")


@pytest.mark.parametrize("name, value, pattern", [("stride_2", 0, "stride_2 must be >= 1, got 0"),
                                                  ("single_direction", 3, "single_direction must be -1, 0 or 1")])
def test_out_of_range_parameter_is_located_at_its_field(name, value, pattern):
    text = corr_text(f"  correlation_param {{\n    kernel_size: 1\n    max_displacement: 4\n    {name}: {value}\n  }}\n")
    layer = build(text)
    with pytest.raises(LayerError, match=pattern) as info:
        layer.setup([(1, 2, 5, 16), (1, 2, 5, 16)])
    assert str(info.value).startswith(where(text, f"{name}: {value}") + ": layer 'l' (Correlation1D)")


def test_empty_output_is_a_layer_error():
    layer = build(corr_text("  correlation_param { kernel_size: 1 max_displacement: 10 }\n"))
    with pytest.raises(LayerError, match="empty output") as info:
        layer.setup([(1, 2, 5, 16), (1, 2, 5, 16)])
    assert str(info.value).startswith(LAYER_AT)


def test_missing_kernel_size_or_max_displacement():
    with pytest.raises(LayerError, match="kernel_size is not set"):
        make(corr_text("  correlation_param { max_displacement: 4 }\n"), (1, 1, 3, 9), (1, 1, 3, 9))
    with pytest.raises(LayerError, match="max_displacement is not set"):
        make(corr_text("  correlation_param { kernel_size: 1 }\n"), (1, 1, 3, 9), (1, 1, 3, 9))


def test_bottoms_must_match():
    layer = build(corr_text())
    with pytest.raises(LayerError, match="same shape"):
        layer.setup([(1, 2, 4, 8), (1, 3, 4, 8)])


def test_wrong_number_of_bottoms():
    layer = build(corr_text(bottoms=("a",)))
    with pytest.raises(LayerError, match="exactly 2 bottom") as info:
        layer.setup([(1, 2, 4, 8)])
    assert str(info.value).startswith(LAYER_AT + ": layer 'l' (Correlation1D)")


def test_unknown_field():
    text = corr_text("  correlation_param { kernel_size: 1 max_displacment: 4 }\n")
    with pytest.raises(SchemaError, match="CorrelationParameter has no field 'max_displacment'"):
        build(text)


def test_do_abs_is_ignored_as_the_fork_s_kernels_ignore_it_with_one_warning(caplog):
    # The fork's correlation1d_layer.cpp reads do_abs; its kernels never apply it. f2 = -f1, D = 0: the fork
    # gives -mean_ch f1^2 per column, [-8.5, -14.5, -22.5], not its absolute value.
    f1 = torch.tensor([[[[1.0, 2.0, 3.0]], [[4.0, 5.0, 6.0]]]])
    body = "  correlation_param { kernel_size: 1 max_displacement: 0 do_abs: true }\n"
    with caplog.at_level(logging.WARNING, logger="msfnet_caffe"):
        layer, tops = make(corr_text(body), f1.shape, f1.shape)
    (out,) = layer(f1, -f1)
    assert tops == [(1, 1, 1, 3)]
    assert out.flatten().tolist() == [-8.5, -14.5, -22.5]
    assert [record.getMessage() for record in caplog.records] == [
        f"{where(corr_text(body), 'do_abs')}: layer 'l' (Correlation1D): correlation_param.do_abs is true, which the "
        f"fork reads but none of its kernels applies: it has no effect, here as there"]
