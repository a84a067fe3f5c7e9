"""DispNet's Caffe-fork ``Downsample`` layer (``downsample_layer.cu``): resizes a ground-truth disparity map
with a tent filter, ignoring NaN (invalid) samples.

DownsampleParameter (the fork's caffe.proto)::

    optional uint32 top_height = 1 [default = 0];
    optional uint32 top_width = 2 [default = 0];

The fork has only a GPU forward and no backward (it resizes labels); here the forward runs on any device and
the top is detached from autograd.
"""
from __future__ import annotations

import functools

import numpy as np
import torch

from msfnet_caffe.proto.caffe_layers import DOWNSAMPLE_PARAMETER

from .base import Layer, Shape, shape_str
from .registry import register_layer

__all__ = ["DOWNSAMPLE_PARAMETER", "DownsampleLayer", "tent_weights"]

@functools.lru_cache(maxsize=64)
def _tent_weights_np(bottom: int, top: int) -> np.ndarray:
    f32 = np.float32
    scale = f32(bottom - 1) / f32(top - 1)
    radius = int(np.ceil(scale))
    centers = (np.arange(top, dtype=f32) / f32(top - 1)) * f32(bottom - 1)  # the kernel's float math
    # CUDA's round(): half away from zero (centers are >= 0).
    rounded = np.floor(centers.astype(np.float64) + 0.5).astype(np.int64)
    taps = np.arange(bottom, dtype=np.int64)
    distance = np.abs(taps[None, :].astype(f32) - centers[:, None]).astype(f32)
    weights = np.maximum(f32(0), f32(1) - distance / scale).astype(f32)
    window = np.abs(taps[None, :] - rounded[:, None]) <= radius
    return np.where(window, weights, f32(0)).astype(f32)


def tent_weights(bottom: int, top: int, dtype: torch.dtype = torch.float32,
                 device: torch.device | str | None = None) -> torch.Tensor:
    """The (top, bottom) matrix of the fork's tent weights along one axis (both sizes at least 2).

    Top index t is centred at ``p = t / (top - 1) * (bottom - 1)`` in the bottom (corners aligned); bottom
    sample b gets ``max(0, 1 - |b - p| / scale)`` with ``scale = (bottom - 1) / (top - 1)``, within
    ``|b - round(p)| <= ceil(scale)`` (computed in float32, as the CUDA kernel does).
    """
    return torch.from_numpy(_tent_weights_np(int(bottom), int(top))).to(dtype=dtype, device=device)


@register_layer
class DownsampleLayer(Layer):
    """``Downsample``: one or two bottoms, one top; resizes bottom 0 (N, C, H, W) to (N, C, H', W').

    Top shape: ``(N, C, bottom1.shape[2], bottom1.shape[3])`` with two bottoms (bottom 1 only gives the size),
    else ``(N, C, top_height, top_width)``. H, W, H' and W' must be at least 2 (the fork divides by them minus 1).

    Each top pixel is a tent-weighted mean of bottom 0 around its corner-aligned centre (see
    :func:`tent_weights`; the weight of a sample is the product of its weights along H and W, so the support
    scales with the factor). NaN samples are left out of the mean; with ``w_nan`` the weight of the NaN samples
    and ``w`` that of the others, the top is NaN when more than half of the weight is NaN (``w_nan > w``) or
    when ``w = 0``, and ``sum(weight * sample) / w`` otherwise (the rule the project's issue specifies; the
    fork's code may differ by a margin, see docs/architecture.md). The values are not rescaled (a disparity
    keeps the bottom's units).

    Computed separably (two matrix products per map). No backward: the top is detached from autograd.
    """

    type_name = "Downsample"
    draw_colour = "#ccccff"
    param_field = "downsample_param"
    param_schema = DOWNSAMPLE_PARAMETER
    min_bottoms = 1
    max_bottoms = 2
    exact_tops = 1

    def top_shapes(self, bottom_shapes: list[Shape]) -> list[Shape]:
        names = self.spec.bottoms
        self.require_4d_bottoms(bottom_shapes)
        n, c, h, w = bottom_shapes[0]
        if len(bottom_shapes) == 2:
            top_h, top_w = bottom_shapes[1][2], bottom_shapes[1][3]
            where = None
            source = f"bottom '{names[1]}' ({shape_str(bottom_shapes[1])})"
        else:
            p = self.params
            top_h, top_w = int(p.top_height), int(p.top_width)
            for name, value in (("top_height", top_h), ("top_width", top_w)):
                if value < 2:
                    location = p.location_of(name) if p.is_set(name) else None
                    raise self.error(f"downsample_param.{name} must be set to at least 2 with one bottom, got "
                                     f"{value}", location)
            where, source = None, "downsample_param"
        if top_h < 2 or top_w < 2:
            raise self.error(f"the top size {top_h} x {top_w} from {source} must be at least 2 x 2", where)
        if h < 2 or w < 2:
            raise self.error(f"bottom '{names[0]}' of shape {shape_str(bottom_shapes[0])} must be at least 2 x 2")
        return [(n, c, top_h, top_w)]

    def forward(self, *bottoms: torch.Tensor) -> tuple[torch.Tensor]:
        x = bottoms[0]
        (shape,) = self.top_shapes([tuple(b.shape) for b in bottoms])
        with torch.no_grad():
            x = x.detach()
            dtype = x.dtype if x.is_floating_point() else torch.float32
            wh = tent_weights(x.shape[2], shape[2], dtype, x.device)
            ww = tent_weights(x.shape[3], shape[3], dtype, x.device)
            valid = ~torch.isnan(x)
            maps = torch.stack([torch.where(valid, x, torch.zeros((), dtype=dtype, device=x.device)).to(dtype),
                                valid.to(dtype), (~valid).to(dtype)])
            value, weight, nan_weight = torch.matmul(torch.matmul(wh, maps), ww.transpose(0, 1)).unbind(0)
            nan = torch.full((), float("nan"), dtype=dtype, device=x.device)
            # NaN when more than half of the window's weight is on NaN samples (or none is valid).
            out = torch.where((nan_weight > weight) | (weight == 0), nan, value / weight)
        return (out,)
