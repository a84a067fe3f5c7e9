"""TanH: Caffe golden case, values, errors, gradient checks."""
from __future__ import annotations

import pytest
import torch
from golden import check_single_layer_case, layer_cases_of
from layer_helpers import LAYER_AT, build, layer_text, make, where

import msfnet_caffe.layers.activations  # noqa: F401  (registers TanH)
from msfnet_caffe.layers.base import LayerError
from msfnet_caffe.proto import SchemaError
from msfnet_caffe.testing import GradientChecker

CASES = layer_cases_of("TanH")


def test_golden_cases_exist():
    assert "tanh" in {c.name for c in CASES}


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_golden(case):
    check_single_layer_case(case)


def test_values_and_gradient():
    layer, tops = make(layer_text("TanH", bottoms=("x",), tops=("x",)), (3,))  # in place is allowed
    assert tops == [(3,)]
    x = torch.tensor([-1.0, 0.0, 0.5], requires_grad=True)
    (y,) = layer(x)
    torch.testing.assert_close(y.detach(), torch.tanh(x.detach()))
    (grad,) = torch.autograd.grad(y.sum(), x)
    torch.testing.assert_close(grad, 1 - torch.tanh(x.detach()) ** 2)


def test_errors():
    with pytest.raises(LayerError, match="exactly 1 bottom") as info:
        build(layer_text("TanH", bottoms=())).setup([])
    assert str(info.value).startswith(LAYER_AT)
    text = layer_text("TanH", body="  tanh_param { engine: FAST }\n")
    with pytest.raises(SchemaError, match="DEFAULT, CAFFE, CUDNN") as info:
        build(text)
    assert str(info.value).startswith(where(text, "engine"))


def test_gradcheck_float64():
    layer, _ = make(layer_text("TanH"), (3, 4))
    x = torch.randn(3, 4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: layer(t)[0], (x,))


def test_caffe_gradient_checker():
    layer, _ = make(layer_text("TanH"), (2, 3, 4, 5))
    x = torch.randn(2, 3, 4, 5, generator=torch.Generator().manual_seed(1701))
    GradientChecker(1e-2, 1e-3).check_gradient_eltwise(lambda b: layer(*b), [x])
