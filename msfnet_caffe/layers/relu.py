"""Caffe's ReLU layer (``relu_layer.cpp``)."""
from __future__ import annotations

import torch
import torch.nn.functional as F

from msfnet_caffe.proto.caffe_layers import RELU_PARAMETER

from .neuron import NeuronLayer
from .registry import register_layer

__all__ = ["RELU_PARAMETER", "ReLULayer"]


@register_layer
class ReLULayer(NeuronLayer):
    """``ReLU``: ``y = max(x, 0) + negative_slope * min(x, 0)``; top shape = bottom shape; may run in place.

    Gradient, Caffe's ``top_diff * ((x > 0) + negative_slope * (x <= 0))``: ``negative_slope * top_diff`` at
    exactly ``x = 0`` (0 for the plain ReLU).

    Computed by ``torch.nn.functional.leaky_relu`` with Caffe's slope, whose forward is ``x > 0 ? x : x * slope``
    and whose backward (``leaky_relu_backward``) is ``x > 0 ? grad : grad * slope``: one pass each way, and
    Caffe's gradient exactly for slope 0, signed zeros and NaN included (at NaN Caffe gives ``grad * 0``, and
    so does this). Where it differs from Caffe's formulas: a negative x with slope 0 gives -0.0 (Caffe's
    ``0 + 0 * x`` is +0.0; equal under ``==``), and with a non-zero slope the gradient at NaN is
    ``grad * slope`` (Caffe's 0). Not ``torch.relu``: its backward (``threshold_backward`` of the result) passes
    the gradient at NaN and its forward maps -inf to 0, where Caffe's ``0 * -inf`` gives NaN.

    In place (the Net's choice, see :meth:`~msfnet_caffe.layers.base.Layer.can_compute_in_place`): always
    without autograd; with autograd only for a slope >= 0, since the in-place backward reads the top, whose sign
    tells ``x > 0`` only then.
    """

    type_name = "ReLU"
    param_field = "relu_param"
    param_schema = RELU_PARAMETER

    def can_compute_in_place(self, autograd: bool) -> bool:
        return not autograd or self.params.negative_slope >= 0

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor]:
        return (F.leaky_relu(x, self.params.negative_slope, inplace=self.overwrite_bottom),)
