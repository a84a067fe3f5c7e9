"""Read and write Caffe's binary weight (``.caffemodel``) and solver-state
(``.solverstate``) files without the ``protobuf`` package.

The files are protocol-buffer messages from ``caffe.proto`` (``NetParameter``
and ``SolverState``). This module holds a small reader/writer of the protobuf
wire format (varint, 64-bit, length-delimited, 32-bit and the deprecated
groups; packed and unpacked repeated fields) and the few Caffe messages the
weights and the solver state need:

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
:func:`read_solverstate`, :func:`write_solverstate`,
:func:`load_weights_by_layer_name`, and the tensor helpers
:func:`tensor_to_blob`, :func:`blob_to_tensor`, :func:`layer_from_tensors`.
"""
from __future__ import annotations

import math
import os
import sys
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from msfnet_caffe.atomic import write_atomically

__all__ = [
    "PHASE_TEST",
    "PHASE_TRAIN",
    "CaffeLayer",
    "CaffeModel",
    "CaffeModelFormatError",
    "CaffeWeightsError",
    "SolverState",
    "blob_to_tensor",
    "decode_caffemodel",
    "decode_solverstate",
    "encode_caffemodel",
    "encode_solverstate",
    "layer_from_tensors",
    "load_weights_by_layer_name",
    "read_caffemodel",
    "read_solverstate",
    "tensor_to_blob",
    "write_caffemodel",
    "write_solverstate",
]

PHASE_TRAIN = 0
PHASE_TEST = 1

# Wire types.
WT_VARINT = 0
WT_I64 = 1
WT_LEN = 2
WT_SGROUP = 3
WT_EGROUP = 4
WT_I32 = 5
_WT_NAMES = {0: "varint", 1: "64-bit", 2: "length-delimited", 3: "start-group",
             4: "end-group", 5: "32-bit"}

_U64 = (1 << 64) - 1
_MAX_GROUP_DEPTH = 64

# V1LayerParameter.LayerType -> layer type string (upgrade_proto.cpp,
# UpgradeV1LayerType).
V1_LAYER_TYPES = {
    0: "", 35: "AbsVal", 1: "Accuracy", 30: "ArgMax", 2: "BNLL", 3: "Concat",
    37: "ContrastiveLoss", 4: "Convolution", 5: "Data", 39: "Deconvolution",
    6: "Dropout", 32: "DummyData", 7: "EuclideanLoss", 25: "Eltwise", 38: "Exp",
    8: "Flatten", 9: "HDF5Data", 10: "HDF5Output", 28: "HingeLoss",
    11: "Im2col", 12: "ImageData", 13: "InfogainLoss", 14: "InnerProduct",
    15: "LRN", 29: "MemoryData", 16: "MultinomialLogisticLoss", 34: "MVN",
    17: "Pooling", 26: "Power", 18: "ReLU", 19: "Sigmoid",
    27: "SigmoidCrossEntropyLoss", 36: "Silence", 20: "Softmax",
    21: "SoftmaxWithLoss", 22: "Split", 33: "Slice", 23: "TanH",
    24: "WindowData", 31: "Threshold",
}

# V0LayerParameter.type strings -> layer type string (UpgradeV0LayerType).
V0_LAYER_TYPES = {
    "accuracy": "Accuracy", "bnll": "BNLL", "concat": "Concat",
    "conv": "Convolution", "data": "Data", "dropout": "Dropout",
    "euclidean_loss": "EuclideanLoss", "flatten": "Flatten",
    "hdf5_data": "HDF5Data", "hdf5_output": "HDF5Output", "im2col": "Im2col",
    "images": "ImageData", "infogain_loss": "InfogainLoss",
    "innerproduct": "InnerProduct", "lrn": "LRN",
    "multinomial_logistic_loss": "MultinomialLogisticLoss", "pool": "Pooling",
    "relu": "ReLU", "sigmoid": "Sigmoid", "softmax": "Softmax",
    "softmax_loss": "SoftmaxWithLoss", "split": "Split", "tanh": "TanH",
    "window_data": "WindowData",
}


# --------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------

class CaffeModelFormatError(ValueError):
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


class CaffeWeightsError(ValueError):
    """The weights in a file do not fit what a net expects (missing layer,
    wrong number of blobs, wrong blob shape)."""


# --------------------------------------------------------------------------
# Data classes
# --------------------------------------------------------------------------

@dataclass
class CaffeLayer:
    """One layer of a ``NetParameter``.

    ``blobs`` are numpy arrays in Caffe's shape (float32 from ``data``,
    float64 from ``double_data``). ``diffs`` runs parallel to ``blobs``
    (``None`` where the file has no diff; may be shorter or empty for layers
    built by hand). ``phase`` is Caffe's ``Phase`` enum (0 TRAIN, 1 TEST) or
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
    phase: int | None = None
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
    by v for every parameter) and ``current_step`` (multistep position)."""

    iter: int = 0
    learned_net: str = ""
    history: list[np.ndarray] = field(default_factory=list)
    current_step: int = 0
    unknown_fields: list[tuple[int, bytes]] = field(default_factory=list)
    source: str = "<bytes>"


# --------------------------------------------------------------------------
# Wire-format reader
# --------------------------------------------------------------------------

def _signed64(v: int) -> int:
    return v - (1 << 64) if v >= (1 << 63) else v


def _int32(v: int) -> int:
    v &= 0xFFFFFFFF
    return v - (1 << 32) if v >= (1 << 31) else v


def _field_desc(what: str, number: int, names) -> str:
    name = names.get(number) if names else None
    return f"{what} field {name!r} ({number})" if name else f"{what} field {number}"


# Field names of the decoded messages, for error messages.
_NET_FIELDS = {1: "name", 2: "layers", 100: "layer"}
_LAYER_FIELDS = {1: "name", 2: "type", 3: "bottom", 4: "top", 7: "blobs", 10: "phase"}
_V1_FIELDS = {1: "layer", 2: "bottom", 3: "top", 4: "name", 5: "type", 6: "blobs"}
_V0_FIELDS = {1: "name", 2: "type", 50: "blobs"}
_BLOB_FIELDS = {1: "num", 2: "channels", 3: "height", 4: "width", 5: "data",
                6: "diff", 7: "shape", 8: "double_data", 9: "double_diff"}
_SHAPE_FIELDS = {1: "dim"}
_STATE_FIELDS = {1: "iter", 2: "learned_net", 3: "history", 4: "current_step"}


class _Field:
    __slots__ = ("end", "number", "offset", "start", "value", "wt")

    def __init__(self, number, wt, offset, start, end, value):
        self.number = number  # field number
        self.wt = wt          # wire type
        self.offset = offset  # offset of the tag
        self.start = start    # first byte of the value (payload for LEN)
        self.end = end        # one past the value
        self.value = value    # the integer, for varints


class _Reader:
    """Walks the fields of messages inside one buffer; all offsets are
    absolute offsets into the buffer, so error messages point into the file."""

    def __init__(self, data: bytes, source: str):
        self.data = data
        self.source = source

    def error(self, offset: int, what: str, detail: str) -> CaffeModelFormatError:
        return CaffeModelFormatError(self.source, offset, what, detail)

    def varint(self, pos: int, end: int, what: str) -> tuple[int, int]:
        data = self.data
        start = pos
        result = 0
        shift = 0
        while True:
            if pos >= end:
                raise self.error(start, what, "truncated varint: the data ends "
                                 "(file truncated?)" if end == len(data) else
                                 "truncated varint: its enclosing message ends")
            b = data[pos]
            pos += 1
            result |= (b & 0x7F) << shift
            if not b & 0x80:
                return result & _U64, pos
            shift += 7
            if shift >= 70:
                raise self.error(start, what, "varint longer than 10 bytes")

    def _skip_group(self, pos: int, end: int, number: int, what: str,
                    depth: int) -> int:
        if depth > _MAX_GROUP_DEPTH:
            raise self.error(pos, what, "groups nested too deeply")
        while True:
            if pos >= end:
                raise self.error(pos, what, f"unterminated group {number}")
            tag_off = pos
            tag, pos = self.varint(pos, end, what + " (field tag)")
            n, wt = tag >> 3, tag & 7
            if wt == WT_EGROUP:
                if n != number:
                    raise self.error(tag_off, what,
                                     f"end-group {n} does not close group {number}")
                return pos
            pos = self._skip_value(pos, end, n, wt, tag_off, what, depth)

    def _past_end(self, needed: int, pos: int, end: int) -> str:
        where = ("the data (file truncated?)" if end == len(self.data)
                 else "its enclosing message")
        return f"needs {needed} bytes but only {end - pos} are left in {where}"

    def _skip_value(self, pos, end, n, wt, tag_off, what, depth, names=None) -> int:
        if n == 0:
            raise self.error(tag_off, what, "field number 0")
        desc = _field_desc(what, n, names)
        if wt == WT_VARINT:
            return self.varint(pos, end, desc)[1]
        if wt == WT_I64 or wt == WT_I32:
            size = 8 if wt == WT_I64 else 4
            if pos + size > end:
                raise self.error(tag_off, desc, f"truncated {size}-byte value: "
                                 + self._past_end(size, pos, end))
            return pos + size
        if wt == WT_LEN:
            length, pos = self.varint(pos, end, "length of " + desc)
            if pos + length > end:
                raise self.error(tag_off, desc, f"length {length} runs past the end: "
                                 + self._past_end(length, pos, end))
            return pos + length
        if wt == WT_SGROUP:
            return self._skip_group(pos, end, n, what, depth + 1)
        if wt == WT_EGROUP:
            raise self.error(tag_off, what, f"unexpected end-group for field {n}")
        raise self.error(tag_off, what, f"invalid wire type {wt} (field {n})")

    def fields(self, start: int, end: int, what, names=None) -> Iterator[_Field]:
        """The fields of the message occupying ``data[start:end]``. ``what``
        names the message in errors: a str, or a one-element list whose
        content the caller may update while iterating (e.g. once the layer
        name is known). ``names`` maps field numbers to names for errors."""
        label = what
        pos = start
        while pos < end:
            if isinstance(label, list):
                what = label[0]
            tag_off = pos
            tag, pos = self.varint(pos, end, what + " (field tag)")
            n, wt = tag >> 3, tag & 7
            if wt == WT_VARINT:
                if n == 0:
                    raise self.error(tag_off, what, "field number 0")
                value, new = self.varint(pos, end, _field_desc(what, n, names))
                yield _Field(n, wt, tag_off, pos, new, value)
                pos = new
            elif wt == WT_LEN:
                if n == 0:
                    raise self.error(tag_off, what, "field number 0")
                desc = _field_desc(what, n, names)
                length, vstart = self.varint(pos, end, "length of " + desc)
                vend = vstart + length
                if vend > end:
                    raise self.error(tag_off, desc, f"length {length} runs past the end: "
                                     + self._past_end(length, vstart, end))
                yield _Field(n, wt, tag_off, vstart, vend, None)
                pos = vend
            else:
                new = self._skip_value(pos, end, n, wt, tag_off, what, 0, names)
                yield _Field(n, wt, tag_off, pos, new, None)
                pos = new

    # ---- typed accessors ----------------------------------------------

    def expect(self, f: _Field, wt: int, what: str) -> None:
        if f.wt != wt:
            raise self.error(f.offset, what,
                             f"field {f.number} has wire type "
                             f"{_WT_NAMES.get(f.wt, f.wt)}, expected {_WT_NAMES[wt]}")

    def string(self, f: _Field, what: str) -> str:
        self.expect(f, WT_LEN, what)
        return bytes(self.data[f.start:f.end]).decode("utf-8", "surrogateescape")

    def raw(self, f: _Field) -> bytes:
        return bytes(self.data[f.offset:f.end])

    def int_field(self, f: _Field, what: str) -> int:
        self.expect(f, WT_VARINT, what)
        return _signed64(f.value)

    def packed_varints(self, f: _Field, what: str) -> list[int]:
        """A repeated int64 given packed (LEN) or as one unpacked varint."""
        if f.wt == WT_VARINT:
            return [_signed64(f.value)]
        self.expect(f, WT_LEN, what)
        out = []
        pos = f.start
        while pos < f.end:
            v, pos = self.varint(pos, f.end, what)
            out.append(_signed64(v))
        return out

    def packed_reals(self, f: _Field, size: int, what: str) -> np.ndarray:
        """A repeated float (size 4) or double (size 8), packed or one
        unpacked element; returns a (read-only) little-endian view."""
        dtype = "<f4" if size == 4 else "<f8"
        unpacked_wt = WT_I32 if size == 4 else WT_I64
        if f.wt == unpacked_wt:
            return np.frombuffer(self.data, dtype=dtype, count=1, offset=f.start)
        if f.wt != WT_LEN:
            raise self.error(f.offset, what,
                             f"field {f.number} has wire type "
                             f"{_WT_NAMES.get(f.wt, f.wt)}, expected packed "
                             f"(length-delimited) or {_WT_NAMES[unpacked_wt]}")
        nbytes = f.end - f.start
        if nbytes % size:
            raise self.error(f.offset, what,
                             f"packed {'float' if size == 4 else 'double'} field "
                             f"{f.number} has {nbytes} bytes, not a multiple of {size}")
        return np.frombuffer(self.data, dtype=dtype, count=nbytes // size,
                             offset=f.start)


# --------------------------------------------------------------------------
# Message decoders
# --------------------------------------------------------------------------

class _RawBlob:
    __slots__ = ("data", "ddata", "ddiff", "diff", "dims", "legacy", "offset")

    def __init__(self, offset):
        self.offset = offset
        self.dims: list[int] | None = None
        self.legacy: dict[int, int] = {}
        self.data: list[np.ndarray] = []
        self.diff: list[np.ndarray] = []
        self.ddata: list[np.ndarray] = []
        self.ddiff: list[np.ndarray] = []


def _decode_blob_shape(r: _Reader, f: _Field, what: str) -> list[int]:
    r.expect(f, WT_LEN, what)
    dims: list[int] = []
    for g in r.fields(f.start, f.end, what, _SHAPE_FIELDS):
        if g.number == 1:
            dims.extend(r.packed_varints(g, what + " dim"))
    return dims


def _decode_blob(r: _Reader, f: _Field, what: str) -> _RawBlob:
    r.expect(f, WT_LEN, what)
    b = _RawBlob(f.offset)
    for g in r.fields(f.start, f.end, what, _BLOB_FIELDS):
        n = g.number
        if n == 5:
            b.data.append(r.packed_reals(g, 4, what + " data"))
        elif n == 6:
            b.diff.append(r.packed_reals(g, 4, what + " diff"))
        elif n == 8:
            b.ddata.append(r.packed_reals(g, 8, what + " double_data"))
        elif n == 9:
            b.ddiff.append(r.packed_reals(g, 8, what + " double_diff"))
        elif n == 7:
            # An optional message given twice merges (dims append).
            dims = _decode_blob_shape(r, g, what + " shape")
            b.dims = (b.dims or []) + dims
        elif n in (1, 2, 3, 4):
            b.legacy[n] = _int32(r.int_field(g, what + " legacy dims"))
        # other fields: BlobProto has none in caffe.proto; ignore
    return b


def _join(chunks: list[np.ndarray], dtype) -> np.ndarray:
    if not chunks:
        return np.zeros(0, dtype=dtype)
    if len(chunks) == 1:
        return chunks[0].astype(dtype)  # native byte order, owned, writable
    return np.concatenate(chunks).astype(dtype, copy=False)


def _finish_blob(r: _Reader, b: _RawBlob, what: str
                 ) -> tuple[np.ndarray, np.ndarray | None, bool]:
    """Array, diff and legacy-dims flag of a blob, as Blob::FromProto does."""
    legacy = bool(b.legacy)
    if legacy:
        shape = tuple(b.legacy.get(i, 0) for i in (1, 2, 3, 4))
    else:
        shape = tuple(b.dims or ())
    if any(d < 0 for d in shape):
        raise r.error(b.offset, what, f"negative dimension in shape {list(shape)}")
    count = math.prod(shape)

    def values_of(doubles, floats, name: str) -> np.ndarray:
        # double_<name> wins over <name>, as Caffe's FromProto reads it.
        values, field_name = (_join(doubles, np.float64), f"double_{name}") if doubles else \
            (_join(floats, np.float32), name)
        if values.size != count:
            raise r.error(b.offset, what,
                          f"shape {list(shape)}{' (legacy num/channels/height/width)' if legacy else ''}"
                          f" holds {count} values but {field_name} has {values.size}")
        return values.reshape(shape)

    values = values_of(b.ddata, b.data, "data")
    diff = values_of(b.ddiff, b.diff, "diff") if (b.ddiff or b.diff) else None
    return values, diff, legacy


def _finish_blobs(r: _Reader, raws: list[_RawBlob], layer: CaffeLayer,
                  index: int) -> None:
    for i, raw in enumerate(raws):
        what = f"layer #{index} {layer.name!r} blob {i}"
        arr, diff, legacy = _finish_blob(r, raw, what)
        layer.blobs.append(arr)
        layer.diffs.append(diff)
        layer.blob_legacy_dims.append(legacy)


def _decode_layer(r: _Reader, f: _Field, index: int) -> CaffeLayer:
    what = f"layer #{index}"
    r.expect(f, WT_LEN, what)
    layer = CaffeLayer(name="")
    raws: list[_RawBlob] = []
    ctx = [what]
    for g in r.fields(f.start, f.end, ctx, _LAYER_FIELDS):
        n = g.number
        if n == 1:
            layer.name = r.string(g, what + " name")
            what = ctx[0] = f"layer #{index} {layer.name!r}"
        elif n == 2:
            layer.type = r.string(g, what + " type")
        elif n == 3:
            layer.bottoms.append(r.string(g, what + " bottom"))
        elif n == 4:
            layer.tops.append(r.string(g, what + " top"))
        elif n == 7:
            raws.append(_decode_blob(r, g, what + f" blob {len(raws)}"))
        elif n == 10:
            layer.phase = _int32(r.int_field(g, what + " phase"))
        else:
            layer.unknown_fields.append((n, r.raw(g)))
    _finish_blobs(r, raws, layer, index)
    return layer


def _decode_v1_layer(r: _Reader, f: _Field, index: int) -> CaffeLayer:
    what = f"legacy V1 layer #{index}"
    r.expect(f, WT_LEN, what)
    layer = CaffeLayer(name="", legacy=True)
    raws: list[_RawBlob] = []
    v0_name = v0_type = None
    v0_raws: list[_RawBlob] = []
    ctx = [what]
    for g in r.fields(f.start, f.end, ctx, _V1_FIELDS):
        n = g.number
        if n == 4:
            layer.name = r.string(g, what + " name")
            what = ctx[0] = f"legacy V1 layer #{index} {layer.name!r}"
        elif n == 5:
            code = _int32(r.int_field(g, what + " type"))
            layer.type = V1_LAYER_TYPES.get(code, f"V1LayerType({code})")
        elif n == 2:
            layer.bottoms.append(r.string(g, what + " bottom"))
        elif n == 3:
            layer.tops.append(r.string(g, what + " top"))
        elif n == 6:
            raws.append(_decode_blob(r, g, what + f" blob {len(raws)}"))
        elif n == 1:  # V0LayerParameter
            v0what = what + " (V0 layer)"
            r.expect(g, WT_LEN, v0what)
            for h in r.fields(g.start, g.end, v0what, _V0_FIELDS):
                if h.number == 1:
                    v0_name = r.string(h, v0what + " name")
                elif h.number == 2:
                    v0_type = r.string(h, v0what + " type")
                elif h.number == 50:
                    v0_raws.append(_decode_blob(r, h, v0what + f" blob {len(v0_raws)}"))
    if v0_name is not None and not layer.name:
        layer.name = v0_name
    if v0_type is not None and not layer.type:
        layer.type = V0_LAYER_TYPES.get(v0_type, v0_type)
    _finish_blobs(r, raws + v0_raws, layer, index)
    return layer


def _read_bytes(path_or_bytes) -> tuple[bytes, str]:
    if isinstance(path_or_bytes, (bytes, bytearray, memoryview)):
        return bytes(path_or_bytes), "<bytes>"
    path = os.fspath(path_or_bytes)
    with open(path, "rb") as fh:
        return fh.read(), str(path)


def decode_caffemodel(data: bytes, source: str = "<bytes>") -> CaffeModel:
    """Decode the bytes of a ``NetParameter`` (see :func:`read_caffemodel`)."""
    r = _Reader(bytes(data), source)
    model = CaffeModel(name=None, layers=[], source=source)
    what = "NetParameter"
    first_new = first_old = None
    for f in r.fields(0, len(r.data), what, _NET_FIELDS):
        n = f.number
        if n == 100:
            if first_new is None:
                first_new = f.offset
            model.layers.append(_decode_layer(r, f, len(model.layers)))
        elif n == 2:
            if first_old is None:
                first_old = f.offset
            model.layers.append(_decode_v1_layer(r, f, len(model.layers)))
        elif n == 1:
            model.name = r.string(f, what + " name")
        else:
            model.unknown_fields.append((n, r.raw(f)))
    if first_new is not None and first_old is not None:
        raise r.error(max(first_new, first_old), what,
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
    r = _Reader(bytes(data), source)
    state = SolverState(source=source)
    raws: list[_RawBlob] = []
    what = "SolverState"
    for f in r.fields(0, len(r.data), what, _STATE_FIELDS):
        n = f.number
        if n == 1:
            state.iter = _int32(r.int_field(f, what + " iter"))
        elif n == 2:
            state.learned_net = r.string(f, what + " learned_net")
        elif n == 3:
            raws.append(_decode_blob(r, f, f"{what} history blob {len(raws)}"))
        elif n == 4:
            state.current_step = _int32(r.int_field(f, what + " current_step"))
        else:
            state.unknown_fields.append((n, r.raw(f)))
    for i, raw in enumerate(raws):
        arr, _, _ = _finish_blob(r, raw, f"{what} history blob {i}")
        state.history.append(arr)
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


# --------------------------------------------------------------------------
# Wire-format writer
# --------------------------------------------------------------------------

def _varint(v: int) -> bytes:
    v &= _U64  # negative ints: 64-bit two's complement, 10 bytes
    out = bytearray()
    while v >= 0x80:
        out.append((v & 0x7F) | 0x80)
        v >>= 7
    out.append(v)
    return bytes(out)


def _tag(number: int, wt: int) -> bytes:
    return _varint((number << 3) | wt)


def _len_field(number: int, payload: bytes) -> bytes:
    return _tag(number, WT_LEN) + _varint(len(payload)) + payload


def _int_field(number: int, value: int) -> bytes:
    return _tag(number, WT_VARINT) + _varint(int(value))


def _str_field(number: int, value: str, what: str) -> bytes:
    if not isinstance(value, str):
        raise TypeError(f"{what} must be a str, got {type(value).__name__}")
    return _len_field(number, value.encode("utf-8", "surrogateescape"))


def _is_torch_tensor(x) -> bool:
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(x, torch.Tensor)


def _as_array(x, what: str) -> np.ndarray:
    if _is_torch_tensor(x):
        import torch
        t = x.detach()
        if t.is_complex():
            raise TypeError(f"{what}: complex tensors cannot be Caffe blobs")
        if t.dtype not in (torch.float32, torch.float64):
            t = t.to(torch.float32)
        arr = t.cpu().numpy()
    else:
        arr = np.asarray(x)
    if arr.dtype.kind not in "fiub":
        raise TypeError(f"{what}: a Caffe blob needs real numbers, got an "
                        f"array of dtype {arr.dtype}")
    return arr


def _encode_blob(x, diff=None, *, double: bool = False, what: str = "blob") -> bytes:
    arr = _as_array(x, what)
    dtype = "<f8" if double else "<f4"
    parts = []
    values = np.ascontiguousarray(arr, dtype=dtype).tobytes()
    dvalues = b""
    if diff is not None:
        darr = _as_array(diff, what + " diff")
        if darr.shape != arr.shape:
            raise ValueError(f"{what}: diff shape {darr.shape} differs from "
                             f"data shape {arr.shape}")
        dvalues = np.ascontiguousarray(darr, dtype=dtype).tobytes()
    if not double:
        if values:
            parts.append(_len_field(5, values))
        if dvalues:
            parts.append(_len_field(6, dvalues))
    if arr.ndim:
        dims = b"".join(_varint(int(d)) for d in arr.shape)
        parts.append(_len_field(7, _len_field(1, dims)))
    if double:
        if values:
            parts.append(_len_field(8, values))
        if dvalues:
            parts.append(_len_field(9, dvalues))
    return b"".join(parts)


def _encode_layer(layer: CaffeLayer, index: int, *, write_diff: bool,
                  double: bool) -> bytes:
    what = f"layer #{index} {getattr(layer, 'name', '?')!r}"
    fields: list[tuple[int, bytes]] = []
    fields.append((1, _str_field(1, layer.name, what + " name")))
    if layer.type:
        fields.append((2, _str_field(2, layer.type, what + " type")))
    for b in layer.bottoms:
        fields.append((3, _str_field(3, b, what + " bottom")))
    for t in layer.tops:
        fields.append((4, _str_field(4, t, what + " top")))
    diffs = list(layer.diffs) if write_diff else []
    for i, blob in enumerate(layer.blobs):
        diff = diffs[i] if i < len(diffs) else None
        fields.append((7, _len_field(7, _encode_blob(
            blob, diff, double=double, what=f"{what} blob {i}"))))
    if layer.phase is not None:
        fields.append((10, _int_field(10, layer.phase)))
    if not layer.legacy:
        fields.extend((n, raw) for n, raw in layer.unknown_fields)
    fields.sort(key=lambda item: item[0])  # stable: keeps repeated order
    return _len_field(100, b"".join(raw for _, raw in fields))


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
    head = [(1, _str_field(1, name, "net name"))] if name is not None else []
    head += [(n, raw) for n, raw in extra if n < 100]
    head.sort(key=lambda item: item[0])
    yield b"".join(raw for _, raw in head)
    for i, layer in enumerate(layer_list):
        yield _encode_layer(layer, i, write_diff=write_diff, double=double)
    yield b"".join(raw for n, raw in extra if n >= 100)


def encode_caffemodel(layers, name: str | None = None, *,
                      write_diff: bool = False, double: bool = False) -> bytes:
    """The bytes :func:`write_caffemodel` would write."""
    return b"".join(_iter_net_chunks(layers, name, write_diff, double))


def _atomic_write(path, chunks: Iterable[bytes]) -> None:
    write_atomically(path, chunks)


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
    holding name, type (when non-empty), bottoms, tops, blobs (``shape`` +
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
    _atomic_write(path, _iter_net_chunks(layers, name, write_diff, double))


def encode_solverstate(state: SolverState, *, double: bool = False) -> bytes:
    """The bytes :func:`write_solverstate` would write."""
    fields: list[tuple[int, bytes]] = [
        (1, _int_field(1, state.iter)),
        (2, _str_field(2, state.learned_net, "learned_net")),
    ]
    for i, h in enumerate(state.history):
        fields.append((3, _len_field(3, _encode_blob(
            h, double=double, what=f"history blob {i}"))))
    fields.append((4, _int_field(4, state.current_step)))
    fields.extend(state.unknown_fields)
    fields.sort(key=lambda item: item[0])
    return b"".join(raw for _, raw in fields)


def write_solverstate(path, state: SolverState, *, double: bool = False) -> None:
    """Write a binary ``.solverstate`` as ``SGDSolver::SnapshotSolverStateToBinaryProto``
    does: ``iter``, ``learned_net``, the ``history`` blobs (numpy arrays or
    torch tensors; float32 ``data`` unless ``double``) and ``current_step``,
    all always present. Written atomically like :func:`write_caffemodel`.
    """
    _atomic_write(path, [encode_solverstate(state, double=double)])


# --------------------------------------------------------------------------
# Checked loading and tensor helpers
# --------------------------------------------------------------------------

def _legacy_shape_matches(expected: tuple[int, ...], found: tuple[int, ...]) -> bool:
    """Blob::ShapeEquals for a proto with legacy dims: the blob's shape, left
    padded with 1s to 4 axes, must equal (num, channels, height, width)."""
    return len(expected) <= 4 and (1,) * (4 - len(expected)) + expected == found


def load_weights_by_layer_name(model, expected: Mapping[str, Sequence[Sequence[int]]],
                               *, allow_missing: bool = False, dtype=None
                               ) -> dict[str, list[np.ndarray]]:
    """Check and fetch the weights a net expects, matching layers by name as
    ``Net::CopyTrainedLayersFrom`` does.

    ``model`` is a :class:`CaffeModel`, a path or bytes. ``expected`` maps
    each layer name to the Caffe shapes of its blobs, in order. Returns
    ``{layer name: [arrays]}`` (keys in ``expected`` order; ``dtype`` casts
    the arrays). Layers of the file that are not in ``expected`` are ignored,
    as Caffe ignores them. A blob stored with the legacy
    num/channels/height/width is accepted where Caffe accepts it (the
    expected shape left-padded with 1s) and reshaped to the expected shape.
    If a name appears several times in the file every occurrence is checked
    and the last one is used (Caffe copies each in turn).

    Raises :class:`CaffeWeightsError` naming the layer when it is missing
    (unless ``allow_missing``, which leaves it out of the result), when its
    number of blobs differs, or when a blob's shape differs (with the blob
    index, the expected and the found shape).
    """
    if not isinstance(model, CaffeModel):
        model = read_caffemodel(model)
    wanted = {name: [tuple(int(d) for d in shape) for shape in shapes]
              for name, shapes in expected.items()}
    found: dict[str, list[np.ndarray]] = {}
    for layer in model.layers:
        shapes = wanted.get(layer.name)
        if shapes is None:
            continue
        if len(layer.blobs) != len(shapes):
            raise CaffeWeightsError(
                f"{model.source}: layer {layer.name!r} has {len(layer.blobs)} "
                f"blob(s) in the weights file, the net expects {len(shapes)} "
                f"(expected shapes {[list(s) for s in shapes]}, found "
                f"{[list(b.shape) for b in layer.blobs]})")
        arrays = []
        for i, (blob, shape) in enumerate(zip(layer.blobs, shapes)):
            legacy = i < len(layer.blob_legacy_dims) and layer.blob_legacy_dims[i]
            if blob.shape == shape:
                arr = blob
            elif legacy and _legacy_shape_matches(shape, blob.shape):
                arr = blob.reshape(shape)
            else:
                raise CaffeWeightsError(
                    f"{model.source}: layer {layer.name!r} blob {i}: expected "
                    f"shape {list(shape)}, found {list(blob.shape)}"
                    f"{' (legacy num/channels/height/width)' if legacy else ''}")
            if dtype is not None:
                arr = arr.astype(dtype, copy=False)
            arrays.append(arr)
        found[layer.name] = arrays
    missing = [name for name in wanted if name not in found]
    if missing and not allow_missing:
        names = model.layer_names
        listing = ", ".join(repr(n) for n in names[:20]) + (", ..." if len(names) > 20 else "")
        raise CaffeWeightsError(
            f"{model.source}: layer(s) {', '.join(repr(m) for m in missing)} "
            f"expected by the net are not in the weights file (it has: {listing})")
    return {name: found[name] for name in wanted if name in found}


def tensor_to_blob(tensor, dtype=np.float32) -> np.ndarray:
    """A torch tensor (or array-like) as a C-contiguous numpy blob of
    ``dtype`` (float32 by default, what a float Caffe net holds); the data is
    copied, detached and moved to the CPU."""
    arr = _as_array(tensor, "tensor")
    return np.array(arr, dtype=dtype, order="C", copy=True)


def blob_to_tensor(blob: np.ndarray, dtype=None, device=None):
    """A numpy blob as a new torch tensor (same shape; ``dtype`` and
    ``device`` optional)."""
    import torch
    t = torch.from_numpy(np.array(blob, order="C", copy=True))
    if dtype is not None or device is not None:
        t = t.to(dtype=dtype or t.dtype, device=device)
    return t


def layer_from_tensors(name: str, tensors: Sequence[Any], type: str = "", *,
                       bottoms: Sequence[str] = (), tops: Sequence[str] = (),
                       dtype=np.float32) -> CaffeLayer:
    """A :class:`CaffeLayer` whose blobs are the given tensors (e.g. a
    convolution's ``[weight, bias]``), converted with :func:`tensor_to_blob`."""
    blobs = [tensor_to_blob(t, dtype) for t in tensors]
    return CaffeLayer(name=name, type=type, bottoms=list(bottoms), tops=list(tops),
                      blobs=blobs, diffs=[None] * len(blobs),
                      blob_legacy_dims=[False] * len(blobs))
