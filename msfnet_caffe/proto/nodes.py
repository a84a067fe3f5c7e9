"""The parse tree of a prototxt file: messages, field occurrences and enum identifiers.

The tree keeps what the text says and nothing more: no schema is consulted, so a field's value has the kind its
literal has (``kernel_size: 3`` holds the int 3, ``lr_mult: 1`` the int 1 even though Caffe declares lr_mult a
float, ``pool: MAX`` an :class:`EnumValue`). Applying the schema (types, defaults, repeated or not) is the job of
the layer registry built on top of this package.

Every node knows where it came from (:class:`Location`: file name, 1-based line and column). Equality of
:class:`Message` and :class:`Field` compares names and values only, never locations or source text, so a tree
printed with :func:`msfnet_caffe.proto.to_text` and parsed again compares equal to the original.
"""
from __future__ import annotations

import math
import re
from typing import Any, Iterator, NamedTuple

__all__ = ["EnumValue", "Field", "Location", "Message", "is_identifier", "values_equal"]

_IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")

_MISSING: Any = object()


def is_identifier(name: object) -> bool:
    """Tells whether ``name`` is a str usable as a field name or enum identifier.

    Accepts any object; returns True only for a str matching ``[A-Za-z_][A-Za-z0-9_]*``.
    """
    return isinstance(name, str) and _IDENTIFIER.match(name) is not None


class Location(NamedTuple):
    """Where a node starts in its source: ``filename``, 1-based ``line`` and 1-based ``column``.

    Columns count characters (a tab is one column). ``str(location)`` gives ``file:line:column``.
    """

    filename: str
    line: int
    column: int

    def __str__(self) -> str:
        return f"{self.filename}:{self.line}:{self.column}"


class EnumValue:
    """A bare identifier used as a value (``pool: MAX``, ``phase: TRAIN``, ``type: CONVOLUTION``).

    Accepts the identifier ``name`` (a str matching ``[A-Za-z_][A-Za-z0-9_]*``; anything else raises
    ValueError). Deliberately not a str subclass and never equal to a str, so an identifier stays
    distinguishable from the quoted string with the same letters (``type: CONVOLUTION`` versus
    ``type: "Convolution"``). Two EnumValues are equal when their names are; ``str()`` returns the name.
    """

    __slots__ = ("_name",)

    def __init__(self, name: str):
        if not is_identifier(name):
            raise ValueError(f"invalid enum identifier {name!r}: expected [A-Za-z_][A-Za-z0-9_]*")
        self._name = name

    @property
    def name(self) -> str:
        """The identifier, as written."""
        return self._name

    def __eq__(self, other: object) -> bool:
        if isinstance(other, EnumValue):
            return self._name == other._name
        return NotImplemented

    def __hash__(self) -> int:
        return hash((EnumValue, self._name))

    def __repr__(self) -> str:
        return f"EnumValue({self._name!r})"

    def __str__(self) -> str:
        return self._name

    def __reduce__(self):
        return (EnumValue, (self._name,))


def values_equal(a: object, b: object) -> bool:
    """Compares two field values the way :class:`Message` equality does; returns a bool.

    Accepts values of any kind (int, float, str, bool, :class:`EnumValue`, :class:`Message`). Values of different
    kinds are never equal (``1``, ``1.0`` and ``True`` differ; ``"MAX"`` and ``EnumValue("MAX")`` differ). Floats
    compare bit-faithfully: NaN equals NaN, and ``0.0`` differs from ``-0.0``.
    """
    if type(a) is not type(b):
        return False
    if isinstance(a, float):
        if math.isnan(a) or math.isnan(b):  # type: ignore[arg-type]
            return math.isnan(a) and math.isnan(b)  # type: ignore[arg-type]
        return a == b and math.copysign(1.0, a) == math.copysign(1.0, b)  # type: ignore[arg-type]
    return a == b


_KINDS = {int: "int", float: "float", str: "string", bool: "bool"}


class Field:
    """One occurrence of a field: ``name``, ``value`` and where it was written.

    Accepts ``name`` (an identifier), ``value`` (int, float, str, bool, :class:`EnumValue` or :class:`Message`),
    the location (``line``, ``column``, ``filename``, 1-based, of the field name) and ``text``, the value's
    source text (for scalars: the literal exactly as written, e.g. ``"0x10"``, ``"1e-4"``, ``'"a" "b"'``;
    None for messages and for fields built in code). A repeated field is several Field occurrences with the same
    name. Equality compares name and value (see :func:`values_equal`), not location or text.
    """

    __slots__ = ("name", "value", "line", "column", "filename", "text")

    def __init__(
        self,
        name: str,
        value: Any,
        line: int = 0,
        column: int = 0,
        filename: str = "<string>",
        text: str | None = None,
    ):
        self.name = name
        self.value = value
        self.line = line
        self.column = column
        self.filename = filename
        self.text = text

    @property
    def location(self) -> Location:
        """The :class:`Location` of the field name."""
        return Location(self.filename, self.line, self.column)

    @property
    def kind(self) -> str:
        """The literal kind of the value: ``"int"``, ``"float"``, ``"string"``, ``"bool"``, ``"enum"`` or
        ``"message"`` (``"unknown"`` for a value of another type put there by code)."""
        if isinstance(self.value, Message):
            return "message"
        if isinstance(self.value, EnumValue):
            return "enum"
        return _KINDS.get(type(self.value), "unknown")

    @property
    def is_message(self) -> bool:
        """True when the value is a nested :class:`Message`."""
        return isinstance(self.value, Message)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Field):
            return NotImplemented
        return self.name == other.name and values_equal(self.value, other.value)

    __hash__ = None  # type: ignore[assignment]  # mutable (a Message value can change)

    def __repr__(self) -> str:
        return f"Field({self.name!r}, {self.value!r}, line={self.line}, column={self.column})"


class Message:
    """A message: the whole file, or the body of ``name { ... }``. An ordered list of :class:`Field` occurrences.

    Accepts ``fields`` (an iterable of Field, kept in order; default empty) and the location of the message
    (``line``, ``column``, ``filename``: for a nested message the opening ``{``/``<``, for a file 1:1).

    Access: ``msg.get(name, default)`` (one value; ValueError if the field is repeated), ``msg[name]`` (same,
    KeyError if absent), ``msg.get_all(name)`` (list of values, possibly empty), ``msg.get_field(name)`` /
    ``msg.get_fields(name)`` (the Field objects, for their locations), ``name in msg`` / ``msg.has(name)``,
    ``msg.field_names()`` (distinct names in first-occurrence order), ``len(msg)`` (number of occurrences) and
    iteration over the Field occurrences. Equality compares the fields in order (names and values), not
    locations; messages are mutable and so unhashable.
    """

    __slots__ = ("fields", "line", "column", "filename")

    def __init__(self, fields=None, line: int = 0, column: int = 0, filename: str = "<string>"):
        self.fields: list[Field] = list(fields) if fields is not None else []
        self.line = line
        self.column = column
        self.filename = filename

    # -- location -------------------------------------------------------------------------------------------------
    @property
    def location(self) -> Location:
        """The :class:`Location` where the message starts (its opening delimiter; 1:1 for a file)."""
        return Location(self.filename, self.line, self.column)

    # -- building -------------------------------------------------------------------------------------------------
    def add(self, name: str, value: Any, line: int = 0, column: int = 0, text: str | None = None) -> Field:
        """Appends an occurrence of field ``name`` with ``value``; returns the new :class:`Field`.

        ``name`` must be an identifier (else ValueError). The field takes this message's file name.
        """
        if not is_identifier(name):
            raise ValueError(f"invalid field name {name!r}: expected [A-Za-z_][A-Za-z0-9_]*")
        field = Field(name, value, line, column, self.filename, text)
        self.fields.append(field)
        return field

    # -- access ---------------------------------------------------------------------------------------------------
    def get_fields(self, name: str) -> list[Field]:
        """Returns every :class:`Field` occurrence named ``name``, in order (an empty list if none)."""
        return [f for f in self.fields if f.name == name]

    def get_field(self, name: str, default: Any = None) -> Field | Any:
        """Returns the single :class:`Field` named ``name``, or ``default`` if absent.

        Raises ValueError (naming both locations) if the field occurs more than once.
        """
        found = self.get_fields(name)
        if not found:
            return default
        if len(found) > 1:
            first, second = found[0], found[1]
            raise ValueError(
                f"{second.location}: field '{name}' given {len(found)} times (first at {first.line}:{first.column})"
                f"; use get_all() for a repeated field"
            )
        return found[0]

    def get(self, name: str, default: Any = None) -> Any:
        """Returns the value of the single field ``name``, or ``default`` if absent.

        Raises ValueError if the field occurs more than once (use :meth:`get_all`).
        """
        field = self.get_field(name, _MISSING)
        return default if field is _MISSING else field.value

    def get_all(self, name: str) -> list[Any]:
        """Returns the values of every occurrence of ``name``, in order (an empty list if none)."""
        return [f.value for f in self.fields if f.name == name]

    def has(self, name: str) -> bool:
        """Tells whether field ``name`` occurs at least once."""
        return any(f.name == name for f in self.fields)

    def field_names(self) -> list[str]:
        """Returns the distinct field names in order of first occurrence."""
        return list(dict.fromkeys(f.name for f in self.fields))

    def __getitem__(self, name: str) -> Any:
        """Returns the value of the single field ``name``; KeyError if absent, ValueError if repeated."""
        field = self.get_field(name, _MISSING)
        if field is _MISSING:
            raise KeyError(name)
        return field.value

    def __contains__(self, name: object) -> bool:
        return isinstance(name, str) and self.has(name)

    def __iter__(self) -> Iterator[Field]:
        return iter(self.fields)

    def __len__(self) -> int:
        return len(self.fields)

    def __bool__(self) -> bool:
        # An empty message (``input_param { }``) is still a present value; don't let len() make it falsy.
        return True

    # -- comparison -----------------------------------------------------------------------------------------------
    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Message):
            return NotImplemented
        return len(self.fields) == len(other.fields) and all(a == b for a, b in zip(self.fields, other.fields))

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        inner = ", ".join(f"{f.name}={f.value!r}" for f in self.fields)
        return f"Message({inner})"
