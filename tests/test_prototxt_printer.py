"""Tests of the prototxt printer, the round trip parse(to_text(m)) == m, and the dict conversions."""
from __future__ import annotations

import math
import random
import struct
from pathlib import Path

import pytest

from msfnet_caffe.proto import (
    EnumValue,
    Field,
    Message,
    format_float,
    format_string,
    format_value,
    from_dict,
    json_name,
    parse,
    parse_file,
    to_dict,
    to_text,
)

DATA = Path(__file__).parent / "data" / "prototxt"
CASES = Path(__file__).parent / "data" / "caffe-reference" / "cases"
# Files written by the reference generator in Caffe's own canonical text form.
CAFFE_WRITTEN = sorted(CASES.glob("*/net.prototxt")) + sorted(CASES.glob("*/solver.prototxt"))
ALL_FILES = sorted(DATA.glob("*.prototxt")) + CAFFE_WRITTEN

MESSY = """
# a comment that is dropped
name:'tiny' force_backward:True
layer < name: "pool" type: 'Pooling' bottom: "data", top: "pool";
  pooling_param: { pool: MAX kernel_size: 0x3 stride: 2 pad: 010 }
  param { lr_mult: 1 decay_mult: 1e0 } param: {}
  loss_weight: [.5, -2.50, 1e-4, inf, -inf, nan]
  tag: "a\\tb" "\\"q\\"" 'it\\'s'
>
"""

CANONICAL = """\
name: "tiny"
force_backward: true
layer {
  name: "pool"
  type: "Pooling"
  bottom: "data"
  top: "pool"
  pooling_param {
    pool: MAX
    kernel_size: 3
    stride: 2
    pad: 8
  }
  param {
    lr_mult: 1
    decay_mult: 1.0
  }
  param {
  }
  loss_weight: 0.5
  loss_weight: -2.5
  loss_weight: 0.0001
  loss_weight: inf
  loss_weight: -inf
  loss_weight: nan
  tag: "a\\tb\\"q\\"it's"
}
"""


def test_canonical_output_of_a_small_example():
    assert to_text(parse(MESSY)) == CANONICAL
    assert to_text(parse(CANONICAL)) == CANONICAL
    assert parse(CANONICAL) == parse(MESSY)


def test_canonical_output_of_a_message_built_in_code():
    message = from_dict(
        {
            "name": "n",
            "layer": [
                {"name": "a", "top": ["x", "y"], "relu_param": {"negative_slope": 0.1}},
                {"name": "b", "include": {"phase": EnumValue("TEST")}, "bias_term": False},
            ],
        }
    )
    assert to_text(message) == (
        'name: "n"\n'
        "layer {\n"
        '  name: "a"\n'
        '  top: "x"\n'
        '  top: "y"\n'
        "  relu_param {\n"
        "    negative_slope: 0.1\n"
        "  }\n"
        "}\n"
        "layer {\n"
        '  name: "b"\n'
        "  include {\n"
        "    phase: TEST\n"
        "  }\n"
        "  bias_term: false\n"
        "}\n"
    )


def test_indent_option_and_empty_messages():
    message = parse("a { b { c: 1 } } d { }")
    assert to_text(message, indent=4) == "a {\n    b {\n        c: 1\n    }\n}\nd {\n}\n"
    assert to_text(Message()) == ""
    assert to_text(parse("# nothing")) == ""


@pytest.mark.parametrize(
    "value, text",
    [
        (0.1, "0.1"),
        (1.0, "1.0"),
        (-2.0, "-2.0"),
        (0.0, "0.0"),
        (-0.0, "-0.0"),
        (1e-08, "1e-08"),
        (0.0001, "0.0001"),
        (1e16, "1e+16"),
        (1500.0, "1500.0"),
        (123456789.125, "123456789.125"),
        (5e-324, "5e-324"),
        (1.7976931348623157e308, "1.7976931348623157e+308"),
        (math.inf, "inf"),
        (-math.inf, "-inf"),
        (math.nan, "nan"),
    ],
)
def test_float_formatting(value, text):
    assert format_float(value) == text
    assert format_value(value) == text
    reparsed = parse(f"v: {text}").fields[0].value
    assert type(reparsed) is float
    assert struct.pack("<d", reparsed) == struct.pack("<d", value) or (math.isnan(value) and math.isnan(reparsed))


def test_random_floats_reparse_bit_exactly():
    rng = random.Random(1234)
    for _ in range(2000):
        bits = rng.getrandbits(64)
        value = struct.unpack("<d", struct.pack("<Q", bits))[0]
        if math.isnan(value):
            continue
        reparsed = parse("v: " + format_float(value)).fields[0].value
        assert type(reparsed) is float
        assert struct.pack("<d", reparsed) == struct.pack("<d", value), value
    for value in [rng.uniform(-10, 10) for _ in range(500)] + [struct.unpack("<f", struct.pack("<f", 0.1))[0]]:
        assert parse("v: " + format_float(value)).fields[0].value == value


@pytest.mark.parametrize(
    "value, text",
    [
        (0, "0"),
        (-7, "-7"),
        (2**70, str(2**70)),
        (True, "true"),
        (False, "false"),
        (EnumValue("MAX"), "MAX"),
        ("plain", '"plain"'),
        ("", '""'),
        ('q"uote', '"q\\"uote"'),
        ("single'quote", "\"single'quote\""),
        ("back\\slash", '"back\\\\slash"'),
        ("tab\tnl\ncr\r", '"tab\\tnl\\ncr\\r"'),
        ("\x00\x01\x1f\x7f", '"\\000\\001\\037\\177"'),
        ("caf\u00e9 \u4e2d", '"caf\u00e9 \u4e2d"'),
        ("\u200b", '"\\342\\200\\213"'),  # not printable: its UTF-8 bytes in octal
        ("\udcff\udc80", '"\\377\\200"'),  # raw non-UTF-8 bytes (surrogateescape)
    ],
)
def test_scalar_formatting(value, text):
    assert format_value(value) == text
    reparsed = parse(f"v: {text}").fields[0].value
    assert type(reparsed) is type(value)
    assert reparsed == value


def test_every_byte_and_many_characters_survive_a_string_round_trip():
    every_byte = bytes(range(256)).decode("utf-8", "surrogateescape")
    for value in [every_byte, "".join(chr(c) for c in range(0, 0x3000, 7)), "\U0001F600\u00e9"]:
        literal = format_string(value)
        assert "\n" not in literal
        assert parse("s: " + literal).get("s") == value


def test_printer_rejects_what_it_cannot_write():
    for bad in [None, [1, 2], b"bytes", 1 + 2j]:
        message = Message()
        message.add("x", bad)
        with pytest.raises(TypeError):
            to_text(message)
    message = Message([Field("bad name", 1)])
    with pytest.raises(ValueError, match="cannot print field name"):
        to_text(message)
    with pytest.raises(TypeError):
        to_text({"a": 1})  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        format_string("\ud800")


# ---------------------------------------------------------------------------------------------------------------
# round trips
# ---------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("path", ALL_FILES, ids=[f"{p.parent.name}/{p.name}" for p in ALL_FILES])
def test_round_trip_of_every_test_file(path):
    tree = parse_file(path)
    text = to_text(tree)
    again = parse(text)
    assert again == tree
    assert to_text(again) == text
    assert to_dict(again) == to_dict(tree) or _has_nan(tree)


@pytest.mark.parametrize("path", CAFFE_WRITTEN, ids=[f"{p.parent.name}/{p.name}" for p in CAFFE_WRITTEN])
def test_caffe_written_files_print_back_byte_identically(path):
    assert to_text(parse_file(path)) == path.read_text()


def _has_nan(message: Message) -> bool:
    for field in message:
        if isinstance(field.value, Message) and _has_nan(field.value):
            return True
        if isinstance(field.value, float) and math.isnan(field.value):
            return True
    return False


def _random_message(rng: random.Random, depth: int = 0) -> Message:
    message = Message()
    for _ in range(rng.randint(0, 6)):
        name = rng.choice(["a", "b", "layer", "stride_1", "_x", "inf", "true", "MAX"])
        kind = rng.randrange(7 if depth < 4 else 6)
        if kind == 0:
            value = rng.randint(-(2**40), 2**40)
        elif kind == 1:
            value = rng.choice([rng.uniform(-1e6, 1e6), rng.random() * 1e-30, math.inf, -math.inf, math.nan, -0.0])
        elif kind == 2:
            value = "".join(chr(rng.choice([0, 9, 10, 34, 39, 92, 65, 0xE9, 0x4E2D, 0xDCFF, 0x1F600]))
                            for _ in range(rng.randint(0, 8)))
        elif kind == 3:
            value = rng.random() < 0.5
        elif kind == 4:
            value = EnumValue(rng.choice(["MAX", "TRAIN", "t", "f", "GPU", "x_1"]))
        elif kind == 5:
            value = rng.randint(0, 3)
        else:
            value = _random_message(rng, depth + 1)
        message.add(name, value)
    return message


def test_round_trip_of_random_trees():
    rng = random.Random(20181114)
    for _ in range(300):
        tree = _random_message(rng)
        text = to_text(tree)
        assert parse(text) == tree, text
        assert to_text(parse(text)) == text


def test_round_trip_detects_a_change():
    tree = parse_file(CASES / "dispnet_mini" / "net.prototxt")
    changed = parse(to_text(tree).replace("lr_mult: 1.0", "lr_mult: 1", 1))
    assert changed != tree
    changed = parse(to_text(tree).replace('type: "ReLU"', "type: ReLU", 1))
    assert changed != tree


# ---------------------------------------------------------------------------------------------------------------
# dict conversions
# ---------------------------------------------------------------------------------------------------------------


def test_to_dict_options():
    message = parse('name: "n" top: "a" top: "b" p { pool: MAX pad: 1 } p { pool: AVE }')
    assert to_dict(message) == {
        "name": "n", "top": ["a", "b"], "p": [{"pool": "MAX", "pad": 1}, {"pool": "AVE"}],
    }
    assert to_dict(message, repeated=True) == {
        "name": ["n"], "top": ["a", "b"], "p": [{"pool": ["MAX"], "pad": [1]}, {"pool": ["AVE"]}],
    }
    assert to_dict(message, repeated={"name", "pad"}) == {
        "name": ["n"], "top": ["a", "b"], "p": [{"pool": "MAX", "pad": [1]}, {"pool": "AVE"}],
    }
    raw = to_dict(message, enums_as_str=False)
    assert raw["p"][0]["pool"] == EnumValue("MAX")
    assert list(to_dict(parse("force_backward: true input_param { } stride_1: 1"), json_names=True)) == [
        "forceBackward", "inputParam", "stride1",
    ]


def test_from_dict_is_the_inverse_of_to_dict():
    tree = parse_file(DATA / "handwritten_dispnet_corr1d_train.prototxt")
    data = to_dict(tree, enums_as_str=False)
    assert from_dict(data) == tree
    with pytest.raises(TypeError):
        from_dict({"a": None})
    with pytest.raises(ValueError):
        from_dict({"not a name": 1})


@pytest.mark.parametrize(
    "name, expected",
    [
        ("force_backward", "forceBackward"),
        ("input_param", "inputParam"),
        ("stride_1", "stride1"),
        ("name", "name"),
        ("forceBackward", "forceBackward"),
        ("max_displacement", "maxDisplacement"),
    ],
)
def test_json_name(name, expected):
    assert json_name(name) == expected
