"""EuclideanLoss: Caffe golden case, values, the 0-d top, shape rules, errors, gradient checks."""
from __future__ import annotations

import pytest
import torch
from golden import check_single_layer_case, layer_cases_of
from layer_helpers import LAYER_AT, build, layer_text, make, where

from msfnet_caffe.layers.base import LayerError
from msfnet_caffe.layers.euclidean_loss import EuclideanLossLayer  # (registers EuclideanLoss)
from msfnet_caffe.proto import SchemaError
from msfnet_caffe.testing import GradientChecker

CASES = layer_cases_of("EuclideanLoss")


def loss_layer(*shapes, body=""):
    return make(layer_text("EuclideanLoss", bottoms=("pred", "target"), tops=("loss",), body=body), *shapes)


def test_golden_cases_exist():
    assert "euclidean_loss" in {c.name for c in CASES}
    case = next(c for c in CASES if c.name == "euclidean_loss")
    assert case.meta["blob_shapes"]["loss"] == []  # Caffe's loss blob is 0-d


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_golden(case):
    check_single_layer_case(case)


def test_values_and_gradients():
    assert EuclideanLossLayer.is_loss
    layer, tops = loss_layer((2, 2), (2, 2), body="  loss_weight: 0.5\n")
    assert tops == [()]
    a = torch.tensor([[1.0, 2.0], [3.0, 4.0]], requires_grad=True)
    b = torch.tensor([[0.0, 0.0], [1.0, 1.0]], requires_grad=True)
    (loss,) = layer(a, b)
    assert loss.shape == () and loss.item() == pytest.approx((1 + 4 + 4 + 9) / (2 * 2))
    ga, gb = torch.autograd.grad(loss, [a, b], torch.tensor(0.5))  # Caffe's top diff: the loss_weight
    torch.testing.assert_close(ga, 0.5 * (a - b).detach() / 2)
    torch.testing.assert_close(gb, -ga)


def test_shapes_only_need_the_same_num_and_count_per_item():
    layer, tops = loss_layer((2, 3, 4), (2, 12))
    assert tops == [()]
    a, b = torch.randn(2, 3, 4, requires_grad=True), torch.randn(2, 12, requires_grad=True)
    (loss,) = layer(a, b)
    torch.testing.assert_close(loss, ((a - b.reshape(2, 3, 4)) ** 2).sum() / 4)
    _, gb = torch.autograd.grad(loss, [a, b])
    assert gb.shape == (2, 12)


@pytest.mark.parametrize("shapes, message", [
    (((2, 3), (3, 2)), "same first dimension"),
    (((2, 3), (2, 4)), "same dimension"),
    (((2, 1, 1, 1, 3), (2, 3)), "more than 4 axes"),
    (((), ()), "0-d"),
])
def test_shape_errors(shapes, message):
    layer = build(layer_text("EuclideanLoss", bottoms=("pred", "target"), tops=("loss",)))
    with pytest.raises(LayerError, match=message) as info:
        layer.setup(list(shapes))
    assert str(info.value).startswith(LAYER_AT + ": layer 'l' (EuclideanLoss)")


def test_arity_and_unknown_field():
    with pytest.raises(LayerError, match="exactly 2 bottom blobs, got 3") as info:
        build(layer_text("EuclideanLoss", bottoms=("a", "b", "c"), tops=("loss",))).setup([(1,)] * 3)
    assert str(info.value).startswith(LAYER_AT)
    with pytest.raises(LayerError, match="exactly 1 top blob, got 0"):
        build(layer_text("EuclideanLoss", bottoms=("a", "b"), tops=())).setup([(1,)] * 2)
    text = layer_text("EuclideanLoss", bottoms=("a", "b"), tops=("loss",), body="  euclidean_param { }\n")
    with pytest.raises(SchemaError, match="no field 'euclidean_param'") as info:
        build(text)
    assert str(info.value).startswith(where(text, "euclidean_param"))


def test_gradcheck_float64():
    layer, _ = loss_layer((2, 3, 2), (2, 6))
    a = torch.randn(2, 3, 2, dtype=torch.float64, requires_grad=True)
    b = torch.randn(2, 6, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x, y: layer(x, y)[0], (a, b))


def test_caffe_gradient_checker():
    # Caffe's EuclideanLossLayerTest TestGradient: GradientChecker(1e-2, 1e-2, 1701), CheckGradientExhaustive.
    layer, _ = loss_layer((10, 5, 1, 1), (10, 5, 1, 1))
    g = torch.Generator().manual_seed(1701)
    GradientChecker(1e-2, 1e-2, 1701).check_gradient_exhaustive(lambda b: layer(*b),
                                                                [torch.randn(10, 5, 1, 1, generator=g),
                                                                 torch.randn(10, 5, 1, 1, generator=g)])
