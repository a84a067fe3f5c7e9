"""Caffe's layers that only reshape or pass data: Flatten, Reshape, Silence and Dropout; and
:func:`canonical_axis`, Caffe's ``Blob::CanonicalAxisIndex``, which the other layer modules share.

Flatten and Reshape return views of their bottom (Caffe's ``ShareData`` / ``ShareDiff``: no copy); neither
runs in place (Caffe: ``CHECK_NE(top[0], bottom[0])``).
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from msfnet_caffe.proto import Kind, Location, MessageSchema, field

from .base import Layer, Shape, shape_str
from .common import BLOB_SHAPE, Phase
from .registry import register_layer

__all__ = [
    "DROPOUT_PARAMETER",
    "FLATTEN_PARAMETER",
    "RESHAPE_PARAMETER",
    "DropoutLayer",
    "FlattenLayer",
    "ReshapeLayer",
    "SilenceLayer",
    "canonical_axis",
]

FLATTEN_PARAMETER = MessageSchema(
    "FlattenParameter",
    field("axis", Kind.INT32, 1),
    field("end_axis", Kind.INT32, -1),
)
RESHAPE_PARAMETER = MessageSchema(
    "ReshapeParameter",
    field("shape", Kind.MESSAGE, message=BLOB_SHAPE),
    field("axis", Kind.INT32, 0),
    field("num_axes", Kind.INT32, -1),
)
DROPOUT_PARAMETER = MessageSchema(
    "DropoutParameter",
    field("dropout_ratio", Kind.FLOAT, 0.5),
    field("scale_train", Kind.BOOL, True),
)


def canonical_axis(layer: Layer, axis: int, shape: Sequence[int], location: Location | None = None,
                   what: str = "axis") -> int:
    """Caffe's ``Blob::CanonicalAxisIndex``: ``axis`` in ``[-num_axes, num_axes)``, negative counting from the
    end; a LayerError (at ``location``) otherwise."""
    num_axes = len(shape)
    if not -num_axes <= axis < num_axes:
        raise layer.error(f"{what} {axis} out of range for {num_axes}-D blob with shape {shape_str(shape)} "
                          f"(must be in [{-num_axes}, {num_axes}))", location)
    return axis + num_axes if axis < 0 else axis


def _count(shape: Sequence[int]) -> int:
    count = 1
    for dim in shape:
        count *= int(dim)
    return count


def _no_in_place(layer: Layer) -> None:
    if layer.spec.tops[0] == layer.spec.bottoms[0]:
        raise layer.error(f"{layer.type_name} does not allow in-place computation (top '{layer.spec.tops[0]}' "
                          f"is its bottom)")


@register_layer
class FlattenLayer(Layer):
    """``Flatten``: axes ``axis .. end_axis`` (both canonicalised, inclusive) become one axis.

    Top shape: ``bottom.shape[:axis] + (prod(bottom.shape[axis:end_axis + 1]),) + bottom.shape[end_axis + 1:]``;
    with the defaults (axis 1, end_axis -1), ``(N, C*H*W)``. ``end_axis`` before ``axis`` is an error. The top is
    a view of the bottom; not in place.
    """

    type_name = "Flatten"
    param_field = "flatten_param"
    param_schema = FLATTEN_PARAMETER
    exact_bottoms = 1
    exact_tops = 1

    def layer_setup(self, bottom_shapes: list[Shape], generator: torch.Generator | None) -> None:
        _no_in_place(self)

    def top_shapes(self, bottom_shapes: list[Shape]) -> list[Shape]:
        shape = bottom_shapes[0]
        p = self.params
        start = canonical_axis(self, p.axis, shape, p.location_of("axis"))
        end = canonical_axis(self, p.end_axis, shape, p.location_of("end_axis"), "end_axis")
        if end < start:
            raise self.error(f"end_axis {p.end_axis} (axis {end}) comes before axis {p.axis} (axis {start}) for the "
                             f"bottom of shape {shape_str(shape)}", p.location_of("end_axis"))
        return [tuple(shape[:start]) + (_count(shape[start:end + 1]),) + tuple(shape[end + 1:])]

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor]:
        return (x.reshape(self.top_shapes([tuple(x.shape)])[0]),)


@register_layer
class ReshapeLayer(Layer):
    """``Reshape``: replaces the axes ``axis .. axis + num_axes`` of the bottom by ``shape``'s dims.

    With ``start = axis`` (a negative axis counts from the end, ``-1`` being *after* the last axis, so
    ``start = ndim + axis + 1``) and ``end = start + num_axes`` (``num_axes = -1``: ``end = ndim``), the top
    shape is ``bottom.shape[:start] + shape.dim + bottom.shape[end:]``, where, as in Caffe:

    - a dim 0 copies the bottom's extent at the same position, ``bottom.shape[start + i]`` (an error when the
      bottom has no such axis);
    - at most one dim -1 is inferred, ``count(bottom) / (product of every other top dim)``, which must divide
      exactly;
    - the top must have as many elements as the bottom.

    Example: ``shape { dim: 0 dim: -1 dim: 10 }`` on (2, 3, 4, 5) gives (2, 6, 10). The top is a view of the
    bottom; not in place.
    """

    type_name = "Reshape"
    param_field = "reshape_param"
    param_schema = RESHAPE_PARAMETER
    exact_bottoms = 1
    exact_tops = 1

    def __init__(self, spec):
        super().__init__(spec)
        p = self.params
        where = p.location_of("shape")
        dims = tuple(p.shape.dim) if p.shape is not None else ()
        self._dims = dims
        self._copy_axes = [i for i, d in enumerate(dims) if d == 0]
        inferred = [i for i, d in enumerate(dims) if d == -1]
        if len(inferred) > 1:
            raise self.error(f"new shape {list(dims)} contains {len(inferred)} dims of -1; at most one may be "
                             f"inferred", where)
        bad = [d for d in dims if d < -1]
        if bad:
            raise self.error(f"new shape {list(dims)} contains {bad[0]}; dims must be positive, 0 (copy the "
                             f"bottom's) or -1 (infer)", where)
        self._inferred = inferred[0] if inferred else None
        self._constant_count = _count(d for d in dims if d > 0)
        if p.num_axes < -1:
            raise self.error(f"num_axes must be >= 0, or -1 for all, got {p.num_axes}", p.location_of("num_axes"))

    def layer_setup(self, bottom_shapes: list[Shape], generator: torch.Generator | None) -> None:
        _no_in_place(self)

    def top_shapes(self, bottom_shapes: list[Shape]) -> list[Shape]:
        bottom = tuple(bottom_shapes[0])
        p = self.params
        rank = len(bottom)
        start = p.axis if p.axis >= 0 else rank + p.axis + 1
        if not 0 <= start <= rank:
            raise self.error(f"axis {p.axis} out of range for the {rank}-D bottom of shape {shape_str(bottom)}",
                             p.location_of("axis"))
        end = rank if p.num_axes == -1 else start + p.num_axes
        if end > rank:
            raise self.error(f"end axis = axis + num_axes = {start} + {p.num_axes} is out of range for the {rank}-D "
                             f"bottom of shape {shape_str(bottom)}", p.location_of("num_axes"))
        top = list(bottom[:start]) + list(self._dims) + list(bottom[end:])
        where = p.location_of("shape")
        for i in self._copy_axes:
            if start + i >= rank:
                raise self.error(f"new shape {list(self._dims)} has a 0 at dim {i}, but the bottom of shape "
                                 f"{shape_str(bottom)} has no axis {start + i} to copy", where)
            top[start + i] = bottom[start + i]
        if self._inferred is not None:
            explicit = self._constant_count * _count(bottom[:start]) * _count(bottom[end:])
            explicit *= _count(top[start + i] for i in self._copy_axes)
            if explicit == 0 or _count(bottom) % explicit != 0:
                raise self.error(f"cannot infer the -1 of new shape {list(self._dims)}: the bottom count "
                                 f"({_count(bottom)}, shape {shape_str(bottom)}) is not divisible by the product of "
                                 f"the other dims ({explicit})", where)
            top[start + self._inferred] = _count(bottom) // explicit
        if _count(top) != _count(bottom):
            raise self.error(f"output count must match input count: the top shape {shape_str(top)} vs. the bottom "
                             f"shape {shape_str(bottom)}", where)
        return [tuple(top)]

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor]:
        return (x.reshape(self.top_shapes([tuple(x.shape)])[0]),)


@register_layer
class SilenceLayer(Layer):
    """``Silence``: consumes its bottoms (at least one) and has no top (top shapes: ``[]``). It passes no
    gradient (Caffe sets the bottom diffs to 0)."""

    type_name = "Silence"
    min_bottoms = 1
    exact_tops = 0

    def top_shapes(self, bottom_shapes: list[Shape]) -> list[Shape]:
        return []

    def forward(self, *bottoms: torch.Tensor) -> tuple[()]:
        return ()


@register_layer
class DropoutLayer(Layer):
    """``Dropout``: top shape = bottom shape; may run in place.

    With ``ratio = dropout_ratio`` (0 <= ratio < 1) and ``scale = Dtype(1 / (1 - ratio))`` (computed in double,
    as Caffe):

    - TRAIN phase: ``y = x * mask * scale`` with ``mask ~ Bernoulli(1 - ratio)`` drawn afresh every forward;
      ``scale_train: false`` leaves out the scale (``y = x * mask``). Gradient ``top_diff * mask * scale``.
    - TEST phase: ``y = x`` (a view); with ``scale_train: false``, ``y = x / scale = x * (1 - ratio)`` instead.

    The phase is :attr:`phase`: the spec's ``phase`` (the net's, which the Net gives every layer as Caffe
    does) unless assigned on the layer. The mask is drawn from :attr:`generator` (a ``torch.Generator`` on the
    bottom's device, which the Net assigns; None uses torch's global RNG). Caffe's own random stream is not
    reproduced.
    """

    type_name = "Dropout"
    param_field = "dropout_param"
    param_schema = DROPOUT_PARAMETER
    exact_bottoms = 1
    exact_tops = 1

    def __init__(self, spec):
        super().__init__(spec)
        ratio = self.params.dropout_ratio
        if not 0.0 <= ratio < 1.0:
            raise self.error(f"dropout_ratio must be in [0, 1), got {ratio}", self.params.location_of("dropout_ratio"))
        self.ratio = ratio
        self.scale = float(np.float32(1.0 / (1.0 - float(np.float32(ratio)))))
        self._phase: Phase | None = None

    @property
    def phase(self) -> Phase:
        """TRAIN or TEST: the value assigned on the layer, else the spec's (the net's) phase."""
        return self._phase if self._phase is not None else Phase(self.spec.phase)

    @phase.setter
    def phase(self, value: Phase | None) -> None:
        self._phase = None if value is None else Phase(value)

    def top_shapes(self, bottom_shapes: list[Shape]) -> list[Shape]:
        return [tuple(bottom_shapes[0])]

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor]:
        scale_train = self.params.scale_train
        if self.phase == Phase.TRAIN:
            mask = torch.empty_like(x).bernoulli_(1.0 - self.ratio, generator=self.generator)
            y = x * mask
            return (y * self.scale if scale_train else y,)
        if scale_train:
            return (x.view_as(x),)
        return (x * float(np.float32(1.0 / self.scale)),)
