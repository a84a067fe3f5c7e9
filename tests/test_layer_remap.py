"""Remap (CRL's Caffe): forward and backward against a per-pixel transcription of CRL's remap_layer.cpp loops
(float32, corners outside the image read as 0 one by one), gradcheck in float64 away from integer coordinates,
Caffe's gradient checker, the shape rule, CRL's set-up checks, and CRL's use in a net (the right image warped
into the left view by coord_canon minus a disparity)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from layer_helpers import build, layer_text, make

import msfnet_caffe.layers.remap  # noqa: F401  (registers Remap)
from msfnet_caffe.layers.base import LayerError
from msfnet_caffe.testing import GradientChecker


def remap_text(bottoms=("values", "coords")):
    return layer_text("Remap", bottoms=bottoms)


def _value(v, x, y, c, n):
    """CRL's getvalue: 0 outside the image."""
    h, w = v.shape[2:]
    return v[n, c, y, x] if 0 <= x <= w - 1 and 0 <= y <= h - 1 else np.float32(0)


def crl_forward(v, coords):
    """CRL's Forward_cpu, loop by loop, in float32."""
    f = np.float32
    n_, c_ = v.shape[:2]
    h1, w1 = coords.shape[2:]
    top = np.zeros((n_, c_, h1, w1), f)
    for n in range(n_):
        for c in range(c_):
            for h in range(h1):
                for w in range(w1):
                    x, y = f(coords[n, 0, h, w]), f(coords[n, 1, h, w])
                    x0, y0 = math.floor(x), math.floor(y)
                    wx, wy = f(x - f(x0)), f(y - f(y0))
                    w00, w01, w10, w11 = (f(1) - wx) * (f(1) - wy), (f(1) - wx) * wy, wx * (f(1) - wy), wx * wy
                    top[n, c, h, w] = (w00 * _value(v, x0, y0, c, n) + w01 * _value(v, x0, y0 + 1, c, n)
                                       + w10 * _value(v, x0 + 1, y0, c, n) + w11 * _value(v, x0 + 1, y0 + 1, c, n))
    return top


def crl_backward(v, coords, top_diff):
    """CRL's Backward_cpu, loop by loop (float64 sums, so that only the formulas are compared)."""
    n_, c_, h0, w0 = v.shape
    h1, w1 = coords.shape[2:]
    grad_v, grad_coords = np.zeros(v.shape), np.zeros(coords.shape)
    for n in range(n_):
        for c in range(c_):
            for h in range(h1):
                for w in range(w1):
                    x, y = float(coords[n, 0, h, w]), float(coords[n, 1, h, w])
                    x0, y0 = math.floor(x), math.floor(y)
                    wx, wy = x - x0, y - y0
                    v00, v01 = _value(v, x0, y0, c, n), _value(v, x0, y0 + 1, c, n)
                    v10, v11 = _value(v, x0 + 1, y0, c, n), _value(v, x0 + 1, y0 + 1, c, n)
                    g = top_diff[n, c, h, w]
                    grad_coords[n, 0, h, w] += ((wy - 1) * v00 - wy * v01 + (1 - wy) * v10 + wy * v11) * g
                    grad_coords[n, 1, h, w] += ((wx - 1) * v00 - wx * v10 + (1 - wx) * v01 + wx * v11) * g
                    for (cx, cy), weight in (((x0, y0), (1 - wx) * (1 - wy)), ((x0, y0 + 1), (1 - wx) * wy),
                                             ((x0 + 1, y0), wx * (1 - wy)), ((x0 + 1, y0 + 1), wx * wy)):
                        if 0 <= cx <= w0 - 1 and 0 <= cy <= h0 - 1:
                            grad_v[n, c, cy, cx] += weight * g
    return grad_v, grad_coords


def coordinates(n, h1, w1, h0, w0, seed, dtype=torch.float32):
    """Positions over the image and up to 1.5 px beyond each border (where corners fall outside), kept 0.05
    away from integers (floor's jumps)."""
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 1, h1, w1, generator=g, dtype=torch.float64) * (w0 + 2) - 1.5
    y = torch.rand(n, 1, h1, w1, generator=g, dtype=torch.float64) * (h0 + 2) - 1.5
    coords = torch.cat([x, y], 1)
    fraction = coords - coords.floor()
    coords = torch.where((fraction < 0.05) | (fraction > 0.95), coords.floor() + 0.5, coords)
    return coords.to(dtype)


@pytest.mark.parametrize("values_shape, coords_hw", [((2, 3, 5, 7), (4, 6)), ((1, 1, 1, 1), (3, 2)),
                                                     ((1, 2, 6, 4), (6, 4))])
def test_forward_and_backward_match_crl_s_loops(values_shape, coords_hw):
    n, c, h0, w0 = values_shape
    values = torch.randn(values_shape, generator=torch.Generator().manual_seed(0)).requires_grad_()
    coords = coordinates(n, *coords_hw, h0, w0, seed=1).requires_grad_()
    layer, tops = make(remap_text(), values.shape, coords.shape)
    assert tops == [(n, c, *coords_hw)]
    (top,) = layer(values, coords)
    expected = crl_forward(values.detach().numpy(), coords.detach().numpy())
    np.testing.assert_array_equal(top.detach().numpy(), expected)  # the same float32 operations, in order
    grad = torch.randn(top.shape, generator=torch.Generator().manual_seed(2))
    grad_values, grad_coords = torch.autograd.grad(top, (values, coords), grad)
    want_values, want_coords = crl_backward(values.detach().numpy(), coords.detach().numpy(), grad.numpy())
    np.testing.assert_allclose(grad_values.numpy(), want_values, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(grad_coords.numpy(), want_coords, rtol=1e-5, atol=1e-5)


def test_corners_outside_the_image_are_zero_one_by_one():
    values = torch.arange(1.0, 7.0).view(1, 1, 2, 3)  # [[1, 2, 3], [4, 5, 6]]
    coords = torch.tensor([[[[-0.5, 2.5, 1.0, -1.0, 5.0]], [[0.0, 1.0, 1.5, 0.0, 0.0]]]])
    (top,) = make(remap_text(), values.shape, coords.shape)[0](values, coords)
    # x -0.5 on row 0: half of V(0, 0); x 2.5 on row 1: half of V(2, 1); (1, 1.5): half of V(1, 1), its row 2
    # being outside; x -1 (its corner x0 + 1 = 0 weighs 0) and x 5: nothing.
    assert top.flatten().tolist() == [0.5, 3.0, 2.5, 0.0, 0.0]


def test_gradcheck_float64():
    values = torch.randn(2, 2, 4, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    coords = coordinates(2, 3, 4, 4, 5, seed=4, dtype=torch.float64)
    layer, _ = make(remap_text(), values.shape, coords.shape)
    assert torch.autograd.gradcheck(lambda a, b: layer(a, b)[0],
                                    (values.requires_grad_(True), coords.requires_grad_(True)))


def test_caffe_gradient_checker():
    values = torch.randn(2, 3, 4, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(1701))
    coords = coordinates(2, 4, 5, 4, 5, seed=1701, dtype=torch.float64)
    layer, _ = make(remap_text(), values.shape, coords.shape)
    result = GradientChecker(1e-2, 1e-3).check_gradient(lambda b: layer(*b), [values, coords])
    assert result.num_checked == values.numel() + coords.numel()


def test_crl_s_set_up_checks_are_layer_errors():
    with pytest.raises(LayerError, match="Remap requires coords blob \\(bottom\\[1\\]\\) to have only 2 channels"):
        make(remap_text(), (1, 3, 4, 5), (1, 3, 4, 5))
    with pytest.raises(LayerError, match="Remap requires num to be the same for both bottom blobs"):
        make(remap_text(), (2, 3, 4, 5), (1, 2, 4, 5))
    with pytest.raises(LayerError, match="must be 4-D"):
        make(remap_text(), (3, 4, 5), (1, 2, 4, 5))
    with pytest.raises(LayerError, match="exactly 2 bottom"):
        build(remap_text(bottoms=("values",))).setup([(1, 3, 4, 5)])


def test_in_a_net_as_crl_warps_the_right_image():
    """CRL's DispResNet input: coord_map = coord_canon - (disparity, 0), then Remap of the right image; with a
    constant integer disparity d the warped right image is the right image shifted by d, 0 in the first d
    columns."""
    from msfnet_caffe.net import Net

    h, w, d = 4, 9, 2
    text = f"""
layer {{ name: "in" type: "Input" top: "right" top: "coord_canon" top: "disp" top: "zero"
        input_param {{ shape {{ dim: 1 dim: 3 dim: {h} dim: {w} }} shape {{ dim: 1 dim: 2 dim: {h} dim: {w} }}
                      shape {{ dim: 1 dim: 1 dim: {h} dim: {w} }} shape {{ dim: 1 dim: 1 dim: {h} dim: {w} }} }} }}
layer {{ name: "flow" type: "Concat" bottom: "disp" bottom: "zero" top: "flow" }}
layer {{ name: "coord_map" type: "Eltwise" bottom: "coord_canon" bottom: "flow" top: "coord_map"
        eltwise_param {{ operation: SUM coeff: 1 coeff: -1 }} }}
layer {{ name: "warp" type: "Remap" bottom: "right" bottom: "coord_map" top: "right_warped" }}
"""
    net = Net(text, "TEST")
    right = torch.randn(1, 3, h, w, generator=torch.Generator().manual_seed(5))
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32),
                            indexing="ij")
    coord_canon = torch.stack([xs, ys]).unsqueeze(0)
    outputs = net(right=right, coord_canon=coord_canon, disp=torch.full((1, 1, h, w), float(d)),
                  zero=torch.zeros(1, 1, h, w))
    warped = outputs["right_warped"]
    assert torch.equal(warped[..., d:], right[..., :w - d])
    assert torch.equal(warped[..., :d], torch.zeros(1, 3, h, d))
