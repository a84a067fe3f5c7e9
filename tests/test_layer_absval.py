"""AbsVal: Caffe golden case, sign(0) = 0, no in-place, errors, gradient checks."""
from __future__ import annotations

import pytest
import torch
from golden import check_single_layer_case, layer_cases_of
from layer_helpers import LAYER_AT, build, layer_text, make, where

import msfnet_caffe.layers.activations  # noqa: F401  (registers AbsVal)
from msfnet_caffe.layers.base import LayerError
from msfnet_caffe.proto import SchemaError
from msfnet_caffe.testing import GradientChecker

CASES = layer_cases_of("AbsVal")


def test_golden_cases_exist():
    assert "absval" in {c.name for c in CASES}


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_golden(case):
    check_single_layer_case(case)


def test_values_and_gradient_at_zero():
    layer, tops = make(layer_text("AbsVal"), (4,))
    assert tops == [(4,)]
    x = torch.tensor([-2.0, -0.0, 0.0, 3.0], requires_grad=True)
    (y,) = layer(x)
    torch.testing.assert_close(y.detach(), torch.tensor([2.0, 0.0, 0.0, 3.0]))
    (grad,) = torch.autograd.grad(y, x, torch.tensor([1.0, 5.0, 5.0, 2.0]))
    assert torch.equal(grad, torch.tensor([-1.0, 0.0, 0.0, 2.0]))  # caffe_cpu_sign(0) == 0


def test_no_in_place():
    with pytest.raises(LayerError, match="does not allow in-place") as info:
        make(layer_text("AbsVal", bottoms=("x",), tops=("x",)), (2,))
    assert str(info.value).startswith(LAYER_AT)


def test_has_no_parameters():
    text = layer_text("AbsVal", body="  relu_param { negative_slope: 1 }\n")
    with pytest.raises((LayerError, SchemaError)) as info:
        build(text)
    assert str(info.value).startswith(where(text, "relu_param"))


def test_gradcheck_float64():
    layer, _ = make(layer_text("AbsVal"), (3, 4))
    x = torch.randn(3, 4, dtype=torch.float64)
    x = torch.where(x.abs() < 1e-3, torch.full_like(x, 0.5), x).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda t: layer(t)[0], (x,))


def test_caffe_gradient_checker():
    layer, _ = make(layer_text("AbsVal"), (2, 3, 4, 5))
    x = torch.randn(2, 3, 4, 5, generator=torch.Generator().manual_seed(1701))
    # Caffe's TestAbsGradient: GradientChecker(1e-2, 1e-3, 1701, 0., 0.01).
    GradientChecker(1e-2, 1e-3, 1701, 0.0, 0.01).check_gradient_eltwise(lambda b: layer(*b), [x])
