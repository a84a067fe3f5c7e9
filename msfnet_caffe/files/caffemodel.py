"""Read and write Caffe's binary weight (``.caffemodel``) and solver-state
(``.solverstate``) files without the ``protobuf`` package.

The files are protocol-buffer messages from ``caffe.proto`` (``NetParameter``
and ``SolverState``), read and written with :mod:`msfnet_caffe.files.protobuf_wire`
(the wire format, which knows no message). This module holds the few Caffe
messages the weights and the solver state need:

* ``NetParameter``: ``name`` 1, ``layer`` 100 (``LayerParameter``), legacy
  ``layers`` 2 (``V1LayerParameter``, which may wrap a ``V0LayerParameter`` in
  its field 1).
* ``LayerParameter``: ``name`` 1, ``type`` 2, ``bottom`` 3, ``top`` 4,
  ``blobs`` 7, ``phase`` 10. Every other field (``convolution_param``,
  ``param``, ...) is kept as opaque bytes and written back unchanged.
* ``BlobProto``: ``shape`` 7 (``BlobShape.dim`` 1, packed int64), ``data`` 5,
  ``diff`` 6 (packed float), ``double_data`` 8, ``double_diff`` 9 (packed
  double), legacy ``num`` 1, ``channels`` 2, ``height`` 3, ``width`` 4.
* ``SolverState``: ``iter`` 1, ``learned_net`` 2, ``history`` 3 (blobs),
  ``current_step`` 4.

Blob semantics follow ``Blob::FromProto`` of BVLC Caffe: when any of the
legacy 4-D fields is present the shape is ``(num, channels, height, width)``
(missing ones are 0) and ``shape`` is ignored; otherwise the shape is
``shape.dim`` (no ``shape`` at all: a 0-d blob with one value). The values
are ``double_data`` when it is non-empty, else ``data``; their number must be
the blob's count.

The writer produces what ``Net::ToProto`` / ``Blob<float>::ToProto`` produce:
fields in field-number order, ``shape`` with packed ``dim``, packed float32
``data``. Reading a file that real Caffe wrote and writing it back gives the
same bytes. Files are written atomically (a temporary file in the destination
folder, then ``os.replace``).

Main entry points: :func:`read_caffemodel`, :func:`write_caffemodel`,
:func:`read_solverstate`, :func:`write_solverstate` and :func:`tensor_to_blob`.
Loading the weights into a net, with Caffe's checks, is
:func:`msfnet_caffe.net_io.copy_from`.
"""
from __future__ import annotations

import math
import mmap
import os
import sys
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field

import numpy as np

from msfnet_caffe.files.atomic import write_atomically
from msfnet_caffe.errors import MsfnetCaffeError
from msfnet_caffe.proto.caffe import Phase
from msfnet_caffe.proto.caffe_layers import V0_LAYER_TYPES, V1_LAYER_TYPES
from msfnet_caffe.files.protobuf_wire import (
    MessageWriter,
    Reader,
    WireField,
    length_delimited_field,
    packed_varints,
)

__all__ = [
    "CaffeLayer",
    "CaffeModel",
    "CaffeModelFormatError",
    "CaffeWeightsError",
    "SolverState",
    "caffemodel_chunks",
    "decode_caffemodel",
    "decode_solverstate",
    "encode_caffemodel",
    "encode_solverstate",
    "read_caffemodel",
    "read_solverstate",
    "read_solverstate_iter",
    "tensor_to_blob",
    "write_caffemodel",
    "write_solverstate",
]

# The legacy layer-type tables (upgrade_proto.cpp's) are caffe.proto facts, kept with its declarations.


# --------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------

class CaffeModelFormatError(MsfnetCaffeError, ValueError):
    """A ``.caffemodel`` / ``.solverstate`` is truncated, corrupt or
    inconsistent (for instance a blob whose value count does not match its
    shape).

    Attributes: ``source`` (file name or ``"<bytes>"``), ``offset`` (byte
    offset in the file where the offending item starts), ``what`` (what was
    being read), ``detail``.
    """

    def __init__(self, source: str, offset: int, what: str, detail: str):
        self.source = source
        self.offset = offset
        self.what = what
        self.detail = detail
        super().__init__(
            f"{source}: invalid Caffe protobuf at byte offset {offset} "
            f"while reading {what}: {detail}")


class CaffeWeightsError(MsfnetCaffeError, ValueError):
    """The weights in a file do not fit the net they are loaded into (a layer's
    number of blobs or a blob's shape; raised by :func:`msfnet_caffe.net_io.copy_from`)."""


# --------------------------------------------------------------------------
# Data classes
# --------------------------------------------------------------------------

@dataclass
class CaffeLayer:
    """One layer of a ``NetParameter``.

    ``blobs`` are numpy arrays in Caffe's shape (float32 from ``data``,
    float64 from ``double_data``). ``diffs`` runs parallel to ``blobs``
    (``None`` where the file has no diff; may be shorter or empty for layers
    built by hand). ``phase`` is Caffe's :class:`~msfnet_caffe.proto.caffe.Phase` (an int if unknown) or
    ``None`` when absent. ``legacy`` is true for layers read from the
    deprecated ``layers`` (V1/V0) field; ``blob_legacy_dims[i]`` is true when
    blob i's shape came from the deprecated num/channels/height/width.
    ``unknown_fields`` holds the other ``LayerParameter`` fields as
    ``(field_number, raw_bytes)`` (tag included), written back verbatim; it is
    always empty for legacy layers, whose field numbers differ.
    """

    name: str
    type: str = ""
    bottoms: list[str] = field(default_factory=list)
    tops: list[str] = field(default_factory=list)
    blobs: list[np.ndarray] = field(default_factory=list)
    diffs: list[np.ndarray | None] = field(default_factory=list)
    phase: Phase | int | None = None
    legacy: bool = False
    blob_legacy_dims: list[bool] = field(default_factory=list)
    unknown_fields: list[tuple[int, bytes]] = field(default_factory=list)


@dataclass
class CaffeModel:
    """A decoded ``NetParameter``: ``name`` (``None`` when absent), ordered
    ``layers``, the other net-level fields as opaque ``unknown_fields`` and
    the ``source`` it was read from."""

    name: str | None
    layers: list[CaffeLayer]
    unknown_fields: list[tuple[int, bytes]] = field(default_factory=list)
    source: str = "<bytes>"

    def __iter__(self) -> Iterator[CaffeLayer]:
        return iter(self.layers)

    def __len__(self) -> int:
        return len(self.layers)

    @property
    def layer_names(self) -> list[str]:
        return [layer.name for layer in self.layers]

    def layer(self, name: str) -> CaffeLayer:
        """The layer called ``name`` (the last one if the name repeats, as
        ``Net::CopyTrainedLayersFrom`` would end up using); KeyError if none."""
        for layer in reversed(self.layers):
            if layer.name == name:
                return layer
        raise KeyError(f"{self.source}: no layer named {name!r}")

    def params(self) -> dict[str, list[np.ndarray]]:
        """``{layer name: blobs}`` for every layer with at least one blob, in
        file order (a repeated name keeps its last layer's blobs)."""
        out: dict[str, list[np.ndarray]] = {}
        for layer in self.layers:
            if layer.blobs:
                out.pop(layer.name, None)
                out[layer.name] = layer.blobs
        return out


@dataclass
class SolverState:
    """A decoded ``SolverState``: ``iter`` (updates done), ``learned_net``
    (the ``.caffemodel`` the snapshot wrote), ``history`` (the solver's
    history blobs, e.g. SGD momentum, or Adam m for every parameter followed
    by v for every parameter) and ``current_step`` (multistep position). ``current_step_present`` is False for
    a decoded file without the field (Caffe writes it, last, since 2015; older files and files cut just before
    it lack it) and ``size`` the decoded file's byte count (None for a state made in memory)."""

    iter: int = 0
    learned_net: str = ""
    history: list[np.ndarray] = field(default_factory=list)
    current_step: int = 0
    current_step_present: bool = True
    size: int | None = None
    unknown_fields: list[tuple[int, bytes]] = field(default_factory=list)
    source: str = "<bytes>"


# --------------------------------------------------------------------------
# Message decoders
# --------------------------------------------------------------------------

# Field names of the decoded messages, for error messages.
_NET_FIELDS = {1: "name", 2: "layers", 100: "layer"}
_LAYER_FIELDS = {1: "name", 2: "type", 3: "bottom", 4: "top", 7: "blobs", 10: "phase"}
_V1_FIELDS = {1: "layer", 2: "bottom", 3: "top", 4: "name", 5: "type", 6: "blobs"}
_V0_FIELDS = {1: "name", 2: "type", 50: "blobs"}
_BLOB_FIELDS = {1: "num", 2: "channels", 3: "height", 4: "width", 5: "data",
                6: "diff", 7: "shape", 8: "double_data", 9: "double_diff"}
_SHAPE_FIELDS = {1: "dim"}
_STATE_FIELDS = {1: "iter", 2: "learned_net", 3: "history", 4: "current_step"}

# BlobProto's repeated value fields: number -> (name, bytes per value).
_BLOB_VALUES = {5: ("data", 4), 6: ("diff", 4), 8: ("double_data", 8), 9: ("double_diff", 8)}
# BlobProto's legacy num, channels, height, width.
_LEGACY_DIMS = (1, 2, 3, 4)


@dataclass(frozen=True)
class _LayerNumbers:
    """The field numbers of a layer message's common fields: LayerParameter's or V1LayerParameter's."""

    name: int
    type: int
    bottom: int
    top: int
    blobs: int
    field_names: Mapping[int, str]


_LAYER_NUMBERS = _LayerNumbers(name=1, type=2, bottom=3, top=4, blobs=7, field_names=_LAYER_FIELDS)
_V1_NUMBERS = _LayerNumbers(name=4, type=5, bottom=2, top=3, blobs=6, field_names=_V1_FIELDS)
_LAYER_PHASE = 10  # LayerParameter.phase
_V1_V0_LAYER = 1  # V1LayerParameter.layer, a V0LayerParameter


def _reader(data: bytes, source: str) -> Reader:
    return Reader(bytes(data), source, CaffeModelFormatError)


class _RawBlob:
    """A BlobProto's fields as read, before ``Blob::FromProto``'s rules make an array of them."""

    __slots__ = ("dims", "legacy_dims", "offset", "values")

    def __init__(self, offset: int):
        self.offset = offset
        self.dims: list[int] | None = None
        self.legacy_dims: dict[int, int] = {}
        self.values: dict[str, list[np.ndarray]] = {name: [] for name, _ in _BLOB_VALUES.values()}


def _decode_blob_shape(reader: Reader, entry: WireField, what: str) -> list[int]:
    dims: list[int] = []
    for item in reader.message_fields(entry, what, _SHAPE_FIELDS):
        if item.number == 1:
            dims.extend(reader.packed_varints(item, what + " dim"))
    return dims


def _decode_blob(reader: Reader, entry: WireField, what: str) -> _RawBlob:
    blob = _RawBlob(entry.offset)
    for item in reader.message_fields(entry, what, _BLOB_FIELDS):
        number = item.number
        if number in _BLOB_VALUES:
            name, size = _BLOB_VALUES[number]
            blob.values[name].append(reader.packed_reals(item, size, f"{what} {name}"))
        elif number == 7:
            # An optional message given twice merges (dims append).
            dims = _decode_blob_shape(reader, item, what + " shape")
            blob.dims = (blob.dims or []) + dims
        elif number in _LEGACY_DIMS:
            blob.legacy_dims[number] = reader.int32(item, what + " legacy dims")
        # other fields: BlobProto has none in caffe.proto; ignore
    return blob


def _join(chunks: list[np.ndarray], dtype) -> np.ndarray:
    if not chunks:
        return np.zeros(0, dtype=dtype)
    if len(chunks) == 1:
        return chunks[0].astype(dtype)  # native byte order, owned, writable
    return np.concatenate(chunks).astype(dtype, copy=False)


def _finish_blob(reader: Reader, blob: _RawBlob, what: str
                 ) -> tuple[np.ndarray, np.ndarray | None, bool]:
    """Array, diff and legacy-dims flag of a blob, as Blob::FromProto does."""
    legacy = bool(blob.legacy_dims)
    if legacy:
        shape = tuple(blob.legacy_dims.get(number, 0) for number in _LEGACY_DIMS)
    else:
        shape = tuple(blob.dims or ())
    if any(dim < 0 for dim in shape):
        raise reader.error(blob.offset, what, f"negative dimension in shape {list(shape)}")
    count = math.prod(shape)

    def values_of(name: str) -> np.ndarray:
        # double_<name> wins over <name>, as Caffe's FromProto reads it.
        doubles, floats = blob.values[f"double_{name}"], blob.values[name]
        values, field_name = (_join(doubles, np.float64), f"double_{name}") if doubles else \
            (_join(floats, np.float32), name)
        if values.size != count:
            raise reader.error(blob.offset, what,
                               f"shape {list(shape)}{' (legacy num/channels/height/width)' if legacy else ''}"
                               f" holds {count} values but {field_name} has {values.size}")
        return values.reshape(shape)

    values = values_of("data")
    has_diff = blob.values["double_diff"] or blob.values["diff"]
    diff = values_of("diff") if has_diff else None
    return values, diff, legacy


def _finish_blobs(reader: Reader, blobs: list[_RawBlob], layer: CaffeLayer,
                  index: int) -> None:
    for i, blob in enumerate(blobs):
        what = f"layer #{index} {layer.name!r} blob {i}"
        values, diff, legacy = _finish_blob(reader, blob, what)
        layer.blobs.append(values)
        layer.diffs.append(diff)
        layer.blob_legacy_dims.append(legacy)


def _decode_v0_layer(reader: Reader, entry: WireField, what: str
                     ) -> tuple[str | None, str | None, list[_RawBlob]]:
    """Name, type and blobs of a V0LayerParameter (inside a V1 layer)."""
    name = type_name = None
    blobs: list[_RawBlob] = []
    for item in reader.message_fields(entry, what, _V0_FIELDS):
        if item.number == 1:
            name = reader.string(item, what + " name")
        elif item.number == 2:
            type_name = reader.string(item, what + " type")
        elif item.number == 50:
            blobs.append(_decode_blob(reader, item, what + f" blob {len(blobs)}"))
    return name, type_name, blobs


def _decode_layer(reader: Reader, entry: WireField, index: int, *, legacy: bool) -> CaffeLayer:
    """A LayerParameter, or with ``legacy`` a V1LayerParameter (perhaps wrapping a V0 layer)."""
    numbers = _V1_NUMBERS if legacy else _LAYER_NUMBERS
    label = f"legacy V1 layer #{index}" if legacy else f"layer #{index}"
    layer = CaffeLayer(name="", legacy=legacy)
    blobs: list[_RawBlob] = []
    v0_name = v0_type = None
    v0_blobs: list[_RawBlob] = []
    fields = reader.message_fields(entry, label, numbers.field_names)
    for item in fields:
        what = fields.what
        number = item.number
        if number == numbers.name:
            layer.name = reader.string(item, what + " name")
            fields.what = f"{label} {layer.name!r}"
        elif number == numbers.type:
            if legacy:
                code = reader.int32(item, what + " type")
                layer.type = V1_LAYER_TYPES.get(code, f"V1LayerType({code})")
            else:
                layer.type = reader.string(item, what + " type")
        elif number == numbers.bottom:
            layer.bottoms.append(reader.string(item, what + " bottom"))
        elif number == numbers.top:
            layer.tops.append(reader.string(item, what + " top"))
        elif number == numbers.blobs:
            blobs.append(_decode_blob(reader, item, what + f" blob {len(blobs)}"))
        elif legacy:
            if number == _V1_V0_LAYER:
                v0_name, v0_type, v0_blobs = _decode_v0_layer(reader, item, what + " (V0 layer)")
            # V1's other fields are not kept: their numbers mean other things in LayerParameter
        elif number == _LAYER_PHASE:
            phase = reader.int32(item, what + " phase")
            layer.phase = Phase(phase) if phase in tuple(Phase) else phase
        else:
            layer.unknown_fields.append((number, reader.raw(item)))
    if v0_name is not None and not layer.name:
        layer.name = v0_name
    if v0_type is not None and not layer.type:
        layer.type = V0_LAYER_TYPES.get(v0_type, v0_type)
    _finish_blobs(reader, blobs + v0_blobs, layer, index)
    return layer


def _read_bytes(path_or_bytes) -> tuple[bytes, str]:
    if isinstance(path_or_bytes, (bytes, bytearray, memoryview)):
        return bytes(path_or_bytes), "<bytes>"
    path = os.fspath(path_or_bytes)
    with open(path, "rb") as handle:
        return handle.read(), str(path)


def decode_caffemodel(data: bytes, source: str = "<bytes>") -> CaffeModel:
    """Decode the bytes of a ``NetParameter`` (see :func:`read_caffemodel`)."""
    reader = _reader(data, source)
    model = CaffeModel(name=None, layers=[], source=source)
    what = "NetParameter"
    first_layer_offset: dict[bool, int] = {}  # legacy or not -> where the first such layer starts
    for item in reader.fields(0, len(reader.data), what, _NET_FIELDS):
        number = item.number
        if number in (100, 2):
            legacy = number == 2
            first_layer_offset.setdefault(legacy, item.offset)
            model.layers.append(_decode_layer(reader, item, len(model.layers), legacy=legacy))
        elif number == 1:
            model.name = reader.string(item, what + " name")
        else:
            model.unknown_fields.append((number, reader.raw(item)))
    if len(first_layer_offset) == 2:
        raise reader.error(max(first_layer_offset.values()), what,
                           "the net has both 'layer' (field 100) and legacy 'layers' "
                           "(field 2) entries; Caffe refuses such a NetParameter")
    return model


def read_caffemodel(path_or_bytes) -> CaffeModel:
    """Read a ``.caffemodel`` (a binary ``NetParameter``).

    ``path_or_bytes`` is a path or the file's bytes. Returns a
    :class:`CaffeModel` whose ``layers`` are :class:`CaffeLayer` objects in
    file order, each with ``name``, ``type``, ``bottoms``, ``tops`` and
    ``blobs`` (float32 arrays, float64 for ``double_data``, in Caffe shape).
    Both ``layer`` (field 100) and the legacy V1/V0 ``layers`` (field 2) are
    read. Unknown fields are skipped by wire type (and kept in
    ``unknown_fields``). Raises :class:`CaffeModelFormatError` for a
    truncated or corrupt file, or a blob whose value count does not match
    its shape.
    """
    data, source = _read_bytes(path_or_bytes)
    return decode_caffemodel(data, source)


def decode_solverstate(data: bytes, source: str = "<bytes>") -> SolverState:
    """Decode the bytes of a ``SolverState`` (see :func:`read_solverstate`)."""
    reader = _reader(data, source)
    state = SolverState(source=source, current_step_present=False, size=len(reader.data))
    blobs: list[_RawBlob] = []
    what = "SolverState"
    for item in reader.fields(0, len(reader.data), what, _STATE_FIELDS):
        number = item.number
        if number == 1:
            state.iter = reader.int32(item, what + " iter")
        elif number == 2:
            state.learned_net = reader.string(item, what + " learned_net")
        elif number == 3:
            blobs.append(_decode_blob(reader, item, f"{what} history blob {len(blobs)}"))
        elif number == 4:
            state.current_step = reader.int32(item, what + " current_step")
            state.current_step_present = True
        else:
            state.unknown_fields.append((number, reader.raw(item)))
    for i, blob in enumerate(blobs):
        values, _, _ = _finish_blob(reader, blob, f"{what} history blob {i}")
        state.history.append(values)
    return state


def read_solverstate(path_or_bytes) -> SolverState:
    """Read a binary ``.solverstate`` (BINARYPROTO snapshot format).

    Returns a :class:`SolverState` with ``iter``, ``learned_net``,
    ``history`` (numpy arrays in Caffe shape) and ``current_step`` (0 when
    absent, its proto default). Raises :class:`CaffeModelFormatError` on a
    truncated or corrupt file.
    """
    data, source = _read_bytes(path_or_bytes)
    return decode_solverstate(data, source)


def read_solverstate_iter(path) -> int:
    """The ``iter`` of a binary ``.solverstate`` file without reading its history: the file is mapped and only
    its top-level fields' tags (and ``iter`` itself) are read, so a snapshot of hundreds of MB costs a few pages.
    0 (the proto default) when the field is absent, the last value when it repeats (protobuf's rule). Raises
    :class:`CaffeModelFormatError` where :func:`read_solverstate` would on those fields."""
    path = os.fspath(path)
    with open(path, "rb") as handle:
        if os.fstat(handle.fileno()).st_size == 0:  # an empty message (mmap cannot map nothing)
            return 0
        with mmap.mmap(handle.fileno(), 0, access=mmap.ACCESS_READ) as data:
            reader = Reader(data, str(path), CaffeModelFormatError)
            iteration = 0
            for item in reader.fields(0, len(data), "SolverState", _STATE_FIELDS):
                if item.number == 1:
                    iteration = reader.int32(item, "SolverState iter")
            return iteration


# --------------------------------------------------------------------------
# Message encoders
# --------------------------------------------------------------------------

def _is_torch_tensor(value) -> bool:
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(value, torch.Tensor)


def _as_array(blob, what: str) -> np.ndarray:
    if _is_torch_tensor(blob):
        import torch
        tensor = blob.detach()
        if tensor.is_complex():
            raise TypeError(f"{what}: complex tensors cannot be Caffe blobs")
        if tensor.dtype not in (torch.float32, torch.float64):
            tensor = tensor.to(torch.float32)
        array = tensor.cpu().numpy()
    else:
        array = np.asarray(blob)
    if array.dtype.kind not in "fiub":
        raise TypeError(f"{what}: a Caffe blob needs real numbers, got an "
                        f"array of dtype {array.dtype}")
    return array


def _encode_blob(blob, diff=None, *, double: bool = False, what: str = "blob") -> bytes:
    """A BlobProto: values (and diff) as packed float32 ``data`` / ``diff`` (5, 6), or float64
    ``double_data`` / ``double_diff`` (8, 9), and ``shape`` (7) unless 0-d."""
    array = _as_array(blob, what)
    dtype = "<f8" if double else "<f4"
    values = np.ascontiguousarray(array, dtype=dtype).tobytes()
    diff_values = b""
    if diff is not None:
        diff_array = _as_array(diff, what + " diff")
        if diff_array.shape != array.shape:
            raise ValueError(f"{what}: diff shape {diff_array.shape} differs from "
                             f"data shape {array.shape}")
        diff_values = np.ascontiguousarray(diff_array, dtype=dtype).tobytes()
    data_number, diff_number = (8, 9) if double else (5, 6)
    message = MessageWriter()
    if values:
        message.add_length_delimited(data_number, values)
    if diff_values:
        message.add_length_delimited(diff_number, diff_values)
    if array.ndim:
        message.add_length_delimited(7, length_delimited_field(1, packed_varints(array.shape)))
    return message.to_bytes()


def _encode_layer(layer: CaffeLayer, index: int, *, write_diff: bool,
                  double: bool) -> bytes:
    what = f"layer #{index} {getattr(layer, 'name', '?')!r}"
    message = MessageWriter()
    if layer.name:  # an empty name is left out, as Caffe writes a layer whose name was never set
        message.add_string(1, layer.name, what + " name")
    if layer.type:
        message.add_string(2, layer.type, what + " type")
    for bottom in layer.bottoms:
        message.add_string(3, bottom, what + " bottom")
    for top in layer.tops:
        message.add_string(4, top, what + " top")
    diffs = list(layer.diffs) if write_diff else []
    for i, blob in enumerate(layer.blobs):
        diff = diffs[i] if i < len(diffs) else None
        message.add_length_delimited(7, _encode_blob(blob, diff, double=double, what=f"{what} blob {i}"))
    if layer.phase is not None:
        message.add_varint(_LAYER_PHASE, layer.phase)
    if not layer.legacy:
        for number, encoded in layer.unknown_fields:
            message.add_encoded(number, encoded)
    return length_delimited_field(100, message.to_bytes())


def _coerce_layers(layers) -> list[CaffeLayer]:
    if isinstance(layers, CaffeModel):
        return list(layers.layers)
    if isinstance(layers, Mapping):
        items = list(layers.items())
    else:
        items = list(layers)
    out = []
    for item in items:
        if isinstance(item, CaffeLayer):
            out.append(item)
            continue
        if isinstance(item, tuple) and len(item) == 2 and isinstance(item[1], CaffeLayer):
            out.append(item[1])
            continue
        if isinstance(item, tuple) and len(item) in (2, 3):
            name, type_, blobs = (item[0], "", item[1]) if len(item) == 2 else item
            if isinstance(blobs, np.ndarray) or _is_torch_tensor(blobs):
                raise TypeError(f"layer {name!r}: give its blobs as a list of "
                                "arrays, not one array (list() would split it)")
            out.append(CaffeLayer(name=name, type=type_, blobs=list(blobs)))
        else:
            raise TypeError("layers must be a CaffeModel, CaffeLayer objects, a "
                            "{name: blobs} mapping or (name, blobs) / "
                            f"(name, type, blobs) tuples; got {item!r:.80}")
    return out


def _iter_net_chunks(layers, name, write_diff, double) -> Iterator[bytes]:
    model = layers if isinstance(layers, CaffeModel) else None
    layer_list = _coerce_layers(layers)
    if name is None and model is not None:
        name = model.name
    extra = list(model.unknown_fields) if model is not None else []
    head = MessageWriter()  # the fields before the layers (100) ...
    if name is not None:
        head.add_string(1, name, "net name")
    for number, encoded in extra:
        if number < 100:
            head.add_encoded(number, encoded)
    yield head.to_bytes()
    for i, layer in enumerate(layer_list):
        yield _encode_layer(layer, i, write_diff=write_diff, double=double)
    yield b"".join(encoded for number, encoded in extra if number >= 100)  # ... and after them


def encode_caffemodel(layers, name: str | None = None, *,
                      write_diff: bool = False, double: bool = False) -> bytes:
    """The bytes :func:`write_caffemodel` would write."""
    return b"".join(caffemodel_chunks(layers, name, write_diff=write_diff, double=double))


def caffemodel_chunks(layers, name: str | None = None, *,
                      write_diff: bool = False, double: bool = False) -> Iterator[bytes]:
    """The bytes :func:`write_caffemodel` would write, in pieces of at most a layer each (for writing a large
    model without holding it twice)."""
    return _iter_net_chunks(layers, name, write_diff, double)


def write_caffemodel(path, layers, name: str | None = None, *,
                     write_diff: bool = False, double: bool = False) -> None:
    """Write a ``.caffemodel`` that Caffe's ``Net::CopyTrainedLayersFrom``
    (pycaffe ``net.copy_from`` / ``caffe.Net(proto, weights, phase)``) loads.

    ``layers`` is a :class:`CaffeModel` (its name and opaque fields are kept),
    an iterable of :class:`CaffeLayer`, a ``{layer name: [blobs]}`` mapping,
    or ``(name, blobs)`` / ``(name, type, blobs)`` tuples. Blobs are numpy
    arrays or torch tensors, written in their own shape. ``name`` is the net
    name (omitted when ``None`` and not taken from a model).

    Output: a ``NetParameter`` with one ``layer`` (field 100) per layer,
    holding name and type (each when non-empty), bottoms, tops, blobs (``shape`` +
    packed ``data``), phase (when set) and any opaque fields, in field-number
    order like C++ protobuf. Values are written as float32 (float64 input is
    rounded to float32, as a float Caffe net holds it) unless ``double`` is
    true (``double_data``). Diffs are written only with ``write_diff``.
    Legacy (V1) layers are written as ``layer`` entries without their
    V1-numbered extra fields.

    The file is written to a temporary file in the same folder and moved into
    place with ``os.replace``: on any error the old file is left untouched
    and the temporary file removed.
    """
    write_atomically(path, _iter_net_chunks(layers, name, write_diff, double))


def encode_solverstate(state: SolverState, *, double: bool = False) -> bytes:
    """The bytes :func:`write_solverstate` would write."""
    message = MessageWriter()
    message.add_varint(1, state.iter)
    message.add_string(2, state.learned_net, "learned_net")
    for i, history in enumerate(state.history):
        message.add_length_delimited(3, _encode_blob(history, double=double, what=f"history blob {i}"))
    message.add_varint(4, state.current_step)
    for number, encoded in state.unknown_fields:
        message.add_encoded(number, encoded)
    return message.to_bytes()


def write_solverstate(path, state: SolverState, *, double: bool = False) -> None:
    """Write a binary ``.solverstate`` as ``SGDSolver::SnapshotSolverStateToBinaryProto``
    does: ``iter``, ``learned_net``, the ``history`` blobs (numpy arrays or
    torch tensors; float32 ``data`` unless ``double``) and ``current_step``,
    all always present. Written atomically like :func:`write_caffemodel`.
    """
    write_atomically(path, encode_solverstate(state, double=double))


# --------------------------------------------------------------------------
# Tensors
# --------------------------------------------------------------------------

def tensor_to_blob(tensor, dtype=np.float32) -> np.ndarray:
    """A torch tensor (or array-like) as a C-contiguous numpy blob of
    ``dtype`` (float32 by default, what a float Caffe net holds); the data is
    copied, detached and moved to the CPU."""
    array = _as_array(tensor, "tensor")
    return np.array(array, dtype=dtype, order="C", copy=True)
