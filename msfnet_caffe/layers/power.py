"""Caffe's Power layer (``power_layer.cpp``), with Caffe's backward formulas and special cases, including where
they divide by zero (see :class:`PowerLayer`)."""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from msfnet_caffe.proto.caffe_layers import POWER_PARAMETER

from .base import Shape, count
from .neuron import NeuronLayer
from .registry import register_layer

__all__ = ["POWER_PARAMETER", "PowerLayer"]


class _PowerFunction(torch.autograd.Function):
    """Caffe's PowerLayer Forward_cpu / Backward_cpu, branch by branch (see :class:`PowerLayer`)."""

    @staticmethod
    def forward(ctx, x, power, scale, shift, diff_scale):
        ctx.constants = (power, scale, shift, diff_scale)
        if diff_scale == 0:
            value = 1.0 if power == 0 else float(np.power(np.float32(shift), np.float32(power)))
            y = torch.full_like(x, value)
            ctx.save_for_backward(x, y)
            return y
        y = x
        if scale != 1:
            y = y * scale
        if shift != 0:
            y = y + shift
        if power != 1:
            y = torch.pow(y, power)
        if y is x:
            y = x.clone()
        ctx.save_for_backward(x, y)
        return y

    @staticmethod
    def backward(ctx, top_diff):
        x, y = ctx.saved_tensors
        power, scale, shift, diff_scale = ctx.constants
        if diff_scale == 0 or power == 1:
            bottom_diff = torch.full_like(x, diff_scale)
        elif power == 2:
            # dy/dx = diff_scale * scale * x + diff_scale * shift
            bottom_diff = x * _f(diff_scale * scale, x)
            if shift != 0:
                bottom_diff = bottom_diff + _f(diff_scale * shift, x)
        elif shift == 0:
            # dy/dx = power * y / x
            bottom_diff = (y / x) * power
        else:
            # dy/dx = diff_scale * y / (shift + scale * x)
            base = x
            if scale != 1:
                base = base * scale
            base = base + shift
            bottom_diff = y / base
            if diff_scale != 1:
                bottom_diff = bottom_diff * diff_scale
        return top_diff * bottom_diff, None, None, None, None


def _f(value: float, like: torch.Tensor) -> float:
    """A product of two proto floats as Caffe computes it in Dtype (float32 unless the tensor is double)."""
    return float(value) if like.dtype == torch.float64 else float(np.float32(value))


@register_layer
class PowerLayer(NeuronLayer):
    """``Power``: ``y = (shift + scale * x) ^ power``; top shape = bottom shape.

    As Caffe: with ``diff_scale = power * scale`` (in Dtype), when ``diff_scale == 0`` the top is the constant
    ``power == 0 ? 1 : shift ^ power`` and the gradient is 0; otherwise the scale, the shift and the power are
    applied in that order, each skipped when it is the identity (1, 0, 1). The backward uses Caffe's formulas:

    - ``power == 1`` (or ``diff_scale == 0``): ``dy/dx = diff_scale``;
    - ``power == 2``: ``dy/dx = diff_scale * scale * x + diff_scale * shift``;
    - ``shift == 0``: ``dy/dx = power * y / x`` (NaN/inf at ``x = 0``, as in Caffe);
    - otherwise: ``dy/dx = diff_scale * y / (shift + scale * x)`` (NaN/inf where the base is 0, as in Caffe).
    """

    type_name = "Power"
    param_field = "power_param"
    param_schema = POWER_PARAMETER

    def workspace_bytes(self, bottom_shapes: Sequence[Shape], top_shapes: Sequence[Shape], itemsize: int) -> int:
        # Two or three of scale, shift and power are two or three operations: one intermediate is alive while
        # the next is made.
        p = self.params
        steps = (p.scale != 1) + (p.shift != 0) + (p.power != 1)
        return count(top_shapes[0]) * itemsize if steps >= 2 else 0

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor]:
        p = self.params
        diff_scale = float(np.float32(p.power) * np.float32(p.scale))
        return (_PowerFunction.apply(x, p.power, p.scale, p.shift, diff_scale),)
