"""Caffe's Input layer (``input_layer.cpp``): blobs fed by the Net."""
from __future__ import annotations

import torch

from msfnet_caffe.proto.caffe_layers import INPUT_PARAMETER

from .base import Layer, Shape, shape_str
from .registry import register_layer
from .source_shapes import blob_shape, one_or_per_top

__all__ = ["INPUT_PARAMETER", "InputLayer"]


@register_layer
class InputLayer(Layer):
    """``Input``: no bottoms; top i has the shape ``shape[i]`` (``shape`` given once per top, or once for every
    top). A prototxt without any ``shape`` is refused (Caffe would leave the tops empty until the caller
    reshapes them).

    The Net feeds the tops (``feeds_tops``: the Net does not call forward). ``forward(*fed)`` is there for
    callers that run the layer anyway: it takes one tensor per top and returns them unchanged after checking
    that each has its top's shape; ``forward()`` with nothing to feed raises a LayerError saying so.
    """

    type_name = "Input"
    param_field = "input_param"
    param_schema = INPUT_PARAMETER
    exact_bottoms = 0
    min_tops = 1
    feeds_tops = True
    draw_colour = "#99ccff"

    def layer_setup(self, bottom_shapes: list[Shape], generator: torch.Generator | None) -> None:
        shapes = self.params.shape
        one_or_per_top(self, "shape", len(shapes), allow_none=True)
        if not shapes:
            raise self.error("Input layer without input_param { shape { ... } }: the shape of its tops is unknown")

    def top_shapes(self, bottom_shapes: list[Shape]) -> list[Shape]:
        shapes = self.params.shape
        return [blob_shape(self, shapes[0] if len(shapes) == 1 else shapes[i]) for i in range(len(self.spec.tops))]

    def forward(self, *fed: torch.Tensor) -> tuple[torch.Tensor, ...]:
        tops = self.spec.tops
        if not fed:
            raise self.error(f"the tops of an Input layer ({', '.join(tops)}) are fed by the Net: pass one tensor per "
                             f"top to forward()")
        if len(fed) != len(tops):
            raise self.error(f"was fed {len(fed)} tensors for its {len(tops)} tops ({', '.join(tops)})")
        for name, tensor, shape in zip(tops, fed, self.top_shapes([])):
            if tuple(tensor.shape) != shape:
                raise self.error(f"top '{name}' has the shape {shape_str(shape)}, but was fed a tensor of shape "
                                 f"{shape_str(tuple(tensor.shape))}")
        return tuple(fed)
