"""DisparityWarp layer: one and two tops, equal to the operator, shape errors, arity."""
from __future__ import annotations

import pytest
import torch
from layer_helpers import LAYER_AT, build, layer_text, make

import msfnet_caffe.layers.disparity_warp  # noqa: F401  (registers DisparityWarp)
from msfnet_caffe.layers.base import LayerError
from msfnet_caffe.ops import disparity_warp, disparity_warp_reference


def inputs(dtype=torch.float32):
    g = torch.Generator().manual_seed(5)
    feature = torch.randn(2, 3, 4, 7, generator=g, dtype=dtype)
    disparity = (torch.rand(2, 1, 4, 7, generator=g, dtype=dtype) * 4 - 0.5)
    return feature.requires_grad_(True), disparity.requires_grad_(True)


def test_one_top():
    layer, tops = make(layer_text("DisparityWarp", bottoms=("f", "d"), tops=("w",)), (2, 3, 4, 7), (2, 1, 4, 7))
    assert tops == [(2, 3, 4, 7)]
    feature, disparity = inputs()
    out = layer(feature, disparity)
    assert len(out) == 1
    expected, _ = disparity_warp_reference(feature.detach(), disparity.detach())
    torch.testing.assert_close(out[0].detach(), expected)
    g = torch.randn(out[0].shape)
    ours = torch.autograd.grad(out[0], (feature, disparity), g)
    theirs = torch.autograd.grad(disparity_warp(feature, disparity)[0], (feature, disparity), g)
    for a, b in zip(ours, theirs):
        torch.testing.assert_close(a, b)


def test_two_tops_and_known_values():
    layer, tops = make(layer_text("DisparityWarp", bottoms=("f", "d"), tops=("w", "valid")), (1, 1, 1, 4),
                       (1, 1, 1, 4))
    assert tops == [(1, 1, 1, 4), (1, 1, 1, 4)]
    feature = torch.tensor([[[[10.0, 20.0, 30.0, 40.0]]]])
    disparity = torch.tensor([[[[0.0, 0.5, 3.0, -1.0]]]])
    warped, valid = layer(feature, disparity)
    # x - d = 0, 0.5, -1 (outside), 4 (outside)
    torch.testing.assert_close(warped, torch.tensor([[[[10.0, 15.0, 0.0, 0.0]]]]))
    torch.testing.assert_close(valid, torch.tensor([[[[1.0, 1.0, 0.0, 0.0]]]]))


def test_gradcheck_float64():
    layer, _ = make(layer_text("DisparityWarp", bottoms=("f", "d")), (2, 3, 4, 7), (2, 1, 4, 7))
    feature, disparity = inputs(torch.float64)
    # keep x - d away from integers, where the interpolation has kinks
    with torch.no_grad():
        disparity.copy_(torch.floor(disparity) + 0.25 + 0.5 * torch.rand_like(disparity))
    assert torch.autograd.gradcheck(lambda f, d: layer(f, d)[0], (feature, disparity))


def test_disparity_shape_error():
    layer = build(layer_text("DisparityWarp", bottoms=("f", "d")))
    with pytest.raises(LayerError, match="disparity must have shape") as info:
        layer.setup([(2, 3, 4, 7), (2, 2, 4, 7)])
    assert str(info.value).startswith(LAYER_AT + ": layer 'l' (DisparityWarp)")


@pytest.mark.parametrize("bottoms, tops, match", [
    (("f",), ("w",), "exactly 2 bottom"),
    (("f", "d"), ("w", "v", "x"), "at most 2 top"),
])
def test_arity(bottoms, tops, match):
    layer = build(layer_text("DisparityWarp", bottoms=bottoms, tops=tops))
    with pytest.raises(LayerError, match=match):
        layer.setup([(1, 1, 2, 2)] * len(bottoms))
