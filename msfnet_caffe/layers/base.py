"""Caffe's Layer, on PyTorch.

A layer is built from its :class:`LayerSpec` (the parsed LayerParameter) and then set up once, by the Net, in
Caffe's fixed sequence (``Layer::SetUp``): check the number of bottoms and tops against the class's declared
arity, let the layer create its learnable blobs for the bottom shapes (``layer_setup``, Caffe's LayerSetUp),
and compute the top shapes (``top_shapes``, Caffe's Reshape). ``forward`` then maps bottom tensors to top
tensors; gradients come from autograd (or from the custom operators' registered backward). A set-up layer takes
new bottom shapes through :meth:`Layer.reshape` (``Net.reshape``, Caffe's ``Net::Reshape``), which runs only the
shape rule and its checks.

Subclasses declare, as class attributes:

- ``type_name``: the Caffe type string (``"Convolution"``);
- ``param_field`` and ``param_schema``: the ``xxx_param`` field of LayerParameter the layer reads and its
  caffe.proto message (None when the layer has no parameters);
- ``extra_param_fields``: further LayerParameter message fields the layer reads beside its own, as
  ``((field, schema), ...)`` (the data layers' ``transform_param``); read them with :meth:`Layer.extra_params`;
- the arity, as Caffe's ``ExactNumBottomBlobs`` / ``MinBottomBlobs`` / ``MaxBottomBlobs`` and the same for tops
  (None: not constrained);
- ``is_loss``: True for loss layers, whose first top gets loss_weight 1 unless the prototxt says otherwise;
- ``feeds_tops``: True for layers whose tops the caller feeds (Input): the Net does not call their forward;
- ``draw_colour``: the fill colour of the layer's node in ``msfnet-caffe draw`` (default white).

Layers describe themselves to the tools: :meth:`Layer.flops` (forward FLOPs for the ``net`` command and the
benchmarks; 0 by default, the element count of the tops for :class:`ElementwiseLayer`, Caffe's element-wise
layers), :meth:`Layer.describe` (the parameter lines of a ``draw`` node) and :meth:`Layer.as_input_layer` (how a
file-reading data layer becomes an Input layer).

Every check failure is a :class:`LayerError` that starts with the layer's ``file:line:column`` and names the
layer and its type.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import nn

from msfnet_caffe.errors import LocatedError
from msfnet_caffe.proto import Location, Message, MessageSchema, Params
from msfnet_caffe.proto.caffe import Phase

from . import fillers

Shape = tuple[int, ...]

__all__ = ["ElementwiseLayer", "Layer", "LayerError", "LayerSpec", "Shape", "canonical_axis", "count", "layer_subject",
           "shape_str"]


def count(shape: Sequence[int]) -> int:
    """Caffe's ``Blob::count``: the number of elements of a blob of ``shape`` (1 for a 0-d blob)."""
    total = 1
    for dim in shape:
        total *= int(dim)
    return total


def canonical_axis(layer: Layer, axis: int, shape: Sequence[int], location: Location | None = None,
                   what: str = "axis") -> int:
    """Caffe's ``Blob::CanonicalAxisIndex``: ``axis`` in ``[-num_axes, num_axes)``, negative counting from the
    end; a LayerError (at ``location``) otherwise."""
    num_axes = len(shape)
    if not -num_axes <= axis < num_axes:
        raise layer.error(f"{what} {axis} out of range for {num_axes}-D blob with shape {shape_str(shape)} "
                          f"(must be in [{-num_axes}, {num_axes}))", location)
    return axis + num_axes if axis < 0 else axis


def shape_str(shape: Sequence[int]) -> str:
    """Caffe's way of printing a shape: ``2 3 4 5 (120)``."""
    return " ".join(str(d) for d in shape) + f" ({count(shape)})"


def layer_subject(layer_name: str, layer_type: str, layer_index: int | None = None) -> str:
    """How messages name a layer: ``layer 'conv1' (Convolution)``; a layer without a name (Caffe accepts one) by
    its index in the net, ``layer #7 (Silence)``, or ``layer without a name (Silence)`` when it has none yet."""
    if layer_name:
        return f"layer '{layer_name}' ({layer_type})"
    if layer_index is not None:
        return f"layer #{layer_index} ({layer_type})"
    return f"layer without a name ({layer_type})"


class LayerError(LocatedError, ValueError):
    """A layer that cannot be built or set up; the message starts with ``file:line:column: layer 'name' (Type)``
    (``layer #index (Type)`` for a layer without a name, see :func:`layer_subject`)."""

    def __init__(self, location: Location, layer_name: str, layer_type: str, message: str, *,
                 layer_index: int | None = None):
        super().__init__(location, message, subject=layer_subject(layer_name, layer_type, layer_index))
        self.layer_name = layer_name
        self.layer_index = layer_index


@dataclass(frozen=True)
class LayerSpec:
    """One layer as the prototxt declares it, after the schema was applied.

    ``layer`` is the whole LayerParameter; ``params`` the layer type's own ``xxx_param`` (its defaults when the
    prototxt leaves it out; None for a type without parameters); ``phase`` the phase the layer runs in (the
    net's, as Caffe sets it). ``name`` is Caffe's name, ``""`` for a layer written without one; ``index`` the
    layer's index in its net (None outside a net), which names such a layer in messages.
    """

    name: str
    type: str
    bottoms: tuple[str, ...]
    tops: tuple[str, ...]
    layer: Params
    params: Params | None
    location: Location
    phase: Phase = Phase.TRAIN
    index: int | None = None

    @property
    def subject(self) -> str:
        """How messages name this layer (:func:`layer_subject`)."""
        return layer_subject(self.name, self.type, self.index)

    def error(self, message: str, location: Location | None = None) -> LayerError:
        """A LayerError for this layer, located at ``location`` (default: the layer's own)."""
        return LayerError(location or self.location, self.name, self.type, message, layer_index=self.index)


class Layer(nn.Module):
    """Base class of all layers (see the module docstring for what subclasses declare)."""

    type_name: ClassVar[str] = ""
    param_field: ClassVar[str | None] = None
    param_schema: ClassVar[MessageSchema | None] = None
    extra_param_fields: ClassVar[tuple[tuple[str, MessageSchema], ...]] = ()
    exact_bottoms: ClassVar[int | None] = None
    min_bottoms: ClassVar[int | None] = None
    max_bottoms: ClassVar[int | None] = None
    exact_tops: ClassVar[int | None] = None
    min_tops: ClassVar[int | None] = None
    max_tops: ClassVar[int | None] = None
    is_loss: ClassVar[bool] = False
    feeds_tops: ClassVar[bool] = False
    draw_colour: ClassVar[str] = "#ffffff"
    # The parameters naming files this type reads or writes, as {param field: (path fields)}: a tool that runs
    # a definition from elsewhere (msfnet-caffe deploy) rebases the relative ones. A writer (``written_paths``)
    # also has ``set_iter(i)`` and ``written``, the files of its last forward.
    read_paths: ClassVar[dict[str, tuple[str, ...]]] = {}
    written_paths: ClassVar[dict[str, tuple[str, ...]]] = {}
    discards_bottoms: ClassVar[bool] = False  # only swallows its bottoms (Silence)

    def __init__(self, spec: LayerSpec):
        super().__init__()
        self.spec = spec
        # Caffe's learnable blobs of this layer, in Caffe's order (e.g. weight, bias).
        self.blobs = nn.ParameterList()
        # Random source of forward-time randomness (Dropout's mask, DummyData's fillers); the Net sets it to its
        # seeded generator, None means torch's global one.
        self.generator: torch.Generator | None = None
        # Caffe's top[0] == bottom[0]: set by the Net around one call, when it lets that call write top 0 over
        # bottom 0's tensor (see can_compute_in_place); never set otherwise, so a direct call leaves its
        # arguments alone.
        self.overwrite_bottom = False

    @property
    def params(self) -> Params | None:
        """The layer type's own parameter message (``convolution_param`` for a Convolution)."""
        return self.spec.params

    def error(self, message: str, location: Location | None = None) -> LayerError:
        return self.spec.error(message, location)

    def require_4d_bottoms(self, bottom_shapes: Sequence[Shape]) -> None:
        """A LayerError naming the first bottom whose shape is not (N, C, H, W)."""
        for name, shape in zip(self.spec.bottoms, bottom_shapes):
            if len(shape) != 4:
                raise self.error(f"bottom '{name}' must be 4-D (N, C, H, W), got {shape_str(shape)}")

    def extra_params(self, name: str) -> Params:
        """One of the ``extra_param_fields`` messages as the prototxt gives it (its defaults when left out)."""
        schema = dict(self.extra_param_fields)[name]
        return self.spec.layer[name] if self.spec.layer.is_set(name) else schema.defaults()

    def param_location(self, name: str) -> Location:
        """Where to point an error about parameter ``name``: the field when it was written, else the
        ``xxx_param`` field, else the layer."""
        params = self.params
        if params is not None and params.is_set(name):
            return params.location_of(name)
        return self.spec.layer.location_of(self.param_field) if self.param_field else self.spec.location

    # --- Caffe's SetUp sequence -----------------------------------------------------------------------------

    def setup(self, bottom_shapes: Sequence[Shape], generator: torch.Generator | None = None) -> list[Shape]:
        """Caffe's ``Layer::SetUp``: checks the arity, creates the blobs (those the prototxt gives replace the
        filled ones: :meth:`load_prototxt_blobs`) and returns the top shapes."""
        self.check_arity()
        bottom_shapes = [tuple(int(d) for d in shape) for shape in bottom_shapes]
        self.layer_setup(bottom_shapes, generator)
        self.load_prototxt_blobs()
        return self.reshape(bottom_shapes)

    def load_prototxt_blobs(self) -> None:
        """Caffe's Layer constructor: blobs written in the prototxt (``blobs { shape { dim: ... } data: ... }``)
        replace the filled ones, which is how Caffe skips a layer's parameter initialisation. There must be one per
        learnable blob, each of the blob's shape (a legacy num/channels/height/width shape is the blob's shape
        padded with 1s to 4 axes, as ``Blob::ShapeEquals``) and with one value per element (``data``, or
        ``double_data``); else a LayerError at the blob."""
        given = list(self.spec.layer.blobs)
        if not given:
            return
        where = self.spec.layer.location_of("blobs")
        if len(given) != len(self.blobs):
            raise self.error(f"the prototxt gives {len(given)} blobs {{ }} but the layer has {len(self.blobs)} "
                             f"learnable blob{'s' if len(self.blobs) != 1 else ''}", where)
        for index, (proto, blob) in enumerate(zip(given, self.blobs)):
            expected = tuple(blob.shape)
            if proto.is_set("shape"):
                shape, matches = tuple(proto.shape.dim), tuple(proto.shape.dim) == expected
            else:
                shape = (proto.num, proto.channels, proto.height, proto.width)
                matches = len(expected) <= 4 and (1,) * (4 - len(expected)) + expected == shape
            if not matches:
                raise self.error(f"blob {index} is {shape_str(shape)} in the prototxt, but the layer's is "
                                 f"{shape_str(expected)}", proto.location)
            values = list(proto.data) or list(proto.double_data)
            if len(values) != count(expected):
                raise self.error(f"blob {index} of shape {shape_str(expected)} needs {count(expected)} values, the "
                                 f"prototxt gives {len(values)}", proto.location)
            with torch.no_grad():
                blob.copy_(torch.tensor(values, dtype=torch.float64).reshape(expected))

    def reshape(self, bottom_shapes: Sequence[Shape]) -> list[Shape]:
        """Caffe's ``Layer::Reshape`` as ``Net::Reshape`` calls it on a set-up layer: the top shapes for these
        bottom shapes, with every check of them, the learnable blobs kept. So that a reshaped net is checked as
        a new one would be, every check that depends on the bottom shapes lives in :meth:`top_shapes` (Caffe's
        Reshape), and :meth:`layer_setup` checks only the parameters and what its blobs were made for."""
        bottom_shapes = [tuple(int(d) for d in shape) for shape in bottom_shapes]
        tops = [tuple(int(d) for d in shape) for shape in self.top_shapes(bottom_shapes)]
        if len(tops) != len(self.spec.tops):
            raise self.error(f"produces {len(tops)} tops but the prototxt names {len(self.spec.tops)}")
        for name, shape in zip(self.spec.tops, tops):
            if any(d < 0 for d in shape):
                raise self.error(f"top '{name}' would have the negative shape {list(shape)}")
        return tops

    def check_arity(self) -> None:
        """Caffe's ``CheckBlobCounts`` against the declared arity."""
        for what, count, exact, low, high in (
            ("bottom", len(self.spec.bottoms), self.exact_bottoms, self.min_bottoms, self.max_bottoms),
            ("top", len(self.spec.tops), self.exact_tops, self.min_tops, self.max_tops),
        ):
            if exact is not None and count != exact:
                raise self.error(f"takes exactly {exact} {what} blob{'s' if exact != 1 else ''}, got {count}")
            if low is not None and count < low:
                raise self.error(f"takes at least {low} {what} blob{'s' if low != 1 else ''}, got {count}")
            if high is not None and count > high:
                raise self.error(f"takes at most {high} {what} blob{'s' if high != 1 else ''}, got {count}")

    def layer_setup(self, bottom_shapes: list[Shape], generator: torch.Generator | None) -> None:
        """Caffe's LayerSetUp: reads parameters and creates the learnable blobs. Default: nothing to do."""

    def top_shapes(self, bottom_shapes: list[Shape]) -> list[Shape]:
        """Caffe's Reshape: the top shapes for these bottom shapes (the shape rule in the class docstring)."""
        raise NotImplementedError(f"{type(self).__name__} does not define top_shapes")

    def forward(self, *bottoms: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The tops for these bottoms, as a tuple in the order of the prototxt's tops."""
        raise NotImplementedError(f"{type(self).__name__} does not define forward")

    # --- in-place computation (the Net's choice) -----------------------------------------------------------------

    def can_compute_in_place(self, autograd: bool) -> bool:
        """Whether this layer, with its parameters, can write top 0 over bottom 0 when the Net sets
        ``overwrite_bottom`` for a call (its forward then returns bottom 0's tensor, changed), with autograd
        recording the call when ``autograd``. Default: no. The Net asks only for a top named as its bottom (Caffe's
        in-place layers), and only runs it so when :meth:`may_overwrite_top` of the bottom's producer allows it."""
        return False

    def may_overwrite_top(self, index: int, autograd: bool) -> bool:
        """Whether a later in-place layer may write over top ``index`` of this layer's forward: the top is a
        tensor of its own, shared with no bottom, parameter, other top or fed blob, and, when ``autograd``, no
        backward formula of this layer reads it. Default: no (a view, a pass-through, or a top its backward
        needs)."""
        return False

    # --- what the tools ask a layer ---------------------------------------------------------------------------

    def flops(self, bottom_shapes: Sequence[Shape], top_shapes: Sequence[Shape]) -> int:
        """Forward FLOPs for these bottom and top shapes, one multiply-add counted as 2, biases and padding
        ignored. Default: 0 (layers that only move, reshape or compare data: Input, Pooling, Concat, Crop,
        losses, ...); :class:`ElementwiseLayer` counts the elements of the tops."""
        return 0

    def top_bytes(self, bottom_shapes: Sequence[Shape], top_shapes: Sequence[Shape], itemsize: int) -> list[int]:
        """The bytes each top's new tensor takes (:meth:`Net.memory_estimate`). Default: every top is a tensor of
        its own, ``count(top) · itemsize``; a layer whose tops are views of its bottoms gives 0 for them."""
        return [count(shape) * itemsize for shape in top_shapes]

    def workspace_bytes(self, bottom_shapes: Sequence[Shape], top_shapes: Sequence[Shape], itemsize: int) -> int:
        """The bytes the forward holds beside its bottoms and tops while it runs (a padded copy, indices); it is
        let go of when the forward returns. Default: 0."""
        return 0

    def close(self) -> None:
        """Releases what the layer keeps running between passes (a data layer's worker processes; its next pass
        starts them again). Most layers hold nothing, and this does nothing."""

    def describe(self) -> list[str]:
        """The layer's main parameters as short lines (the node label of ``msfnet-caffe draw``); default none."""
        return []

    @classmethod
    def as_input_layer(cls, layer: Message, height: int, width: int) -> tuple[Message, list[str]] | None:
        """For a layer that reads images from files: the parsed ``layer { ... }`` of an Input layer that gives
        its image top at ``height`` × ``width`` instead, and the tops it no longer produces (labels). Default:
        None (not such a layer)."""
        return None

    # --- helpers for subclasses -----------------------------------------------------------------------------

    def check_not_in_place(self) -> None:
        """Caffe's ``CHECK_NE(top[0], bottom[0])`` of the layers that cannot run in place."""
        bottom = self.spec.bottoms[0]
        if bottom in self.spec.tops:
            raise self.error(f"{self.type_name} does not allow in-place computation (top '{bottom}' is its bottom)")

    def add_blob(self, shape: Shape, filler: Params | None, generator: torch.Generator | None) -> nn.Parameter:
        """Appends a learnable blob of ``shape`` initialised by Caffe's ``filler`` (None: constant 0)."""
        try:
            data = fillers.fill(tuple(shape), filler, generator=generator)
        except fillers.FillerError as error:
            raise self.error(str(error)) from None
        blob = nn.Parameter(data)
        self.blobs.append(blob)
        return blob

    def extra_repr(self) -> str:
        return f"name={self.spec.name!r}, bottoms={list(self.spec.bottoms)}, tops={list(self.spec.tops)}"


class ElementwiseLayer(Layer):
    """Caffe's element-wise layers (the neuron layers, Eltwise, Scale, Dropout): one FLOP per element of each
    top, whatever the operation."""

    def flops(self, bottom_shapes: Sequence[Shape], top_shapes: Sequence[Shape]) -> int:
        return sum(count(shape) for shape in top_shapes)
