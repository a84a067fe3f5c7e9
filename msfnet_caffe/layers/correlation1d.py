"""DispNet's Caffe-fork ``Correlation1D`` layer on the ``msfnet_caffe.ops.correlation1d`` operator.

CorrelationParameter as the fork's caffe.proto declares it::

    optional uint32 pad = 2 [default = 0];
    optional uint32 kernel_size = 3;          // no default: the layer CHECKs has_kernel_size()
    optional uint32 max_displacement = 4;     // no default: the layer CHECKs has_max_displacement()
    optional uint32 stride_1 = 5 [default = 1];
    optional uint32 stride_2 = 6 [default = 1];
    optional int32 single_direction = 8 [default = 0];
    optional bool do_abs = 7 [default = false];
    optional CorrelationType correlation_type = 15 [default = MULTIPLY];  // MULTIPLY = 0, SUBTRACT = 1

``kernel_size`` and ``max_displacement`` have no default in the fork and its LayerSetUp refuses a layer that
leaves them out ("Filter kernel_size is not set", "Max displacement is required."); here the schema's zero value
stands for "unset" and the layer raises a located LayerError at setup, as the fork does.

``do_abs`` is read by the fork's ``correlation1d_layer.cpp`` but used by none of its kernels (``.cu``): a layer
with ``do_abs: true`` computes the plain correlation there. So it does here, with one warning when the layer is
set up (the operator's own ``do_abs`` argument, |out|, is not what the layer passes).

Only the 1-D correlation (type ``Correlation1D``) is implemented; FlowNet's 2-D ``Correlation`` is not registered.
"""
from __future__ import annotations

import logging
from collections.abc import Sequence

import torch

from msfnet_caffe.ops import (
    Correlation1dGeometry,
    Correlation1DParamError,
    Correlation1DParams,
    CorrelationType,
    correlation1d_with,
)
from msfnet_caffe.proto.caffe_layers import CORRELATION_PARAMETER

from .base import Layer, Shape, count, shape_str
from .registry import register_layer

__all__ = ["CORRELATION_PARAMETER", "Correlation1DLayer"]

log = logging.getLogger("msfnet_caffe.layers.correlation1d")


@register_layer
class Correlation1DLayer(Layer):
    """``Correlation1D``: two bottoms f1, f2 of the same shape (N, C, H, W), one top (the cost volume).

    Top shape, with kr = (kernel_size - 1) / 2, border = max_displacement + kr, R = max_displacement / stride_2
    (integer divisions)::

        (N, single_direction != 0 ? R + 1 : 2 R + 1,
         ceil((H - 2 kr) / stride_1),
         ceil((W + 2 pad - 2 border) / stride_1))

    The values and gradients are the operator's (:func:`msfnet_caffe.ops.correlation1d`; see its docstring and
    :class:`msfnet_caffe.ops.Correlation1dGeometry`). The operator's argument checks run at setup, on meta
    tensors of the bottom shapes, and come back as LayerErrors located at the offending parameter (or at the
    layer for shape errors).
    """

    type_name = "Correlation1D"
    param_field = "correlation_param"
    param_schema = CORRELATION_PARAMETER
    exact_bottoms = 2
    exact_tops = 1
    draw_colour = "#66cc66"

    def flops(self, bottom_shapes: Sequence[Shape], top_shapes: Sequence[Shape]) -> int:
        """``2 · top_count · C``, C the channels of the first bottom."""
        return 2 * count(top_shapes[0]) * bottom_shapes[0][1]

    def describe(self) -> list[str]:
        p = self.params
        return [f"max displacement {p.max_displacement}, kernel {p.kernel_size}, pad {p.pad}"]

    def layer_setup(self, bottom_shapes: list[Shape], generator: torch.Generator | None) -> None:
        p = self.params
        if not p.is_set("kernel_size"):
            raise self.error("correlation_param.kernel_size is not set (the fork requires it)")
        if not p.is_set("max_displacement"):
            raise self.error("correlation_param.max_displacement is not set (the fork requires it)")
        if p.do_abs:
            log.warning("%s: layer '%s' (Correlation1D): correlation_param.do_abs is true, which the fork reads but "
                        "none of its kernels applies: it has no effect, here as there", self.param_location("do_abs"),
                        self.spec.name)

    def _op_params(self) -> Correlation1DParams:
        """The operator's parameter record; a value it refuses is a LayerError at that field."""
        p = self.params
        try:
            return Correlation1DParams(
                kernel_size=int(p.kernel_size), max_displacement=int(p.max_displacement), pad=int(p.pad),
                stride_1=int(p.stride_1), stride_2=int(p.stride_2), single_direction=int(p.single_direction),
                correlation_type=CorrelationType(int(p.correlation_type)), do_abs=False)  # the fork's kernels
        except Correlation1DParamError as error:
            raise self.error(str(error), self.param_location(error.field)) from None

    def top_shapes(self, bottom_shapes: list[Shape]) -> list[Shape]:
        a, b = (tuple(s) for s in bottom_shapes)
        names = self.spec.bottoms
        self.require_4d_bottoms((a, b))
        if a != b:
            raise self.error(f"bottoms '{names[0]}' ({shape_str(a)}) and '{names[1]}' ({shape_str(b)}) must have "
                             f"the same shape")
        f1 = torch.empty(a, device="meta")
        f2 = torch.empty(b, device="meta")
        params = self._op_params()
        try:
            g = Correlation1dGeometry.of(f1, f2, params)
        except (ValueError, TypeError) as error:
            raise self.error(str(error)) from None
        return [tuple(g.output_shape)]

    def may_overwrite_top(self, index: int, autograd: bool) -> bool:
        # The operator's result is a new tensor (a custom operator's outputs never alias its inputs), and its
        # backward reads f1 and f2 only.
        return True

    def forward(self, f1: torch.Tensor, f2: torch.Tensor) -> tuple[torch.Tensor]:
        try:
            out = correlation1d_with(f1, f2, self._op_params())
        except (ValueError, TypeError, RuntimeError) as error:
            raise self.error(str(error)) from None
        return (out,)
