"""Caffe's data-source layers without bottoms: Input (blobs fed by the Net) and DummyData (blobs made by
fillers)."""
from __future__ import annotations

import torch

from msfnet_caffe.proto import Kind, MessageSchema, Params, field

from . import fillers
from .base import Layer, Shape, shape_str
from .common import BLOB_SHAPE, FILLER_PARAMETER
from .registry import register_layer

__all__ = ["DUMMY_DATA_PARAMETER", "INPUT_PARAMETER", "DummyDataLayer", "InputLayer"]

INPUT_PARAMETER = MessageSchema("InputParameter", field("shape", Kind.MESSAGE, repeated=True, message=BLOB_SHAPE))
DUMMY_DATA_PARAMETER = MessageSchema(
    "DummyDataParameter",
    field("data_filler", Kind.MESSAGE, repeated=True, message=FILLER_PARAMETER),
    field("shape", Kind.MESSAGE, repeated=True, message=BLOB_SHAPE),
    field("num", Kind.UINT32, repeated=True),
    field("channels", Kind.UINT32, repeated=True),
    field("height", Kind.UINT32, repeated=True),
    field("width", Kind.UINT32, repeated=True),
)

_MAX_BLOB_AXES = 32  # Caffe's kMaxBlobAxes
_INT_MAX = 2**31 - 1


def _blob_shape(layer: Layer, blob_shape: Params) -> Shape:
    """A BlobShape as Caffe's ``Blob::Reshape(BlobShape)`` accepts it: at most 32 axes, dims in [0, INT_MAX]
    and a count that fits an int."""
    dims = tuple(int(d) for d in blob_shape.dim)
    where = blob_shape.location
    if len(dims) > _MAX_BLOB_AXES:
        raise layer.error(f"a blob has at most {_MAX_BLOB_AXES} axes, the shape gives {len(dims)}", where)
    count = 1
    for d in dims:
        if d < 0:
            raise layer.error(f"shape {list(dims)} has the negative dim {d}", where)
        count *= d
        if count > _INT_MAX:
            raise layer.error(f"shape {list(dims)} has more than INT_MAX elements", where)
    return dims


def _one_or_per_top(layer: Layer, what: str, count: int, allow_none: bool) -> None:
    num_tops = len(layer.spec.tops)
    if count == 1 or count == num_tops or (allow_none and count == 0):
        return
    allowed = "once, once per top blob, or not at all" if allow_none else "once, or once per top blob"
    raise layer.error(f"must specify '{what}' {allowed}: {num_tops} tops vs. {count} {what}",
                      layer.params.location_of(what) if count else None)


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

    def layer_setup(self, bottom_shapes: list[Shape], generator: torch.Generator | None) -> None:
        shapes = self.params.shape
        _one_or_per_top(self, "shape", len(shapes), allow_none=True)
        if not shapes:
            raise self.error("Input layer without input_param { shape { ... } }: the shape of its tops is unknown")

    def top_shapes(self, bottom_shapes: list[Shape]) -> list[Shape]:
        shapes = self.params.shape
        return [_blob_shape(self, shapes[0] if len(shapes) == 1 else shapes[i]) for i in range(len(self.spec.tops))]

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


@register_layer
class DummyDataLayer(Layer):
    """``DummyData``: no bottoms; top i has the shape ``shape[i]``, or with the legacy fields the 4-D
    ``(num[i], channels[i], height[i], width[i])`` (each field given once for every top or once per top; the
    legacy fields and ``shape`` exclude each other), and is filled by ``data_filler`` (none: constant 0; one: for
    every top; or one per top).

    As in Caffe, a top whose filler is ``constant`` is filled once, at setup, and keeps that value; every other
    top is refilled at every forward, drawing from :attr:`generator` (a CPU ``torch.Generator`` that the Net may
    assign; None, the default, uses torch's global CPU RNG) on the CPU, then moved to the module's device
    (``.to(device)`` moves the stored constants too). Fillers are validated at setup (without drawing). The
    tops are new tensors each forward (a constant top is a copy of the stored value), so in-place layers
    downstream cannot alter it.
    """

    type_name = "DummyData"
    param_field = "dummy_data_param"
    param_schema = DUMMY_DATA_PARAMETER
    exact_bottoms = 0
    min_tops = 1

    def __init__(self, spec):
        super().__init__(spec)
        self._shapes: list[Shape] = []
        self._fillers: list[Params | None] = []
        # Where the tops go: follows the module's .to(device) (non-persistent, so not in the state_dict).
        self.register_buffer("_anchor", torch.empty(0), persistent=False)

    def _top_shapes_from_params(self) -> list[Shape]:
        p = self.params
        num_tops = len(self.spec.tops)
        legacy = [name for name in ("num", "channels", "height", "width") if p[name]]
        if legacy:
            if p.shape:
                raise self.error("both shape and the legacy num/channels/height/width fields were specified",
                                 p.location_of("shape"))
            for name in ("num", "channels", "height", "width"):
                if len(p[name]) not in (1, num_tops):
                    raise self.error(f"must specify '{name}' once, or once per top blob ({num_tops}); specified "
                                     f"{len(p[name])}", p.location_of(name) if p[name] else None)
            shapes = []
            for i in range(num_tops):
                shape = tuple(int(p[name][0 if len(p[name]) == 1 else i])
                              for name in ("num", "channels", "height", "width"))
                if any(d > _INT_MAX for d in shape):
                    raise self.error(f"legacy shape {list(shape)} has a dim larger than INT_MAX")
                shapes.append(shape)
            return shapes
        _one_or_per_top(self, "shape", len(p.shape), allow_none=False)
        return [_blob_shape(self, p.shape[0 if len(p.shape) == 1 else i]) for i in range(num_tops)]

    def layer_setup(self, bottom_shapes: list[Shape], generator: torch.Generator | None) -> None:
        p = self.params
        num_tops = len(self.spec.tops)
        if len(p.data_filler) not in (0, 1, num_tops):
            raise self.error(f"number of data fillers must be 0, 1 or equal to the number of tops: {num_tops}; you "
                             f"specified {len(p.data_filler)} data fillers", p.location_of("data_filler"))
        self._shapes = self._top_shapes_from_params()
        if not p.data_filler:
            filler_of = [None] * num_tops
        elif len(p.data_filler) == 1:
            filler_of = [p.data_filler[0]] * num_tops
        else:
            filler_of = list(p.data_filler)
        self._fillers = filler_of
        for i, (shape, filler) in enumerate(zip(self._shapes, filler_of)):
            try:
                if filler is None or filler.type == "constant":
                    value = fillers.fill(shape, filler).to(self._anchor.device)
                else:
                    fillers.fill(shape, filler, generator=torch.Generator())  # validation only, nothing drawn
                    value = None
            except fillers.FillerError as error:
                raise self.error(str(error)) from None
            self.register_buffer(f"_constant{i}", value, persistent=False)

    def top_shapes(self, bottom_shapes: list[Shape]) -> list[Shape]:
        return list(self._shapes)

    def forward(self) -> tuple[torch.Tensor, ...]:
        tops = []
        for i, (shape, filler) in enumerate(zip(self._shapes, self._fillers)):
            constant = getattr(self, f"_constant{i}")
            if constant is not None:
                tops.append(constant.clone())
            else:
                top = fillers.fill(shape, filler, generator=self.generator)
                tops.append(top.to(self._anchor.device))
        return tuple(tops)
