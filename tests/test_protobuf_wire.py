"""The protobuf wire format on its own (msfnet_caffe.files.protobuf_wire): no message definitions involved."""
from __future__ import annotations

import struct

import numpy as np
import pytest

from msfnet_caffe.files.protobuf_wire import (
    MessageWriter,
    Reader,
    WireType,
    encode_tag,
    encode_varint,
    length_delimited_field,
    packed_varints,
    string_field,
    to_int32,
    varint_field,
)


class WireError(Exception):
    def __init__(self, source, offset, what, detail):
        super().__init__(f"{source}@{offset} {what}: {detail}")
        self.offset, self.what, self.detail = offset, what, detail


def reader(data: bytes) -> Reader:
    return Reader(data, "buf", WireError)


def test_varints_and_tags():
    assert encode_varint(0) == b"\x00" and encode_varint(300) == b"\xac\x02"
    assert encode_varint(-1) == b"\xff" * 9 + b"\x01"  # 64-bit two's complement
    assert encode_tag(100, WireType.LEN) == b"\xa2\x06"
    assert reader(encode_varint(-1)).varint(0, 10, "v") == ((1 << 64) - 1, 10)
    assert to_int32((1 << 64) - 1) == -1 and to_int32(1 << 31) == -(1 << 31)


def test_writer_orders_fields_by_number_and_keeps_repeated_order():
    message = MessageWriter()
    message.add_length_delimited(7, b"x")
    message.add_string(1, "b", "second name")
    message.add_varint(4, 5)
    message.add_string(1, "a", "name")
    message.add_encoded(2, varint_field(2, 9))
    expected = string_field(1, "b", "") + string_field(1, "a", "") + varint_field(2, 9) + varint_field(4, 5) \
        + length_delimited_field(7, b"x")
    assert message.to_bytes() == expected
    with pytest.raises(TypeError, match="name must be a str, got int"):
        message.add_string(1, 3, "name")


def test_reader_fields_and_typed_values():
    data = (varint_field(1, 150) + length_delimited_field(2, b"hi") + encode_tag(3, WireType.I32)
            + struct.pack("<f", 1.5) + length_delimited_field(4, packed_varints([1, 300, -2]))
            + length_delimited_field(5, struct.pack("<2d", 0.25, -4.0)))
    wire = reader(data)
    fields = list(wire.fields(0, len(data), "m"))
    assert [(f.number, f.wire_type) for f in fields] == [(1, 0), (2, 2), (3, 5), (4, 2), (5, 2)]
    assert wire.int64(fields[0], "a") == 150 and fields[0].offset == 0
    assert wire.string(fields[1], "b") == "hi" and wire.raw(fields[1]) == length_delimited_field(2, b"hi")
    assert wire.packed_reals(fields[2], 4, "c").tolist() == [1.5]
    assert wire.packed_varints(fields[3], "d") == [1, 300, -2]
    assert np.array_equal(wire.packed_reals(fields[4], 8, "e"), [0.25, -4.0])
    with pytest.raises(WireError, match=r"buf@0 a: field 1 has wire type varint, expected length-delimited"):
        wire.string(fields[0], "a")


def test_errors_carry_offset_and_the_label_the_caller_set():
    data = length_delimited_field(1, b"conv") + encode_tag(2, WireType.LEN) + b"\x05ab"
    fields = reader(data).fields(0, len(data), "layer #0", {1: "name", 2: "blobs"})
    with pytest.raises(WireError) as info:
        for item in fields:
            if item.number == 1:
                fields.what = "layer #0 'conv'"
    assert info.value.offset == 6 and info.value.what == "layer #0 'conv' field 'blobs' (2)"
    assert "length 5 runs past the end: needs 5 bytes but only 2 are left in the data (file truncated?)" \
        in info.value.detail


@pytest.mark.parametrize("data, detail", [
    (b"\x0f", "invalid wire type 7"),
    (b"\x02\x00", "field number 0"),
    (b"\x08" + b"\xff" * 11, "varint longer than 10 bytes"),
    (encode_tag(6, WireType.START_GROUP) + varint_field(1, 1), "unterminated group 6"),
    (encode_tag(6, WireType.START_GROUP) + encode_tag(7, WireType.END_GROUP), "end-group 7 does not close group 6"),
    (encode_tag(6, WireType.I64) + b"\x00" * 3, "truncated 8-byte value"),
])
def test_malformed_data(data, detail):
    with pytest.raises(WireError, match=detail):
        list(reader(data).fields(0, len(data), "m"))


def test_groups_are_skipped_whole():
    group = encode_tag(6, WireType.START_GROUP) + varint_field(1, 1) + encode_tag(6, WireType.END_GROUP)
    data = group + varint_field(2, 3)
    fields = list(reader(data).fields(0, len(data), "m"))
    assert [(f.number, f.start, f.end) for f in fields] == [(6, 1, len(group)), (2, len(group) + 1, len(data))]
