"""The FlowNet/DispNet Caffe fork's ``Resample`` layer (``resample_layer.cpp`` / ``resample_layer.cu``): resizes
every (N, C) plane of a blob to a new height and width by nearest-neighbour, linear (triangle filter, optionally
antialiased) or cubic interpolation.

It reads ``resample_param`` (ResampleParameter: ``antialias`` default true, ``width``, ``height``, ``type``
NEAREST / LINEAR (default) / CUBIC / AREA; ``factor``, which the fork's later caffe.proto declares but neither
``resample_layer.cpp`` nor ``resample_layer.cu`` reads, is accepted and ignored as there, with one warning when
the layer is set up), declared with the rest of caffe.proto in :mod:`msfnet_caffe.proto.caffe_layers`.

The fork computes this layer only on the GPU (its ``Forward_cpu`` stops with "CPU Forward not yet implemented"),
so the semantics here are those of the CUDA kernels, on any device. It has no backward: a gradient asked of it
is refused (see :class:`ResampleLayer`).
"""
from __future__ import annotations

import functools
import logging
import math

import numpy as np
import torch

from msfnet_caffe.proto.caffe_layers import RESAMPLE_PARAMETER, ResampleType

from .base import Layer, Shape, count, shape_str
from .registry import register_layer

log = logging.getLogger("msfnet_caffe.layers.resample")

__all__ = ["RESAMPLE_PARAMETER", "ResampleLayer", "ResampleType", "resample", "resample_positions",
           "resample_weights"]


_F32 = np.float32


def _cuda_round(values: np.ndarray) -> np.ndarray:
    """CUDA's ``round()``: to the nearest integer, halves away from zero."""
    v = values.astype(np.float64)
    return (np.sign(v) * np.floor(np.abs(v) + 0.5)).astype(np.int64)


def resample_positions(bottom: int, top: int, other_bottom: int, other_top: int) -> np.ndarray:
    """The fork's sampling positions along one axis, float32, one per top index.

    ``x_in = x_out * f + f_other / 2 - 0.5`` with ``f = bottom / top`` and ``f_other`` the *other* axis's factor
    (the kernel adds ``fy / 2`` to the x position and ``fx / 2`` to the y position; with equal factors this is
    the usual pixel-centre mapping). nvcc contracts ``x_out * f + f_other / 2`` into one fused multiply-add (its
    default ``--fmad=true``), so the product is not rounded on its own; ``- 0.5`` is a second rounding.
    """
    f = _F32(bottom) / _F32(top)
    half_other = (_F32(other_bottom) / _F32(other_top)) / _F32(2)
    fused = (np.arange(top, dtype=np.float64) * np.float64(f) + np.float64(half_other)).astype(_F32)
    return (fused - _F32(0.5)).astype(_F32)


def _triangle(t: np.ndarray) -> np.ndarray:
    return np.where((t >= -1) & (t < 0), t + _F32(1), np.where((t >= 0) & (t <= 1), _F32(1) - t, _F32(0))).astype(_F32)


def _bicubic(t: np.ndarray) -> np.ndarray:
    x = np.abs(t).astype(_F32)
    near = x * x * (_F32(1.5) * x - _F32(2.5)) + _F32(1)
    far = x * (x * (_F32(-0.5) * x + _F32(2.5)) - _F32(4)) + _F32(2)
    return np.where(x <= 1, near, np.where(x < 2, far, _F32(0))).astype(_F32)


@functools.lru_cache(maxsize=64)
def _weights_np(bottom: int, top: int, other_bottom: int, other_top: int, cubic: bool, antialias: bool) -> np.ndarray:
    f = _F32(bottom) / _F32(top)
    a = _F32(1) / (f if antialias else _F32(1))
    kernel_width = 4 if cubic else 2
    radius = 2 if f < 1 else math.ceil(_F32(kernel_width) / a)
    x_in = resample_positions(bottom, top, other_bottom, other_top)
    centre = _cuda_round(x_in)
    taps = np.arange(bottom, dtype=np.int64)
    d = (x_in[:, None] - taps[None, :].astype(_F32)).astype(_F32)
    coefficient = (_bicubic if cubic else _triangle)((a * d).astype(_F32))
    weights = (a * coefficient).astype(_F32)
    window = np.abs(taps[None, :] - centre[:, None]) <= radius
    return np.where(window, weights, _F32(0)).astype(_F32)


def resample_weights(bottom: int, top: int, other_bottom: int, other_top: int, cubic: bool, antialias: bool,
                     dtype: torch.dtype = torch.float64, device: torch.device | str | None = None) -> torch.Tensor:
    """The (top, bottom) matrix of the fork's per-axis interpolation weights (LINEAR or CUBIC).

    Along an axis with factor ``f = bottom / top``, top index t samples at ``x_in`` (:func:`resample_positions`);
    bottom tap x gets ``a * k(a * (x_in - x))`` where k is the triangle filter (LINEAR) or Keys' cubic with
    a = -0.5 (CUBIC), ``a = 1 / f`` when ``antialias`` (else 1), and only taps with
    ``|x - round(x_in)| <= r`` count, ``r = 2`` when ``f < 1`` else ``ceil(kernel_width / a)`` (kernel width 2
    for LINEAR, 4 for CUBIC). A pixel's weight is the product of its two axes' weights.
    """
    w = _weights_np(int(bottom), int(top), int(other_bottom), int(other_top), bool(cubic), bool(antialias))
    return torch.from_numpy(w).to(dtype=dtype, device=device)


def _nearest_flat_index(planes: int, h: int, w: int, top_h: int, top_w: int) -> np.ndarray:
    """The flat index into the bottom that the fork's NEAREST kernel reads for each top element:
    ``plane * H * W + round(y_in) * W + round(x_in)`` (no clamping: a rounded position outside the row reads the
    next row, as the kernel's pointer arithmetic does)."""
    xr = _cuda_round(resample_positions(w, top_w, h, top_h))
    yr = _cuda_round(resample_positions(h, top_h, w, top_w))
    within = yr[:, None] * w + xr[None, :]
    return np.arange(planes, dtype=np.int64)[:, None, None] * (h * w) + within[None]


def resample(x: torch.Tensor, top_h: int, top_w: int, kind: ResampleType, antialias: bool) -> torch.Tensor:
    """The fork's GPU forward for a (N, C, H, W) tensor (see :class:`ResampleLayer`); no autograd."""
    n, c, h, w = x.shape
    if kind == ResampleType.NEAREST:
        index = _nearest_flat_index(n * c, h, w, top_h, top_w)
        if index.size and (index.min() < 0 or index.max() >= x.numel()):
            raise IndexError("the fork's NEAREST kernel would read outside the bottom blob")
        flat = torch.from_numpy(index.reshape(-1)).to(x.device)
        return x.reshape(-1)[flat].reshape(n, c, top_h, top_w)
    fx, fy = _F32(w) / _F32(top_w), _F32(h) / _F32(top_h)
    antialias = bool(antialias) and (fx > 1 or fy > 1)  # the kernel's isDownsample && antialias
    cubic = kind == ResampleType.CUBIC
    work = torch.float64 if x.dtype != torch.float64 else x.dtype
    wy = resample_weights(h, top_h, w, top_w, cubic, antialias, work, x.device)
    wx = resample_weights(w, top_w, h, top_h, cubic, antialias, work, x.device)
    total = torch.matmul(torch.matmul(wy, x.to(work)), wx.transpose(0, 1))
    weight = wy.sum(1)[:, None] * wx.sum(1)[None, :]
    out = torch.where(weight != 0, total / torch.where(weight != 0, weight, torch.ones_like(weight)),
                      torch.zeros((), dtype=work, device=x.device))
    return out.to(x.dtype if x.is_floating_point() else torch.float32)


class _NoBackward(torch.autograd.Function):
    """Passes a precomputed top through and refuses a gradient, as the fork's Backward_gpu does."""

    @staticmethod
    def forward(ctx, bottom, top, layer):
        ctx.layer = layer
        return top

    @staticmethod
    def backward(ctx, grad):
        raise ctx.layer.error("Resample cannot do backward (the fork's Backward_gpu stops with \"ResampleLayer "
                              "cannot do backward.\"); detach its bottom or do not propagate a gradient to it")


@register_layer
class ResampleLayer(Layer):
    """``Resample``: one or two bottoms, one top; resizes every plane of bottom 0 (N, C, H, W).

    Top shape: ``(N, C, bottom1.shape[2], bottom1.shape[3])`` with two bottoms (bottom 1 only gives the size),
    else ``(N, C, resample_param.height, resample_param.width)``; the top size must be at least 1 x 1 (the
    fork's ``CHECK_GE(top_height, 1)``).

    With ``fx = W / W'`` and ``fy = H / H'`` (float32), top pixel (y', x') samples the bottom at
    ``x_in = x' * fx + fy / 2 - 0.5`` and ``y_in = y' * fy + fx / 2 - 0.5`` (the fork's kernel swaps the two
    half-factors; equal factors give the usual pixel centres):

    - ``NEAREST``: the bottom value at ``(round(y_in), round(x_in))``, CUDA's rounding (halves away from zero),
      unclamped: a column index of W reads the first pixel of the next row, as the kernel's index arithmetic
      does; sizes for which a read would leave the bottom blob are refused.
    - ``LINEAR`` / ``CUBIC``: ``sum(w * v) / sum(w)`` over the taps within ``round(x_in) ± rx`` and
      ``round(y_in) ± ry`` that lie inside the image, ``w`` the product of the per-axis weights of
      :func:`resample_weights` (triangle or Keys' cubic, a = -0.5); 0 where ``sum(w) = 0``. ``antialias``
      (default true) widens the filter by the factor along both axes, and only when downsampling along at
      least one axis (``fx > 1`` or ``fy > 1``).
    - ``AREA`` is refused, as the fork's LayerSetUp does ("only CUBIC, LINEAR and NEAREST").

    The fork's CPU forward is not implemented; this is its GPU forward, on any device. LINEAR and CUBIC are
    computed separably (two matrix products per plane, in float64), so they equal the fork's per-pixel sums up
    to float32 rounding. No backward: the top of a bottom that needs a gradient raises this layer's error when
    a gradient reaches it.
    """

    type_name = "Resample"
    draw_colour = "#ccccff"
    param_field = "resample_param"
    param_schema = RESAMPLE_PARAMETER
    min_bottoms = 1
    max_bottoms = 2
    exact_tops = 1

    def layer_setup(self, bottom_shapes: list[Shape], generator: torch.Generator | None) -> None:
        kind = self.params.type
        if kind not in (ResampleType.NEAREST, ResampleType.LINEAR, ResampleType.CUBIC):
            raise self.error(f"only CUBIC, LINEAR and NEAREST interpolation are supported (as in the fork), got "
                             f"{kind.name}", self.param_location("type"))
        if self.params.factor != 1.0:
            log.warning("%s: layer '%s' (Resample): resample_param.factor %g is declared by the fork's caffe.proto "
                        "but read by none of its code: it is ignored, here as there (the size is width / height, "
                        "or the second bottom's)", self.param_location("factor"), self.spec.name, self.params.factor)

    def top_shapes(self, bottom_shapes: list[Shape]) -> list[Shape]:
        names = self.spec.bottoms
        self.require_4d_bottoms(bottom_shapes)
        n, c, h, w = bottom_shapes[0]
        p = self.params
        if len(bottom_shapes) == 2:
            top_h, top_w = bottom_shapes[1][2], bottom_shapes[1][3]
            source, where = f"bottom '{names[1]}' ({shape_str(bottom_shapes[1])})", None
        else:
            top_h, top_w = int(p.height), int(p.width)
            source = "resample_param"
            where = self.param_location("height" if top_h < 1 else "width")
        if top_h < 1 or top_w < 1:
            raise self.error(f"the top size {top_h} x {top_w} from {source} must be at least 1 x 1 (set "
                             f"resample_param.height and width with one bottom)", where)
        if h < 1 or w < 1:
            raise self.error(f"bottom '{names[0]}' of shape {shape_str(bottom_shapes[0])} is empty")
        if p.type == ResampleType.NEAREST and n * c > 0:
            index = _nearest_flat_index(n * c, h, w, top_h, top_w)
            if index.min() < 0 or index.max() >= count(bottom_shapes[0]):
                raise self.error(f"NEAREST from {h} x {w} to {top_h} x {top_w}: the fork's kernel would read "
                                 f"outside bottom '{names[0]}' (its x and y positions swap the half-factors)")
        return [(n, c, top_h, top_w)]

    def forward(self, *bottoms: torch.Tensor) -> tuple[torch.Tensor]:
        x = bottoms[0]
        (shape,) = self.top_shapes([tuple(b.shape) for b in bottoms])
        p = self.params
        with torch.no_grad():
            top = resample(x.detach(), shape[2], shape[3], p.type, p.antialias)
        if x.requires_grad and torch.is_grad_enabled():
            top = _NoBackward.apply(x, top, self)
        return (top,)

    def describe(self) -> list[str]:
        p = self.params
        line = p.type.name + (" antialias" if p.antialias and p.type != ResampleType.NEAREST else "")
        if len(self.spec.bottoms) == 1:
            line += f", {p.height} x {p.width}"
        return [line]
