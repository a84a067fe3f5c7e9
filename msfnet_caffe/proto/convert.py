"""Conversions between :class:`Message` trees and plain Python data (for debugging and for comparing with the
protobuf JSON mapping that the reference cases store as ``meta.json``'s ``net_param``)."""
from __future__ import annotations

from collections.abc import Collection, Mapping
from typing import Any

from .nodes import EnumValue, Message

__all__ = ["from_dict", "json_name", "to_dict"]


def json_name(name: str) -> str:
    """Returns protobuf's JSON name of field ``name`` (lowerCamelCase, as ``ToJsonName`` makes it): each ``_`` is
    dropped and the next character upper-cased (``force_backward`` -> ``forceBackward``, ``stride_1`` ->
    ``stride1``). A name without underscores is returned unchanged, so the function is idempotent."""
    out = []
    upper = False
    for char in name:
        if char == "_":
            upper = True
        elif upper:
            out.append(char.upper())
            upper = False
        else:
            out.append(char)
    return "".join(out)


def to_dict(
    message: Message,
    *,
    repeated: bool | Collection[str] = False,
    enums_as_str: bool = True,
    json_names: bool = False,
) -> dict[str, Any]:
    """Returns ``message`` as nested plain data: a dict from field name to value, in first-occurrence order.

    Accepts a :class:`Message` and options:

    * ``repeated``: which fields become lists. False (default): a field given once maps to its value, one given
      several times to a list of its values. True: every field maps to a list. A collection of names: those
      names always map to lists, the others as for False.
    * ``enums_as_str``: write an :class:`EnumValue` as its name (default) or keep the EnumValue object.
    * ``json_names``: use protobuf's lowerCamelCase JSON names (see :func:`json_name`) as keys.

    Scalars stay int, float, str or bool; nested messages become dicts (with the same options).
    """

    def value_of(value: Any) -> Any:
        if isinstance(value, Message):
            return to_dict(value, repeated=repeated, enums_as_str=enums_as_str, json_names=json_names)
        if isinstance(value, EnumValue) and enums_as_str:
            return value.name
        return value

    grouped: dict[str, list[Any]] = {}
    for field in message.fields:
        grouped.setdefault(field.name, []).append(value_of(field.value))
    result: dict[str, Any] = {}
    for name, values in grouped.items():
        as_list = repeated if isinstance(repeated, bool) else name in repeated
        key = json_name(name) if json_names else name
        result[key] = values if (as_list or len(values) > 1) else values[0]
    return result


def from_dict(data: Mapping[str, Any], filename: str = "<dict>") -> Message:
    """Builds a :class:`Message` from nested plain data; the inverse of :func:`to_dict` for its default options.

    Accepts a mapping from field name to a value: a scalar (int, float, str, bool, :class:`EnumValue`), a
    mapping (a nested message), or a list/tuple of those (one occurrence per element, in order). A plain str
    stays a string; pass ``EnumValue("MAX")`` for an identifier. Returns the Message (fields carry no locations).
    Raises ValueError for a key that is not an identifier and TypeError for values of other types.
    """
    message = Message(filename=filename)
    for name, value in data.items():
        values = value if isinstance(value, (list, tuple)) else [value]
        for item in values:
            if isinstance(item, Mapping):
                item = from_dict(item, filename)
            elif not isinstance(item, (bool, int, float, str, EnumValue, Message)):
                raise TypeError(f"field {name!r}: cannot store a value of type {type(item).__name__}")
            message.add(name, item)
    return message
