"""Caffe's Crop layer (BVLC ``crop_layer.cpp``): crops bottom 0 to the shape of bottom 1 from ``axis`` on."""
from __future__ import annotations

import torch

from msfnet_caffe.proto.caffe_layers import CROP_PARAMETER

from .base import Layer, Shape, shape_str
from .registry import register_layer

__all__ = ["CROP_PARAMETER", "CropLayer"]


@register_layer
class CropLayer(Layer):
    """Caffe's Crop: ``top = bottom0[..., o_a : o_a + S_a, ...]`` for every axis ``a >= axis``.

    Shape (``axis`` default 2; ``S`` the shape of bottom 1, the reference, which only supplies its size)::

        bottom 0: (D_0, ..., D_{n-1})
        bottom 1: (S_0, ..., S_{n-1})
        top:      (D_0, ..., D_{axis-1}, S_axis, ..., S_{n-1})
        offsets:  none -> 0 on every cropped axis; one -> the same on every cropped axis;
                  several -> one per cropped axis (exactly n - axis of them)

    Each cropped axis needs ``D_a - offset_a >= S_a``. ``axis`` may be negative (counted from the end).
    Gradient: bottom 0 gets the top's diff in the cropped region and 0 elsewhere; bottom 1 gets none (Caffe
    leaves its diff 0). Bottom 1 may have more axes than bottom 0 (Caffe reads only its first n).
    """

    type_name = "Crop"
    param_field = "crop_param"
    param_schema = CROP_PARAMETER
    exact_bottoms = 2
    exact_tops = 1


    def layer_setup(self, bottom_shapes: list[Shape], generator: torch.Generator | None) -> None:
        p = self.params
        num_axes = len(bottom_shapes[0])
        if not -num_axes <= p.axis < num_axes:
            raise self.error(f"crop axis {p.axis} out of range for the {num_axes}-D bottom 0 "
                             f"{shape_str(bottom_shapes[0])}", self.param_location("axis"))
        self.axis = p.axis % num_axes
        self.num_axes = num_axes
        if len(p.offset) > 1 and self.axis + len(p.offset) != num_axes:
            raise self.error(f"number of offset values specified ({len(p.offset)}) must be equal to the number "
                             f"of dimensions following axis {self.axis} ({num_axes - self.axis})",
                             self.param_location("offset"))

    def offsets(self, num_axes: int) -> tuple[int, ...]:
        """The crop offset of every axis (0 before ``axis``)."""
        given = self.params.offset
        return tuple(0 if i < self.axis else given[0] if len(given) == 1 else given[i - self.axis] if given else 0
                     for i in range(num_axes))

    def top_shapes(self, bottom_shapes: list[Shape]) -> list[Shape]:
        data, reference = bottom_shapes
        if len(data) != self.num_axes:
            raise self.error(f"bottom 0's number of axes may not change (set up for {self.num_axes}, got "
                             f"{shape_str(data)})")
        if len(reference) < len(data):
            raise self.error(f"the reference bottom 1 {shape_str(reference)} has fewer axes than bottom 0 "
                             f"{shape_str(data)}")
        offsets = self.offsets(len(data))
        top = list(data)
        for i in range(self.axis, len(data)):
            if data[i] - offsets[i] < reference[i]:
                raise self.error(f"the crop for dimension {i} is out-of-bounds with size {reference[i]} and offset "
                                 f"{offsets[i]} (bottom 0 is {shape_str(data)})", self.param_location("offset"))
            top[i] = reference[i]
        return [tuple(top)]

    def forward(self, *bottoms: torch.Tensor) -> tuple[torch.Tensor, ...]:
        data, reference = bottoms
        self.top_shapes([tuple(data.shape), tuple(reference.shape)])  # the bounds checks, for these shapes
        offsets = self.offsets(data.dim())
        index = tuple(slice(offsets[i], offsets[i] + (reference.shape[i] if i >= self.axis else data.shape[i]))
                      for i in range(data.dim()))
        return (data[index],)
