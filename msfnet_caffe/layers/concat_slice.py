"""Caffe's Concat, Slice and Split layers.

Slice and Split return views of their bottom (Caffe shares the data; the gradient of a bottom is the sum over
its tops, which autograd accumulates). Concat copies (``torch.cat``), except that a single bottom is passed
through as a view, as Caffe shares it.
"""
from __future__ import annotations

import torch

from msfnet_caffe.proto import Kind, MessageSchema, field

from .base import Layer, Shape, shape_str
from .registry import register_layer
from .shape_layers import canonical_axis

__all__ = ["CONCAT_PARAMETER", "SLICE_PARAMETER", "ConcatLayer", "SliceLayer", "SplitLayer"]

CONCAT_PARAMETER = MessageSchema(
    "ConcatParameter",
    field("axis", Kind.INT32, 1),
    field("concat_dim", Kind.UINT32, 1),
)
SLICE_PARAMETER = MessageSchema(
    "SliceParameter",
    field("axis", Kind.INT32, 1),
    field("slice_point", Kind.UINT32, repeated=True),
    field("slice_dim", Kind.UINT32, 1),
)

_MAX_BLOB_AXES = 32  # Caffe's kMaxBlobAxes


def _legacy_or_axis(layer: Layer, shape: Shape, legacy: str) -> int:
    """The axis from ``axis`` or from the legacy uint32 field (``concat_dim`` / ``slice_dim``), as Caffe's
    Reshape reads them: both set is an error; the legacy one may not be negative and must exist."""
    p = layer.params
    if p.is_set(legacy):
        value = p[legacy]
        if value >= 2**31:
            raise layer.error(f"{legacy} {value} is negative as an int32; {legacy} must satisfy 0 <= {legacy} < "
                              f"{_MAX_BLOB_AXES}", p.location_of(legacy))
        if value >= len(shape):
            raise layer.error(f"{legacy} {value} out of range for the {len(shape)}-D bottom of shape "
                              f"{shape_str(shape)}", p.location_of(legacy))
        return value
    return canonical_axis(layer, p.axis, shape, p.location_of("axis"))


def _check_not_both(layer: Layer, legacy: str) -> None:
    p = layer.params
    if p.is_set("axis") and p.is_set(legacy):
        raise layer.error(f"either axis or {legacy} should be specified; not both", p.location_of(legacy))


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

    def __init__(self, spec):
        super().__init__(spec)
        _check_not_both(self, "concat_dim")

    def _axis(self, bottom_shapes: list[Shape]) -> int:
        return _legacy_or_axis(self, tuple(bottom_shapes[0]), "concat_dim")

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

    def forward(self, *bottoms: torch.Tensor) -> tuple[torch.Tensor]:
        if len(bottoms) == 1:
            return (bottoms[0].view_as(bottoms[0]),)
        axis = self._axis([tuple(b.shape) for b in bottoms])
        return (torch.cat(bottoms, dim=axis),)


@register_layer
class SliceLayer(Layer):
    """``Slice``: cuts its bottom along ``axis`` (default 1; or the legacy ``slice_dim``) into its tops.

    With ``slice_point`` p_1 < p_2 < ... (exactly one fewer than the tops, each > the previous, starting
    after 0), top i gets the extent ``p_{i+1} - p_i`` (p_0 = 0, the last one ``shape[axis] - p_last``; a last
    point equal to ``shape[axis]`` leaves an empty last top, as in Caffe). Without slice points, the extent is
    ``shape[axis] / len(tops)``, which must divide exactly. Every other axis keeps the bottom's extent.
    """

    type_name = "Slice"
    param_field = "slice_param"
    param_schema = SLICE_PARAMETER
    exact_bottoms = 1
    min_tops = 1

    def __init__(self, spec):
        super().__init__(spec)
        _check_not_both(self, "slice_dim")

    def _axis_and_sizes(self, shape: Shape) -> tuple[int, list[int]]:
        p = self.params
        axis = _legacy_or_axis(self, shape, "slice_dim")
        extent = shape[axis]
        num_tops = len(self.spec.tops)
        points = list(p.slice_point)
        where = p.location_of("slice_point")
        if points:
            if len(points) != num_tops - 1:
                raise self.error(f"{len(points)} slice_point{'s' if len(points) != 1 else ''} for {num_tops} tops; "
                                 f"give one fewer slice point than tops", where)
            if num_tops > extent:
                raise self.error(f"{num_tops} tops but the slice axis {axis} of the bottom of shape "
                                 f"{shape_str(shape)} has only {extent} elements", where)
            sizes, previous = [], 0
            for point in points:
                if point <= previous:
                    raise self.error(f"slice_point {point} must be greater than the previous one ({previous}); "
                                     f"slice points {points} must be strictly increasing and positive", where)
                sizes.append(point - previous)
                previous = point
            if previous > extent:
                raise self.error(f"slice_point {previous} is out of range for slice axis {axis} of extent "
                                 f"{extent} (bottom shape {shape_str(shape)})", where)
            sizes.append(extent - previous)
        else:
            if extent % num_tops != 0:
                raise self.error(f"number of top blobs ({num_tops}) should evenly divide the input slice axis "
                                 f"{axis} ({extent}, bottom shape {shape_str(shape)})")
            sizes = [extent // num_tops] * num_tops
        return axis, sizes

    def top_shapes(self, bottom_shapes: list[Shape]) -> list[Shape]:
        shape = tuple(bottom_shapes[0])
        axis, sizes = self._axis_and_sizes(shape)
        return [shape[:axis] + (size,) + shape[axis + 1:] for size in sizes]

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        axis, sizes = self._axis_and_sizes(tuple(x.shape))
        if len(sizes) == 1:
            return (x.view_as(x),)
        return tuple(torch.split(x, sizes, dim=axis))


@register_layer
class SplitLayer(Layer):
    """``Split``: every top (one or more) is the bottom (a view of it: no copy, as Caffe shares the data); the
    bottom's gradient is the sum of the tops' gradients. Top shapes: the bottom's, once per top."""

    type_name = "Split"
    exact_bottoms = 1
    min_tops = 1

    def layer_setup(self, bottom_shapes: list[Shape], generator: torch.Generator | None) -> None:
        if self.spec.bottoms[0] in self.spec.tops:
            raise self.error(f"Split does not allow in-place computation (top '{self.spec.bottoms[0]}' is its "
                             f"bottom)")

    def top_shapes(self, bottom_shapes: list[Shape]) -> list[Shape]:
        return [tuple(bottom_shapes[0])] * len(self.spec.tops)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return tuple(x.view_as(x) for _ in self.spec.tops)
