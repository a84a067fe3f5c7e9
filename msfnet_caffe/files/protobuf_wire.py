"""The protocol-buffer wire format, without the ``protobuf`` package and without any message definition.

Reading: :class:`Reader` walks the fields of the messages inside one buffer (varint, 64-bit,
length-delimited, 32-bit and the deprecated groups, which are skipped), with typed accessors for strings,
integers and packed or unpacked repeated numbers. Every offset is absolute in the buffer, so an error points
into the file; errors are raised as the caller's exception type, built as ``error_type(source, offset, what,
detail)``.

Writing: :func:`encode_varint`, :func:`encode_tag`, :func:`length_delimited_field`, :func:`varint_field`,
:func:`string_field`, and :class:`MessageWriter`, which collects a message's encoded fields and writes them in
field-number order (what C++ protobuf's serialiser does), repeated fields keeping their order.

What the fields mean is the business of the modules that know the messages (:mod:`msfnet_caffe.files.caffemodel`).
"""
from __future__ import annotations

import enum
from collections.abc import Callable, Iterable, Iterator, Mapping
from typing import NamedTuple

import numpy as np

__all__ = [
    "MessageFields",
    "MessageWriter",
    "Reader",
    "WireField",
    "WireType",
    "encode_tag",
    "encode_varint",
    "length_delimited_field",
    "packed_varints",
    "string_field",
    "to_int32",
    "to_int64",
    "varint_field",
]

UINT64_MASK = (1 << 64) - 1
MAX_GROUP_DEPTH = 64
MAX_VARINT_BYTES = 10


class WireType(enum.IntEnum):
    """The wire types of a field's tag (its low three bits)."""

    VARINT = 0
    I64 = 1
    LEN = 2
    START_GROUP = 3
    END_GROUP = 4
    I32 = 5


WIRE_TYPE_NAMES = {WireType.VARINT: "varint", WireType.I64: "64-bit", WireType.LEN: "length-delimited",
                   WireType.START_GROUP: "start-group", WireType.END_GROUP: "end-group", WireType.I32: "32-bit"}


def to_int64(value: int) -> int:
    """An unsigned 64-bit varint read as int64 (two's complement)."""
    return value - (1 << 64) if value >= (1 << 63) else value


def to_int32(value: int) -> int:
    """An int64 truncated to int32, as protobuf reads an int32 field."""
    value &= 0xFFFFFFFF
    return value - (1 << 32) if value >= (1 << 31) else value


def _wire_type_name(wire_type: int) -> str:
    return WIRE_TYPE_NAMES.get(wire_type, str(wire_type))


def _field_description(what: str, number: int, names: Mapping[int, str] | None) -> str:
    name = names.get(number) if names else None
    return f"{what} field {name!r} ({number})" if name else f"{what} field {number}"


class WireField(NamedTuple):
    """One field of a message as it lies in the buffer."""

    number: int  # the field number
    wire_type: int
    offset: int  # where the tag starts
    start: int  # the value's first byte (the payload's, for a length-delimited field)
    end: int  # one past the value
    value: int | None  # the integer of a varint field, else None


ErrorType = Callable[[str, int, str, str], Exception]


class Reader:
    """Reads the messages inside ``data``; ``source`` names the buffer in errors (a file name or ``"<bytes>"``)
    and ``error_type(source, offset, what, detail)`` builds the exception raised for malformed data."""

    def __init__(self, data: bytes, source: str, error_type: ErrorType):
        self.data = data
        self.source = source
        self.error_type = error_type

    def error(self, offset: int, what: str, detail: str) -> Exception:
        return self.error_type(self.source, offset, what, detail)

    def _where_it_ends(self, end: int) -> str:
        return "the data (file truncated?)" if end == len(self.data) else "its enclosing message"

    def _past_end(self, needed: int, position: int, end: int) -> str:
        return f"needs {needed} bytes but only {end - position} are left in {self._where_it_ends(end)}"

    def varint(self, position: int, end: int, what: str) -> tuple[int, int]:
        """The varint at ``position`` (not past ``end``) and the position after it."""
        data = self.data
        start = position
        result = 0
        shift = 0
        while True:
            if position >= end:
                raise self.error(start, what, "truncated varint: the data ends (file truncated?)"
                                 if end == len(data) else "truncated varint: its enclosing message ends")
            byte = data[position]
            position += 1
            result |= (byte & 0x7F) << shift
            if not byte & 0x80:
                return result & UINT64_MASK, position
            shift += 7
            if shift >= 7 * MAX_VARINT_BYTES:
                raise self.error(start, what, f"varint longer than {MAX_VARINT_BYTES} bytes")

    def _skip_group(self, position: int, end: int, number: int, what: str, depth: int) -> int:
        if depth > MAX_GROUP_DEPTH:
            raise self.error(position, what, "groups nested too deeply")
        while True:
            if position >= end:
                raise self.error(position, what, f"unterminated group {number}")
            tag_offset = position
            tag, position = self.varint(position, end, what + " (field tag)")
            inner, wire_type = tag >> 3, tag & 7
            if wire_type == WireType.END_GROUP:
                if inner != number:
                    raise self.error(tag_offset, what, f"end-group {inner} does not close group {number}")
                return position
            position = self._skip_value(position, end, inner, wire_type, tag_offset, what, depth)

    def _skip_value(self, position: int, end: int, number: int, wire_type: int, tag_offset: int, what: str,
                    depth: int, names: Mapping[int, str] | None = None) -> int:
        """The position after the value of a field of any wire type (groups skipped whole)."""
        if number == 0:
            raise self.error(tag_offset, what, "field number 0")
        description = _field_description(what, number, names)
        if wire_type == WireType.VARINT:
            return self.varint(position, end, description)[1]
        if wire_type in (WireType.I64, WireType.I32):
            size = 8 if wire_type == WireType.I64 else 4
            if position + size > end:
                raise self.error(tag_offset, description, f"truncated {size}-byte value: "
                                 + self._past_end(size, position, end))
            return position + size
        if wire_type == WireType.LEN:
            length, position = self.varint(position, end, "length of " + description)
            if position + length > end:
                raise self.error(tag_offset, description, f"length {length} runs past the end: "
                                 + self._past_end(length, position, end))
            return position + length
        if wire_type == WireType.START_GROUP:
            return self._skip_group(position, end, number, what, depth + 1)
        if wire_type == WireType.END_GROUP:
            raise self.error(tag_offset, what, f"unexpected end-group for field {number}")
        raise self.error(tag_offset, what, f"invalid wire type {wire_type} (field {number})")

    def fields(self, start: int, end: int, what: str,
               names: Mapping[int, str] | None = None) -> MessageFields:
        """The fields of the message occupying ``data[start:end]``; ``what`` names the message in errors and
        ``names`` maps field numbers to names for them."""
        return MessageFields(self, start, end, what, names)

    def message_fields(self, field: WireField, what: str,
                       names: Mapping[int, str] | None = None) -> MessageFields:
        """The fields of the embedded message ``field`` holds (which must be length-delimited)."""
        self.expect(field, WireType.LEN, what)
        return self.fields(field.start, field.end, what, names)

    # ---- typed accessors ------------------------------------------------------------------------------------

    def expect(self, field: WireField, wire_type: int, what: str) -> None:
        if field.wire_type != wire_type:
            raise self.error(field.offset, what, f"field {field.number} has wire type "
                                                 f"{_wire_type_name(field.wire_type)}, expected "
                                                 f"{_wire_type_name(wire_type)}")

    def string(self, field: WireField, what: str) -> str:
        self.expect(field, WireType.LEN, what)
        return bytes(self.data[field.start:field.end]).decode("utf-8", "surrogateescape")

    def raw(self, field: WireField) -> bytes:
        """The field's bytes as they are in the buffer, tag included."""
        return bytes(self.data[field.offset:field.end])

    def int64(self, field: WireField, what: str) -> int:
        self.expect(field, WireType.VARINT, what)
        return to_int64(field.value)

    def int32(self, field: WireField, what: str) -> int:
        return to_int32(self.int64(field, what))

    def packed_varints(self, field: WireField, what: str) -> list[int]:
        """A repeated int64 given packed (length-delimited) or as one unpacked varint."""
        if field.wire_type == WireType.VARINT:
            return [to_int64(field.value)]
        self.expect(field, WireType.LEN, what)
        values = []
        position = field.start
        while position < field.end:
            value, position = self.varint(position, field.end, what)
            values.append(to_int64(value))
        return values

    def packed_reals(self, field: WireField, size: int, what: str) -> np.ndarray:
        """A repeated float (``size`` 4) or double (``size`` 8), packed or one unpacked element, as a
        (read-only) little-endian view of the buffer."""
        dtype = "<f4" if size == 4 else "<f8"
        unpacked = WireType.I32 if size == 4 else WireType.I64
        if field.wire_type == unpacked:
            return np.frombuffer(self.data, dtype=dtype, count=1, offset=field.start)
        if field.wire_type != WireType.LEN:
            raise self.error(field.offset, what, f"field {field.number} has wire type "
                                                 f"{_wire_type_name(field.wire_type)}, expected packed "
                                                 f"(length-delimited) or {_wire_type_name(unpacked)}")
        size_in_bytes = field.end - field.start
        if size_in_bytes % size:
            raise self.error(field.offset, what, f"packed {'float' if size == 4 else 'double'} field "
                                                 f"{field.number} has {size_in_bytes} bytes, not a multiple of "
                                                 f"{size}")
        return np.frombuffer(self.data, dtype=dtype, count=size_in_bytes // size, offset=field.start)


class MessageFields:
    """The fields of one message, in buffer order (an iterator of :class:`WireField`).

    ``what`` names the message in the errors raised while reading it; the caller may change it between fields
    (for instance once it has read a name that identifies the message).
    """

    def __init__(self, reader: Reader, start: int, end: int, what: str, names: Mapping[int, str] | None):
        self.reader = reader
        self.start = start
        self.end = end
        self.what = what
        self.names = names

    def __iter__(self) -> Iterator[WireField]:
        reader, end, names = self.reader, self.end, self.names
        position = self.start
        while position < end:
            what = self.what
            tag_offset = position
            tag, position = reader.varint(position, end, what + " (field tag)")
            number, wire_type = tag >> 3, tag & 7
            if wire_type in (WireType.VARINT, WireType.LEN) and number == 0:
                raise reader.error(tag_offset, what, "field number 0")
            if wire_type == WireType.VARINT:
                value, after = reader.varint(position, end, _field_description(what, number, names))
                yield WireField(number, wire_type, tag_offset, position, after, value)
                position = after
            elif wire_type == WireType.LEN:
                description = _field_description(what, number, names)
                length, value_start = reader.varint(position, end, "length of " + description)
                value_end = value_start + length
                if value_end > end:
                    raise reader.error(tag_offset, description, f"length {length} runs past the end: "
                                       + reader._past_end(length, value_start, end))
                yield WireField(number, wire_type, tag_offset, value_start, value_end, None)
                position = value_end
            else:
                after = reader._skip_value(position, end, number, wire_type, tag_offset, what, 0, names)
                yield WireField(number, wire_type, tag_offset, position, after, None)
                position = after


# ---- writing ----------------------------------------------------------------------------------------------

def encode_varint(value: int) -> bytes:
    """A varint; a negative int is written as its 64-bit two's complement (10 bytes)."""
    value &= UINT64_MASK
    out = bytearray()
    while value >= 0x80:
        out.append((value & 0x7F) | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


def encode_tag(number: int, wire_type: int) -> bytes:
    return encode_varint((number << 3) | wire_type)


def length_delimited_field(number: int, payload: bytes) -> bytes:
    return encode_tag(number, WireType.LEN) + encode_varint(len(payload)) + payload


def varint_field(number: int, value: int) -> bytes:
    return encode_tag(number, WireType.VARINT) + encode_varint(int(value))


def string_field(number: int, value: str, what: str) -> bytes:
    """A string field (UTF-8; TypeError naming ``what`` for a non-str)."""
    if not isinstance(value, str):
        raise TypeError(f"{what} must be a str, got {type(value).__name__}")
    return length_delimited_field(number, value.encode("utf-8", "surrogateescape"))


def packed_varints(values: Iterable[int]) -> bytes:
    """The payload of a packed repeated varint field."""
    return b"".join(encode_varint(int(value)) for value in values)


class MessageWriter:
    """The fields of one message, written in field-number order by :meth:`to_bytes` (repeated fields keep the
    order they were added in)."""

    def __init__(self) -> None:
        self._fields: list[tuple[int, bytes]] = []

    def add_encoded(self, number: int, encoded: bytes) -> None:
        """A field already encoded, tag included (e.g. an unknown field kept from a file)."""
        self._fields.append((number, encoded))

    def add_varint(self, number: int, value: int) -> None:
        self.add_encoded(number, varint_field(number, value))

    def add_string(self, number: int, value: str, what: str) -> None:
        self.add_encoded(number, string_field(number, value, what))

    def add_length_delimited(self, number: int, payload: bytes) -> None:
        self.add_encoded(number, length_delimited_field(number, payload))

    def to_bytes(self) -> bytes:
        return b"".join(encoded for _, encoded in sorted(self._fields, key=lambda item: item[0]))
