"""Resample: every type against a per-pixel transcription of the fork's CUDA kernels (odd sizes, up and down,
unequal factors, antialias on and off), shapes, refused AREA and backward, parameter errors."""
from __future__ import annotations

import logging
import math

import numpy as np
import pytest
import torch
from layer_helpers import LAYER_AT, build, layer_text, make, where

import msfnet_caffe.layers.resample  # noqa: F401  (registers Resample)
from msfnet_caffe.layers.base import LayerError

f32 = np.float32


# --- the fork's kernels, transcribed one output element at a time (resample_layer.cu) -------------------------

def cuda_round(v):
    return int(math.copysign(math.floor(abs(float(v)) + 0.5), float(v)))


def fma(a, b, c):
    """nvcc's contraction of a * b + c into one float32 fused multiply-add (one rounding)."""
    return f32(float(a) * float(b) + float(c))


def position(out_index, f, f_other):
    return f32(fma(f32(out_index), f, f_other / f32(2)) - f32(0.5))


def bicubic(t):
    x = f32(abs(t))
    if x <= 1:
        return f32(x * x * (f32(1.5) * x - f32(2.5)) + f32(1))
    if x < 2:
        return f32(x * (x * (f32(-0.5) * x + f32(2.5)) - f32(4)) + f32(2))
    return f32(0)


def triangle(t):
    if -1 <= t < 0:
        return f32(t + f32(1))
    if 0 <= t <= 1:
        return f32(f32(1) - t)
    return f32(0)


def fork_interpolation(x, top_h, top_w, cubic, antialias_param):
    n, c, h, w = x.shape
    data = x.numpy().astype(f32).reshape(-1)
    fx, fy = f32(w) / f32(top_w), f32(h) / f32(top_h)
    antialias = (fx > 1 or fy > 1) and antialias_param
    kernel_width = 4 if cubic else 2
    coefficient = bicubic if cubic else triangle
    out = np.zeros(n * c * top_h * top_w, dtype=f32)
    plane = top_h * top_w
    for index in range(out.size):
        ch, x_out, y_out = index // plane, (index % plane) % top_w, (index % plane) // top_w
        x_in, y_in = position(x_out, fx, fy), position(y_out, fy, fx)
        xr, yr = cuda_round(x_in), cuda_round(y_in)
        ax = f32(1) / (fx if antialias else f32(1))
        ay = f32(1) / (fy if antialias else f32(1))
        rx = 2 if fx < 1 else math.ceil(f32(kernel_width) / ax)
        ry = 2 if fy < 1 else math.ceil(f32(kernel_width) / ay)
        total, weight_sum = f32(0), f32(0)
        for y in range(yr - ry, yr + ry + 1):
            for xx in range(xr - rx, xr + rx + 1):
                if y < 0 or xx < 0 or y >= h or xx >= w:
                    continue
                dx, dy = f32(x_in - f32(xx)), f32(y_in - f32(y))
                weight = f32(f32(f32(ax * coefficient(f32(ax * dx))) * ay) * coefficient(f32(ay * dy)))
                total = f32(total + weight * data[ch * h * w + y * w + xx])
                weight_sum = f32(weight_sum + weight)
        out[index] = 0 if weight_sum == 0 else total / weight_sum
    return torch.from_numpy(out.reshape(n, c, top_h, top_w))


def fork_nearest(x, top_h, top_w):
    n, c, h, w = x.shape
    data = x.numpy().reshape(-1)
    fx, fy = f32(w) / f32(top_w), f32(h) / f32(top_h)
    out = np.zeros(n * c * top_h * top_w, dtype=data.dtype)
    plane = top_h * top_w
    for index in range(out.size):
        ch, x_out, y_out = index // plane, (index % plane) % top_w, (index % plane) // top_w
        xr, yr = cuda_round(position(x_out, fx, fy)), cuda_round(position(y_out, fy, fx))
        out[index] = data[ch * h * w + yr * w + xr]
    return torch.from_numpy(out.reshape(n, c, top_h, top_w))


def resample_text(top_h, top_w, kind="LINEAR", extra=""):
    return layer_text("Resample", body=f"  resample_param {{ height: {top_h} width: {top_w} type: {kind}{extra} }}\n")


def image(shape, seed=3):
    return torch.rand(shape, generator=torch.Generator().manual_seed(seed)) * 255


SIZES = [  # (bottom H, W) -> (top H, W): odd sizes, down, up, mixed and unequal factors
    ((9, 13), (5, 7)),
    ((7, 11), (13, 23)),
    ((12, 8), (5, 17)),
    ((16, 16), (4, 4)),
    ((5, 9), (5, 9)),
    ((6, 10), (3, 10)),
]


@pytest.mark.parametrize("kind", ["LINEAR", "CUBIC"])
@pytest.mark.parametrize("antialias", [True, False])
@pytest.mark.parametrize("bottom, top", SIZES)
def test_interpolation_matches_the_fork(kind, antialias, bottom, top):
    x = image((2, 2) + bottom)
    layer, tops = make(resample_text(*top, kind, f" antialias: {str(antialias).lower()}"), x.shape)
    assert tops == [(2, 2) + top]
    (out,) = layer(x)
    expected = fork_interpolation(x, *top, kind == "CUBIC", antialias)
    torch.testing.assert_close(out, expected, rtol=2e-5, atol=2e-4)


@pytest.mark.parametrize("bottom, top", SIZES + [((9, 13), (20, 27)), ((8, 8), (4, 9))])
def test_nearest_matches_the_fork_exactly(bottom, top):
    x = image((2, 3) + bottom)
    layer, _ = make(resample_text(*top, "NEAREST"), x.shape)
    (out,) = layer(x)
    assert torch.equal(out, fork_nearest(x, *top))


def test_nearest_reads_the_next_row_as_the_kernel_does():
    # W kept, H halved: x_in = x + fy / 2 - 0.5 = x + 0.5 rounds to W at the last column (the next row's first).
    x = torch.arange(2 * 4 * 3, dtype=torch.float32).reshape(1, 2, 4, 3)
    layer, _ = make(resample_text(2, 3, "NEAREST"), x.shape)
    (out,) = layer(x)
    assert out[0].tolist() == [[[1, 2, 3], [7, 8, 9]], [[13, 14, 15], [19, 20, 21]]]
    assert torch.equal(out, fork_nearest(x, 2, 3))


def test_nearest_read_outside_the_blob_is_refused():
    # W doubled, H kept: x_in = x / 2 at the last column is W - 0.5, rounded to W; on the last row of the last
    # plane that is one element past the bottom blob.
    layer = build(resample_text(4, 6, "NEAREST"))
    with pytest.raises(LayerError, match="outside bottom 'data'"):
        layer.setup([(1, 1, 4, 3)])


def test_identity_size_is_the_identity():
    x = image((1, 2, 7, 9))
    for kind in ("NEAREST", "LINEAR", "CUBIC"):
        layer, _ = make(resample_text(7, 9, kind), x.shape)
        torch.testing.assert_close(layer(x)[0], x, rtol=0, atol=1e-4)


def test_constant_stays_constant_and_antialias():
    x = torch.full((1, 1, 11, 17), 42.0)
    for kind in ("LINEAR", "CUBIC"):
        layer, _ = make(resample_text(4, 5, kind), x.shape)
        torch.testing.assert_close(layer(x)[0], torch.full((1, 1, 4, 5), 42.0))
    x = image((1, 1, 16, 16))
    on, _ = make(resample_text(4, 4), x.shape)
    off, _ = make(resample_text(4, 4, extra=" antialias: false"), x.shape)
    assert not torch.allclose(on(x)[0], off(x)[0])  # downsampling: the filter widens
    up_on, _ = make(resample_text(20, 20), x.shape)
    up_off, _ = make(resample_text(20, 20, extra=" antialias: false"), x.shape)
    assert torch.equal(up_on(x)[0], up_off(x)[0])  # upsampling: antialias has no effect


def test_linear_factor_two_is_the_pair_mean_without_antialias():
    # fx = 2, no antialias: x_in = 2x + 0.5, taps 2x and 2x + 1 with weight 1/2 each.
    x = image((1, 1, 2, 8))
    layer, _ = make(resample_text(1, 4, extra=" antialias: false"), x.shape)
    (out,) = layer(x)
    pairs = x.reshape(1, 1, 2, 4, 2).mean(dim=(2, 4)).reshape(1, 1, 1, 4)  # y_in = fx / 2 - 0.5 = 0.5: both rows
    torch.testing.assert_close(out, pairs)


def test_size_from_bottom_1():
    layer, tops = make(layer_text("Resample", bottoms=("img", "like"), body="  resample_param { height: 9 }\n"),
                       (2, 3, 10, 12), (1, 7, 5, 3))
    assert tops == [(2, 3, 5, 3)]
    assert layer(image((2, 3, 10, 12)), torch.zeros(1, 7, 5, 3))[0].shape == (2, 3, 5, 3)
    assert layer.describe() == ["LINEAR antialias"]


def test_float64_and_no_grad_bottoms():
    x = image((1, 2, 9, 5)).double()
    layer, _ = make(resample_text(4, 3, "CUBIC"), x.shape)
    (out,) = layer(x)
    assert out.dtype == torch.float64 and not out.requires_grad
    torch.testing.assert_close(out.float(), fork_interpolation(x.float(), 4, 3, True, True), rtol=2e-5, atol=2e-4)


def test_backward_is_refused():
    x = image((1, 1, 6, 6)).requires_grad_(True)
    layer, _ = make(resample_text(3, 3), x.shape)
    (out,) = layer(x)
    assert out.requires_grad  # the gradient is refused when it arrives, as the fork's Backward_gpu
    with pytest.raises(LayerError, match="Resample cannot do backward") as info:
        out.sum().backward()
    assert str(info.value).startswith(LAYER_AT + ": layer 'l' (Resample)")
    with torch.no_grad():
        assert not layer(x)[0].requires_grad


def test_area_is_refused():
    text = resample_text(3, 3, "AREA")
    with pytest.raises(LayerError, match="only CUBIC, LINEAR and NEAREST") as info:
        make(text, (1, 1, 6, 6))
    assert str(info.value).startswith(where(text, "type: AREA"))


def test_top_size_required_and_4d():
    layer = build(layer_text("Resample"))
    with pytest.raises(LayerError, match="must be at least 1 x 1") as info:
        layer.setup([(1, 1, 4, 4)])
    assert str(info.value).startswith(LAYER_AT)
    text = resample_text(3, 0)
    with pytest.raises(LayerError, match="at least 1 x 1") as info:
        make(text, (1, 1, 4, 4))
    assert str(info.value).startswith(where(text, "width"))
    with pytest.raises(LayerError, match="must be 4-D"):
        make(resample_text(3, 3), (1, 4, 4))
    layer = build(layer_text("Resample", bottoms=("a", "b", "c")))
    with pytest.raises(LayerError, match="at most 2 bottom"):
        layer.setup([(1, 1, 4, 4)] * 3)


def test_factor_is_ignored_as_the_fork_ignores_it_with_one_warning(caplog):
    # The fork's caffe.proto declares resample_param.factor; neither resample_layer.cpp nor .cu reads it.
    x = image((1, 2, 9, 13))
    plain, _ = make(resample_text(5, 7), x.shape)
    with caplog.at_level(logging.WARNING, logger="msfnet_caffe"):
        text = resample_text(5, 7, extra=" factor: 0.5")
        with_factor, tops = make(text, x.shape)
    assert tops == [(1, 2, 5, 7)]
    assert torch.equal(with_factor(x)[0], plain(x)[0])
    assert [record.getMessage() for record in caplog.records] == [
        f"{where(text, 'factor')}: layer 'l' (Resample): resample_param.factor 0.5 is declared by the fork's "
        f"caffe.proto but read by none of its code: it is ignored, here as there (the size is width / height, or "
        f"the second bottom's)"]
