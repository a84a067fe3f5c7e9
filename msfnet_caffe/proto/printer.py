"""Printer of a :class:`Message` tree as canonical Caffe-style prototxt text.

The output is what Caffe's (protobuf's) ``TextFormat::Print`` writes: one field per line, ``name: value`` for
scalars, ``name {`` ... ``}`` for messages, two spaces of indent per level, fields in their stored order. Values
are written so that they parse back to the same value and kind: ints in decimal, floats with Python's shortest
round-tripping ``repr`` (always with a ``.`` or an exponent, so they stay floats; ``inf``, ``-inf``, ``nan``),
bools as ``true``/``false``, enum identifiers bare, strings double-quoted with C escapes.
"""
from __future__ import annotations

import math

from .nodes import EnumValue, Message, is_identifier

__all__ = ["format_float", "format_string", "format_value", "to_text"]

_ESCAPES = {"\n": "\\n", "\r": "\\r", "\t": "\\t", '"': '\\"', "\\": "\\\\"}


def format_float(value: float) -> str:
    """Returns the text of float ``value`` that parses back to the same float: ``repr`` (``0.1``, ``1e-08``,
    ``1.0``, ``-0.0``), or ``inf``, ``-inf``, ``nan``."""
    if math.isnan(value):
        return "nan"
    if math.isinf(value):
        return "inf" if value > 0 else "-inf"
    return repr(float(value))


def format_string(value: str) -> str:
    """Returns ``value`` as a double-quoted literal with C escapes.

    ``\\n``, ``\\r``, ``\\t``, ``\\"`` and ``\\\\`` use their short escapes; other control characters and bytes that
    are not UTF-8 (lone surrogates from ``surrogateescape``) are written as three-digit octal escapes; other
    characters, non-ASCII included, are written as they are. (A str built in code whose raw-byte surrogates
    happen to spell valid UTF-8 parses back as the decoded characters; the parser never produces one.)
    """
    parts = ['"']
    for char in value:
        if char in _ESCAPES:
            parts.append(_ESCAPES[char])
        elif "\udc80" <= char <= "\udcff":  # a raw byte kept by surrogateescape
            parts.append(f"\\{ord(char) - 0xDC00:03o}")
        elif "\ud800" <= char <= "\udfff":
            raise ValueError(f"string {value!r} holds a lone surrogate that is not a raw byte")
        elif ord(char) < 0x20 or ord(char) == 0x7F:
            parts.append(f"\\{ord(char):03o}")
        elif not char.isprintable() and ord(char) >= 0x80:
            parts.append("".join(f"\\{b:03o}" for b in char.encode("utf-8")))
        else:
            parts.append(char)
    parts.append('"')
    return "".join(parts)


def format_value(value) -> str:
    """Returns the text of one scalar value: bool, int, float, str or :class:`EnumValue`.

    Raises TypeError for other types (a :class:`Message` is not a scalar).
    """
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(int(value))
    if isinstance(value, float):
        return format_float(value)
    if isinstance(value, str):
        return format_string(value)
    if isinstance(value, EnumValue):
        return value.name
    raise TypeError(f"cannot print a value of type {type(value).__name__}: {value!r}")


def to_text(message: Message, indent: int = 2) -> str:
    """Returns ``message`` as canonical prototxt text (a str ending in a newline, or ``""`` for an empty message).

    Accepts a :class:`Message` and the number of spaces per nesting level (default 2, as Caffe writes). Raises
    TypeError for a value that is not a scalar or Message, ValueError for a field name that is not an identifier.
    ``parse(to_text(m)) == m`` holds for every message the parser produces.
    """
    if not isinstance(message, Message):
        raise TypeError(f"to_text() expects a Message, got {type(message).__name__}")
    lines: list[str] = []
    _write(message, 0, " " * indent, lines)
    return "".join(line + "\n" for line in lines)


def _write(message: Message, level: int, unit: str, lines: list[str]) -> None:
    prefix = unit * level
    for field in message.fields:
        if not is_identifier(field.name):
            raise ValueError(f"cannot print field name {field.name!r}: expected [A-Za-z_][A-Za-z0-9_]*")
        if isinstance(field.value, Message):
            lines.append(f"{prefix}{field.name} {{")
            _write(field.value, level + 1, unit, lines)
            lines.append(f"{prefix}}}")
        else:
            lines.append(f"{prefix}{field.name}: {format_value(field.value)}")
