"""L1Loss: hand-computed losses and gradients for each option, NaN masking, sign(0) = -1, gradcheck, errors."""
from __future__ import annotations

import math

import pytest
import torch
from layer_helpers import LAYER_AT, build, layer_text, make

import msfnet_caffe.layers.l1_loss  # noqa: F401  (registers L1Loss)
from msfnet_caffe.layers.base import LayerError

NAN = float("nan")
EPS = float(torch.tensor(1e-2, dtype=torch.float32))


def loss_text(body="", bottoms=("pred", "gt")):
    return layer_text("L1Loss", bottoms=bottoms, body=body)


def run(body, x0, x1=None):
    bottoms = ("pred", "gt") if x1 is not None else ("pred",)
    shapes = [tuple(x0.shape)] + ([tuple(x1.shape)] if x1 is not None else [])
    layer, tops = make(loss_text(body, bottoms), *shapes)
    assert tops == [()]
    x0 = x0.clone().requires_grad_(True)
    args = [x0]
    if x1 is not None:
        x1 = x1.clone().requires_grad_(True)
        args.append(x1)
    (loss,) = layer(*args)
    assert loss.shape == ()
    grads = torch.autograd.grad(loss * 2.0, args)  # top_diff = loss_weight 2
    return loss.detach(), grads


# N = 2, C = 2, H = 1, W = 2; diff = pred - gt
PRED = torch.tensor([[[[1.0, 2.0]], [[0.0, -3.0]]], [[[0.5, 1.0]], [[4.0, 0.0]]]])
GT = torch.tensor([[[[0.0, NAN]], [[0.0, -1.0]]], [[[1.0, 1.0]], [[NAN, 2.0]]]])
# diff:             [[1, nan], [0, -2]],         [[-0.5, 0], [nan, -2]]


def test_default_divides_by_batch_and_masks_nans():
    loss, (g0, g1) = run("", PRED, GT)
    assert loss.item() == pytest.approx((1 + 0 + 2 + 0.5 + 0 + 2) / 2)
    # sign(0) = -1 (diff 0 at [0,1,0,0] and [1,0,0,1]); NaNs get 0
    expected = torch.tensor([[[[1.0, 0.0]], [[-1.0, -1.0]]], [[[-1.0, -1.0]], [[0.0, -1.0]]]]) * 2.0 / 2
    torch.testing.assert_close(g0, expected)
    torch.testing.assert_close(g1, -expected)


def test_normalize_by_num_entries():
    loss, (g0, _) = run("  l1_loss_param { normalize_by_num_entries: true }\n", PRED, GT)
    norm = 6 / 2  # 6 non-NaN entries / 2 channels
    assert loss.item() == pytest.approx(5.5 / norm)
    assert g0[0, 0, 0, 0].item() == pytest.approx(2.0 / norm)


def test_one_bottom_is_loss_against_zero():
    x = torch.tensor([[[[1.0, -2.0, 0.0, NAN]]]])
    loss, (g0,) = run("", x)
    assert loss.item() == pytest.approx(3.0)
    torch.testing.assert_close(g0, torch.tensor([[[[2.0, -2.0, -2.0, 0.0]]]]))


def test_plateau_l1():
    # |diff| < 0.75 is masked: the 0.5 and the zeros
    loss, (g0, _) = run("  l1_loss_param { plateau: 0.75 }\n", PRED, GT)
    assert loss.item() == pytest.approx((1 + 2 + 2) / 2)
    expected = torch.tensor([[[[1.0, 0.0]], [[0.0, -1.0]]], [[[0.0, 0.0]], [[0.0, -1.0]]]])
    torch.testing.assert_close(g0, expected)


def test_plateau_normalization_counts_before_plateau():
    loss, _ = run("  l1_loss_param { plateau: 0.75 normalize_by_num_entries: true }\n", PRED, GT)
    assert loss.item() == pytest.approx(5.0 / 3.0)


def test_l2_per_location_with_epsilon():
    loss, (g0, g1) = run("  l1_loss_param { l2_per_location: true }\n", PRED, GT)
    # per location (n, x): channel diffs with NaN -> 0
    d = torch.tensor([[[[1.0, 0.0]], [[0.0, -2.0]]], [[[-0.5, 0.0]], [[0.0, -2.0]]]], dtype=torch.float64)
    s = (d * d).sum(dim=1, keepdim=True)
    root = torch.sqrt(s + EPS)
    assert loss.item() == pytest.approx(root.sum().item() / 2, rel=1e-6)
    assert loss.item() == pytest.approx((math.sqrt(1 + EPS) + math.sqrt(4 + EPS) + math.sqrt(0.25 + EPS)
                                         + math.sqrt(4 + EPS)) / 2, rel=1e-6)
    expected = (2.0 * d / root / 2).to(torch.float32)
    torch.testing.assert_close(g0, expected)
    torch.testing.assert_close(g1, -expected)


def test_l2_epsilon_and_fully_masked_location():
    x = torch.tensor([[[[3.0, NAN]], [[4.0, NAN]]]])
    loss, (g0,) = run("  l1_loss_param { l2_per_location: true epsilon: 0.5 }\n", x)
    assert loss.item() == pytest.approx(math.sqrt(25.5) + math.sqrt(0.5), rel=1e-6)
    torch.testing.assert_close(g0, torch.tensor([[[[6 / math.sqrt(25.5), 0.0]], [[8 / math.sqrt(25.5), 0.0]]]]))


def test_l2_plateau_zeroes_locations_below_it():
    x = torch.tensor([[[[0.3, 3.0]], [[0.4, 4.0]]]])  # location norms 0.5 and 5
    loss, (g0,) = run("  l1_loss_param { l2_per_location: true plateau: 1 }\n", x)
    assert loss.item() == pytest.approx(math.sqrt(25 + EPS), rel=1e-6)
    r = math.sqrt(25 + EPS)
    torch.testing.assert_close(g0, torch.tensor([[[[0.0, 6 / r]], [[0.0, 8 / r]]]]))


@pytest.mark.parametrize("body", ["", "  l1_loss_param { normalize_by_num_entries: true plateau: 0.1 }\n",
                                  "  l1_loss_param { l2_per_location: true epsilon: 0.1 }\n"])
def test_gradcheck_float64(body):
    g = torch.Generator().manual_seed(2)
    x0 = torch.randn(2, 3, 2, 3, dtype=torch.float64, generator=g)
    x1 = torch.randn(2, 3, 2, 3, dtype=torch.float64, generator=g)
    x1 = torch.where((x0 - x1).abs() < 0.2, x1 + 0.5, x1)  # away from the kinks (0 and the plateau)
    x1[0, 1, 0, 2] = NAN
    layer, _ = make(loss_text(body), x0.shape, x1.shape)
    x0.requires_grad_(True)
    x1.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: layer(a, b)[0], (x0, x1))


def test_bottoms_must_agree():
    layer = build(loss_text())
    with pytest.raises(LayerError, match="same num and count") as info:
        layer.setup([(2, 1, 3, 3), (2, 1, 3, 4)])
    assert str(info.value).startswith(LAYER_AT + ": layer 'l' (L1Loss)")


def test_arity_and_is_loss():
    layer = build(layer_text("L1Loss", bottoms=("a", "b", "c")))
    assert layer.is_loss
    with pytest.raises(LayerError, match="at most 2 bottom"):
        layer.setup([(1, 1, 2, 2)] * 3)
