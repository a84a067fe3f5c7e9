"""ReLU: Caffe golden cases, the gradient at exactly 0, errors, gradient checks."""
from __future__ import annotations

import math

import pytest
import torch
from golden import golden_tests
from layer_helpers import LAYER_AT, build, check_gradient_eltwise, gradcheck_float64, layer_text, make, where

import msfnet_caffe.layers.relu  # noqa: F401  (registers ReLU)
from msfnet_caffe.layers.base import LayerError
from msfnet_caffe.proto import SchemaError

CASES, test_golden_cases_exist, test_golden = golden_tests("ReLU", "relu_slope0", "relu_slope0p1")


@pytest.mark.parametrize("slope, expected_grad", [(None, [0.0, 0.0, 0.0, 1.0]), (0.1, [0.1, 0.1, 0.1, 1.0])])
def test_values_and_gradient_at_zero(slope, expected_grad):
    body = "" if slope is None else f"  relu_param {{ negative_slope: {slope} }}\n"
    layer, tops = make(layer_text("ReLU", body=body), (4,))
    assert tops == [(4,)]
    x = torch.tensor([-2.0, -0.0, 0.0, 3.0], requires_grad=True)
    (y,) = layer(x)
    s = 0.0 if slope is None else float(torch.tensor(slope, dtype=torch.float32))
    torch.testing.assert_close(y.detach(), torch.tensor([-2.0 * s, 0.0, 0.0, 3.0]))
    (grad,) = torch.autograd.grad(y, x, torch.full((4,), 2.0))
    # Caffe: top_diff * ((x > 0) + slope * (x <= 0)): the slope at exactly 0.
    torch.testing.assert_close(grad, 2.0 * torch.tensor(expected_grad))


def test_slope_is_float32_and_engine_accepted():
    layer, _ = make(layer_text("ReLU", body="  relu_param { negative_slope: 0.1 engine: CUDNN }\n"), (3,))
    assert layer.params.negative_slope == float(torch.tensor(0.1, dtype=torch.float32))


def test_in_place_allowed():
    _, tops = make(layer_text("ReLU", bottoms=("x",), tops=("x",)), (2, 3))
    assert tops == [(2, 3)]


def test_wrong_number_of_bottoms():
    layer = build(layer_text("ReLU", bottoms=("a", "b")))
    with pytest.raises(LayerError, match="exactly 1 bottom") as info:
        layer.setup([(2,), (2,)])
    assert str(info.value).startswith(LAYER_AT + ": layer 'l' (ReLU)")


def test_unknown_field():
    text = layer_text("ReLU", body="  relu_param {\n    negativ_slope: 0.1\n  }\n")
    with pytest.raises(SchemaError, match="ReLUParameter has no field 'negativ_slope'") as info:
        build(text)
    assert str(info.value).startswith(where(text, "negativ_slope"))


def test_gradcheck_float64():
    gradcheck_float64(layer_text("ReLU", body="  relu_param { negative_slope: 0.3 }\n"), (2, 3, 4), avoid_zero=True)


@pytest.mark.parametrize("slope", [0.0, 0.01])
def test_caffe_gradient_checker(slope):
    # Caffe's test_neuron_layer: GradientChecker(1e-2, 1e-3, 1701, 0., 0.01), CheckGradientEltwise.
    result = check_gradient_eltwise(layer_text("ReLU", body=f"  relu_param {{ negative_slope: {slope} }}\n"),
                                          1e-2, 1e-3, 1701, kink=0.0, kink_range=0.01)
    assert result.num_checked > 0


SPECIAL = [-2.0, -1e-40, -0.0, 0.0, 1e-40, 3.0, float("nan"), float("inf"), -float("inf")]


def caffe_relu(x: torch.Tensor, slope: float) -> torch.Tensor:
    """relu_layer.cpp's Forward_cpu, element by element: std::max(x, 0) + slope * std::min(x, 0) (std::max(a, b)
    is a < b ? b : a, std::min(a, b) is b < a ? b : a)."""
    zero = torch.zeros((), dtype=x.dtype)
    s = torch.tensor(slope, dtype=x.dtype)
    return torch.stack([(zero if v < 0 else v) + s * (zero if 0 < v else v) for v in x])


def caffe_relu_backward(x: torch.Tensor, top_diff: torch.Tensor, slope: float) -> torch.Tensor:
    """relu_layer.cpp's Backward_cpu: top_diff * ((x > 0) + slope * (x <= 0))."""
    s = torch.tensor(slope, dtype=x.dtype)
    return top_diff * ((x > 0).to(x.dtype) + s * (x <= 0).to(x.dtype))


def same_bits(a: torch.Tensor, b: torch.Tensor) -> list[bool]:
    """Per element: equal with the same sign (signed zeros told apart), or both NaN."""
    return [(math.isnan(p) and math.isnan(q)) or (p == q and math.copysign(1, p) == math.copysign(1, q))
            for p, q in zip(a.tolist(), b.tolist())]


# A negative slope runs in place only without autograd (test_in_place_only_when_the_net_asks checks it): its
# in-place form with autograd is not a case.
@pytest.mark.parametrize(("slope", "in_place"), [(0.0, False), (0.0, True), (0.1, False), (0.1, True),
                                                 (-0.5, False)])
def test_caffe_rule_at_zero_signed_zero_nan_and_infinities(slope, in_place):
    layer, _ = make(layer_text("ReLU", body=f"  relu_param {{ negative_slope: {slope} }}\n"), (len(SPECIAL),))
    s = layer.params.negative_slope
    assert layer.can_compute_in_place(autograd=True) == (slope >= 0)
    x = torch.tensor(SPECIAL)
    top_diff = torch.tensor([1.0, -1.0, 2.0, -3.0, 4.0, 5.0, 6.0, 7.0, -8.0])
    leaf = x.clone().requires_grad_()
    bottom = leaf * 1  # a non-leaf the layer may overwrite
    layer.overwrite_bottom = in_place
    try:
        (y,) = layer(bottom)
    finally:
        layer.overwrite_bottom = False
    assert (y.data_ptr() == bottom.data_ptr()) == in_place
    y.backward(top_diff)
    forward, backward = caffe_relu(x, s), caffe_relu_backward(x, top_diff, s)
    # Caffe's forward exactly, except the sign of zero where x < 0 and slope is 0 (x * 0 = -0.0; Caffe's
    # 0 + 0 * x = +0.0) and where x = +0 and slope < 0 (+0 * slope = -0.0).
    sign_of_zero_only = {0: slope == 0.0, 1: slope == 0.0, 3: slope < 0, 8: False}
    for i, same in enumerate(same_bits(y.detach(), forward)):
        assert same or (sign_of_zero_only.get(i) and y[i] == forward[i]), (i, y[i], forward[i])
    # Caffe's gradient exactly, except at NaN with a non-zero slope (grad * slope; Caffe's grad * 0).
    for i, same in enumerate(same_bits(leaf.grad, backward)):
        assert same or (math.isnan(SPECIAL[i]) and slope != 0.0), (i, leaf.grad[i], backward[i])


def test_in_place_only_when_the_net_asks():
    layer, _ = make(layer_text("ReLU", bottoms=("x",), tops=("x",)), (2, 3))
    x = torch.randn(2, 3)
    (y,) = layer(x)
    assert y.data_ptr() != x.data_ptr() and (x < 0).any()  # a direct call leaves its argument alone
    negative, _ = make(layer_text("ReLU", body="  relu_param { negative_slope: -0.1 }\n"), (2, 3))
    assert layer.can_compute_in_place(True) and layer.can_compute_in_place(False)
    # In place, the backward reads the top, whose sign tells x > 0 only for a slope >= 0.
    assert not negative.can_compute_in_place(True) and negative.can_compute_in_place(False)
