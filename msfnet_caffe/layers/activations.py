"""Caffe's element-wise activation ("neuron") layers: ReLU, Sigmoid, TanH, AbsVal and Power.

Every layer here takes exactly one bottom and produces exactly one top of the same shape (Caffe's
``NeuronLayer``: ``top.shape == bottom.shape``); ReLU, Sigmoid, TanH and Power may run in place (top named as
the bottom), AbsVal may not (Caffe: ``CHECK_NE(top[0], bottom[0])``). The gradients are Caffe's, including at
the non-differentiable points:

- ReLU at exactly 0: ``negative_slope * top_diff`` (Caffe: ``(x > 0) + slope * (x <= 0)``);
- AbsVal at exactly 0: 0 (``caffe_cpu_sign(0) == 0``);
- Power: Caffe's backward formulas and special cases, including where they divide by zero (see
  :class:`PowerLayer`).

The ``engine`` fields (DEFAULT / CAFFE / CUDNN) are read and accepted but change nothing: there is one
implementation, Caffe's own CPU one.
"""
from __future__ import annotations

import enum

import numpy as np
import torch

from msfnet_caffe.proto import Kind, MessageSchema, field

from .base import Layer, Shape
from .registry import register_layer

__all__ = [
    "POWER_PARAMETER",
    "RELU_PARAMETER",
    "SIGMOID_PARAMETER",
    "TANH_PARAMETER",
    "AbsValLayer",
    "Engine",
    "PowerLayer",
    "ReLULayer",
    "SigmoidLayer",
    "TanHLayer",
]


class Engine(enum.IntEnum):
    """The ``Engine`` enum that caffe.proto declares in ReLUParameter, SigmoidParameter, TanHParameter, ...

    Accepted for compatibility; every engine computes the same (Caffe's CPU code)."""

    DEFAULT = 0
    CAFFE = 1
    CUDNN = 2


RELU_PARAMETER = MessageSchema(
    "ReLUParameter",
    field("negative_slope", Kind.FLOAT, 0.0),
    field("engine", Kind.ENUM, Engine.DEFAULT, enum=Engine),
)
SIGMOID_PARAMETER = MessageSchema("SigmoidParameter", field("engine", Kind.ENUM, Engine.DEFAULT, enum=Engine))
TANH_PARAMETER = MessageSchema("TanHParameter", field("engine", Kind.ENUM, Engine.DEFAULT, enum=Engine))
POWER_PARAMETER = MessageSchema(
    "PowerParameter",
    field("power", Kind.FLOAT, 1.0),
    field("scale", Kind.FLOAT, 1.0),
    field("shift", Kind.FLOAT, 0.0),
)
class _NeuronLayer(Layer):
    """Caffe's NeuronLayer: one bottom, one top of the bottom's shape."""

    exact_bottoms = 1
    exact_tops = 1
    allows_in_place = True

    def layer_setup(self, bottom_shapes: list[Shape], generator: torch.Generator | None) -> None:
        if not self.allows_in_place and self.spec.tops[0] == self.spec.bottoms[0]:
            raise self.error(f"{self.type_name} does not allow in-place computation (top '{self.spec.tops[0]}' "
                             f"is its bottom)")

    def top_shapes(self, bottom_shapes: list[Shape]) -> list[Shape]:
        return [tuple(bottom_shapes[0])]


@register_layer
class ReLULayer(_NeuronLayer):
    """``ReLU``: ``y = max(x, 0) + negative_slope * min(x, 0)``; top shape = bottom shape.

    Gradient: ``top_diff * (x > 0 ? 1 : negative_slope)``, so at exactly ``x = 0`` it is
    ``negative_slope * top_diff`` (0 for the plain ReLU), as in Caffe. (torch 2.x's relu / leaky_relu happen to
    agree at 0; the explicit ``torch.where`` keeps the rule independent of torch's choice.)
    """

    type_name = "ReLU"
    param_field = "relu_param"
    param_schema = RELU_PARAMETER

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor]:
        slope = self.params.negative_slope
        # where(x > 0, x, slope * x): the derivative is 1 where x > 0 and slope where x <= 0, exactly Caffe's.
        return (torch.where(x > 0, x, x * slope),)


@register_layer
class SigmoidLayer(_NeuronLayer):
    """``Sigmoid``: ``y = 1 / (1 + exp(-x))``; top shape = bottom shape.

    Computed as BVLC Caffe does, ``0.5 * tanh(0.5 * x) + 0.5`` in double precision, then rounded to the
    bottom's dtype. Gradient ``top_diff * y * (1 - y)``.
    """

    type_name = "Sigmoid"
    param_field = "sigmoid_param"
    param_schema = SIGMOID_PARAMETER

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor]:
        wide = x.to(torch.float64) if x.dtype != torch.float64 else x
        return ((0.5 * torch.tanh(0.5 * wide) + 0.5).to(x.dtype),)


@register_layer
class TanHLayer(_NeuronLayer):
    """``TanH``: ``y = tanh(x)``; top shape = bottom shape. Gradient ``top_diff * (1 - y^2)``."""

    type_name = "TanH"
    param_field = "tanh_param"
    param_schema = TANH_PARAMETER

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor]:
        return (torch.tanh(x),)


@register_layer
class AbsValLayer(_NeuronLayer):
    """``AbsVal``: ``y = |x|``; top shape = bottom shape; not in place.

    Gradient ``sign(x) * top_diff`` with ``sign(0) = 0`` (Caffe's caffe_cpu_sign)."""

    type_name = "AbsVal"
    allows_in_place = False

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor]:
        # torch's abs backward is sgn(x) * grad, 0 at x = 0 like caffe_cpu_sign.
        return (torch.abs(x),)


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
class PowerLayer(_NeuronLayer):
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

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor]:
        p = self.params
        diff_scale = float(np.float32(p.power) * np.float32(p.scale))
        return (_PowerFunction.apply(x, p.power, p.scale, p.shift, diff_scale),)
