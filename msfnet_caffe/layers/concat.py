"""Caffe's Concat layer (``concat_layer.cpp``): a copy (``torch.cat``), except that a single bottom is passed
through as a view, as Caffe shares it."""
from __future__ import annotations

import torch

from msfnet_caffe.proto.caffe_layers import CONCAT_PARAMETER

from .base import Layer, Shape, shape_str
from .concat_axis import check_not_both, legacy_or_axis
from .registry import register_layer

__all__ = ["CONCAT_PARAMETER", "ConcatLayer"]


@register_layer
class ConcatLayer(Layer):
    """``Concat``: joins its bottoms (one or more) along ``axis`` (default 1; negative counts from the end) or
    the legacy ``concat_dim`` (which, when set, is the axis; setting both is an error).

    Top shape: bottom 0's shape with ``shape[axis] = sum of the bottoms' shape[axis]``. Every bottom must have
    the same number of axes and the same extent on every other axis.
    """

    type_name = "Concat"
    param_field = "concat_param"
    param_schema = CONCAT_PARAMETER
    min_bottoms = 1
    exact_tops = 1
    draw_colour = "#cccccc"

    def layer_setup(self, bottom_shapes: list[Shape], generator: torch.Generator | None) -> None:
        check_not_both(self, "concat_dim")

    def _axis(self, bottom_shapes: list[Shape]) -> int:
        return legacy_or_axis(self, tuple(bottom_shapes[0]), "concat_dim")

    def top_shapes(self, bottom_shapes: list[Shape]) -> list[Shape]:
        axis = self._axis(bottom_shapes)
        first = tuple(bottom_shapes[0])
        top = list(first)
        for i, shape in enumerate(bottom_shapes[1:], start=1):
            name = self.spec.bottoms[i]
            if len(shape) != len(first):
                raise self.error(f"all inputs must have the same number of axes: bottom '{name}' has shape "
                                 f"{shape_str(shape)}, bottom '{self.spec.bottoms[0]}' {shape_str(first)}")
            for j in range(len(first)):
                if j != axis and shape[j] != first[j]:
                    raise self.error(f"all inputs must have the same shape, except at concat axis {axis}: bottom "
                                     f"'{name}' has shape {shape_str(shape)}, bottom '{self.spec.bottoms[0]}' "
                                     f"{shape_str(first)}")
            top[axis] += shape[axis]
        return [tuple(top)]

    def may_overwrite_top(self, index: int, autograd: bool) -> bool:
        # torch.cat's result is a new tensor its backward does not read; a single bottom's top is its view.
        return len(self.spec.bottoms) > 1

    def forward(self, *bottoms: torch.Tensor) -> tuple[torch.Tensor]:
        if len(bottoms) == 1:
            return (bottoms[0].view_as(bottoms[0]),)
        axis = self._axis([tuple(b.shape) for b in bottoms])
        return (torch.cat(bottoms, dim=axis),)
