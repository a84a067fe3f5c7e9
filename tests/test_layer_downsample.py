"""Downsample: constants, a factor-2 ramp, NaN handling, the top shape from bottom 1 or the parameters."""
from __future__ import annotations

import math

import pytest
import torch
from layer_helpers import LAYER_AT, build, layer_text, make, where

import msfnet_caffe.layers.downsample  # noqa: F401  (registers Downsample)
from msfnet_caffe.layers.base import LayerError
from msfnet_caffe.layers.downsample import tent_weights


def two_bottoms():
    return layer_text("Downsample", bottoms=("gt", "pred"))


def sized(h, w):
    return layer_text("Downsample", bottoms=("gt",), body=f"  downsample_param {{ top_height: {h} top_width: {w} }}\n")


def test_shape_from_bottom1():
    layer, tops = make(two_bottoms(), (2, 1, 16, 32), (2, 5, 4, 8))
    assert tops == [(2, 1, 4, 8)]
    (out,) = layer(torch.rand(2, 1, 16, 32), torch.rand(2, 5, 4, 8))
    assert out.shape == (2, 1, 4, 8)


def test_shape_from_params():
    layer, tops = make(sized(3, 5), (1, 2, 12, 20))
    assert tops == [(1, 2, 3, 5)]
    (out,) = layer(torch.rand(1, 2, 12, 20))
    assert out.shape == (1, 2, 3, 5)


def test_constant_stays_constant_and_no_grad():
    layer, _ = make(sized(5, 7), (2, 1, 17, 29))
    x = torch.full((2, 1, 17, 29), 3.25, requires_grad=True)
    (out,) = layer(x)
    assert not out.requires_grad
    torch.testing.assert_close(out, torch.full((2, 1, 5, 7), 3.25))


def test_factor_two_ramp():
    layer, _ = make(sized(2, 5), (1, 1, 2, 9))
    x = torch.arange(9.0).expand(1, 1, 2, 9).contiguous()
    (out,) = layer(x)
    # centres 0, 2, 4, 6, 8 with tent weights (0.5, 1, 0.5): the ramp inside, the clipped tent at the borders
    row = torch.tensor([0.5 / 1.5, 2.0, 4.0, 6.0, (8 + 0.5 * 7) / 1.5])
    torch.testing.assert_close(out, row.expand(1, 1, 2, 5))
    # values are not rescaled, and a 2-D ramp works along H too
    layer, _ = make(sized(5, 2), (1, 1, 9, 2))
    (out,) = layer(x.transpose(2, 3).contiguous())
    torch.testing.assert_close(out, row.reshape(1, 1, 5, 1).expand(1, 1, 5, 2))


def test_tent_weights():
    w = tent_weights(9, 5, torch.float64)
    assert w.shape == (5, 9)
    torch.testing.assert_close(w[2], torch.tensor([0, 0, 0, 0.5, 1, 0.5, 0, 0, 0], dtype=torch.float64))
    torch.testing.assert_close(tent_weights(4, 4), torch.eye(4))


def test_nan_handling():
    layer, _ = make(sized(2, 5), (1, 1, 2, 9))
    base = torch.arange(9.0)

    def at_centre(nan_at):
        x = base.clone()
        x[list(nan_at)] = float("nan")
        return layer(x.expand(1, 1, 2, 9).contiguous())[0][0, 0, 0, 2].item()

    assert math.isnan(at_centre([3, 4]))  # NaN weight 1.5 of 2: more than half
    assert at_centre([3]) == pytest.approx((4 + 0.5 * 5) / 1.5)  # NaN weight 0.5 of 2: ignored
    # exactly half the weight NaN is not "more than half": the valid samples' mean
    assert at_centre([4]) == pytest.approx(4.0)
    assert at_centre([3, 5]) == pytest.approx(4.0)
    assert at_centre([]) == pytest.approx(4.0)


def test_all_nan_is_nan():
    layer, _ = make(sized(2, 2), (1, 1, 4, 4))
    (out,) = layer(torch.full((1, 1, 4, 4), float("nan")))
    assert torch.isnan(out).all()


def test_missing_top_size_is_an_error():
    layer = build(layer_text("Downsample", bottoms=("gt",)))
    with pytest.raises(LayerError, match="top_height must be set") as info:
        layer.setup([(1, 1, 8, 8)])
    assert str(info.value).startswith(LAYER_AT + ": layer 'l' (Downsample)")
    text = sized(4, 1)
    with pytest.raises(LayerError, match="top_width") as info:
        make(text, (1, 1, 8, 8))
    assert str(info.value).startswith(where(text, "top_width"))


def test_bottoms_must_be_4d_and_arity():
    with pytest.raises(LayerError, match="must be 4-D"):
        make(two_bottoms(), (1, 8, 8), (1, 1, 4, 4))
    layer = build(layer_text("Downsample", bottoms=("a", "b", "c")))
    with pytest.raises(LayerError, match="at most 2 bottom"):
        layer.setup([(1, 1, 4, 4)] * 3)
