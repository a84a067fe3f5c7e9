"""The layer registry: Caffe type name → layer class (Caffe's LayerRegistry), and the LayerParameter schema,
which is caffe.proto's whole LayerParameter (:data:`msfnet_caffe.proto.caffe_layers.LAYER_PARAMETER`: BVLC
master's, the fork's and this project's fields) plus any ``xxx_param`` a registered layer declares beyond it.

A type that Caffe or the fork defines but no class here implements reads like any other layer (its parameters
are checked) and fails when it is built, with a LayerError saying so; a type nobody defines is an unknown type,
and the error lists the types implemented here."""
from __future__ import annotations

from msfnet_caffe.proto import Kind, Location, Message, MessageSchema, Params, field
from msfnet_caffe.proto.caffe import Phase
from msfnet_caffe.proto.caffe_layers import (
    CAFFE_LAYER_TYPES,
    CRL_LAYER_TYPES,
    FORK_LAYER_TYPES,
    IRESNET_LAYER_TYPES,
    LAYER_PARAMETER,
    PARAM_READERS,
    layer_parameter_messages,
)

from .base import Layer, LayerError, LayerSpec

__all__ = ["build_layer", "create_layer", "layer_class", "layer_parameter_schema", "register_layer", "registered_class",
           "registered_types"]

_LAYERS: dict[str, type[Layer]] = {}
_schema_cache: MessageSchema | None = None


def register_layer(cls: type[Layer]) -> type[Layer]:
    """Class decorator: registers ``cls`` under its ``type_name`` (Caffe's REGISTER_LAYER_CLASS)."""
    global _schema_cache
    name = cls.type_name
    if not name:
        raise TypeError(f"{cls.__name__} has no type_name")
    if name in _LAYERS and _LAYERS[name] is not cls:
        raise TypeError(f"layer type {name!r} is registered twice ({_LAYERS[name].__name__}, {cls.__name__})")
    if (cls.param_field is None) != (cls.param_schema is None):
        raise TypeError(f"{cls.__name__}: param_field and param_schema go together")
    for other in _LAYERS.values():
        if other.param_field == cls.param_field and other.param_schema is not cls.param_schema and cls.param_field:
            raise TypeError(f"{cls.__name__} and {other.__name__} read {cls.param_field} with different schemas")
        theirs = _read_fields(other)
        for read, schema in _read_fields(cls).items():
            if read in theirs and theirs[read] is not schema:
                raise TypeError(f"{cls.__name__} and {other.__name__} read {read} with different schemas")
    _LAYERS[name] = cls
    _schema_cache = None
    return cls


def _read_fields(cls: type[Layer]) -> dict:
    """The LayerParameter message fields a layer class reads: its ``xxx_param`` and its extra fields."""
    fields = dict(cls.extra_param_fields)
    if cls.param_field is not None:
        fields[cls.param_field] = cls.param_schema
    return fields


def registered_types() -> list[str]:
    """The known Caffe layer types, sorted."""
    return sorted(_LAYERS)


def registered_class(type_name: str) -> type[Layer] | None:
    """The class registered for ``type_name``, or None."""
    return _LAYERS.get(type_name)


def layer_class(type_name: str, layer_name: str, location: Location, layer_index: int | None = None) -> type[Layer]:
    """The class registered for ``type_name``; a LayerError listing the known types otherwise."""
    try:
        return _LAYERS[type_name]
    except KeyError:
        raise LayerError(location, layer_name, type_name,
                         f"unknown layer type '{type_name}' (known types: {', '.join(registered_types())})",
                         layer_index=layer_index) from None


def layer_parameter_schema() -> MessageSchema:
    """LayerParameter: caffe.proto's (every field of :data:`~msfnet_caffe.proto.caffe_layers.LAYER_PARAMETER`),
    plus the message fields registered layers read that caffe.proto does not declare. A layer whose schema for a
    declared field is its own rather than caffe_layers' takes its place (each message should be declared once, in
    caffe_layers: this only keeps a layer that still declares its own working)."""
    global _schema_cache
    if _schema_cache is None:
        read: dict[str, MessageSchema] = {}
        for cls in _LAYERS.values():
            read.update(_read_fields(cls))
        specs = [field(spec.name, Kind.MESSAGE, message=read[spec.name]) if spec.name in read else spec
                 for spec in LAYER_PARAMETER.fields.values()]
        extra = [field(name, Kind.MESSAGE, message=schema) for name, schema in read.items()
                 if name not in LAYER_PARAMETER.fields]
        _schema_cache = MessageSchema(LAYER_PARAMETER.name, *specs, *extra)
    return _schema_cache


def _readers(param_field: str) -> list[str]:
    """The layer types that read ``param_field``: Caffe's and the fork's, and the registered classes."""
    types = set(PARAM_READERS.get(param_field, ()))
    types.update(c.type_name for c in _LAYERS.values() if param_field in _read_fields(c))
    return sorted(types)


def _defined_by(type_name: str) -> str | None:
    """Who defines a layer type that no class here implements: Caffe, the fork, iResNet, or nobody (None)."""
    if type_name in CAFFE_LAYER_TYPES:
        return "Caffe"
    if type_name in FORK_LAYER_TYPES:
        return "the lmb-freiburg Caffe fork (DispNet / FlowNet)"
    if type_name in IRESNET_LAYER_TYPES:
        return "iResNet's Caffe fork"
    if type_name in CRL_LAYER_TYPES:
        return "CRL's Caffe fork"
    return None


def build_layer(message: Message) -> Layer:
    """Reads one ``layer { ... }`` message through the LayerParameter schema and instantiates its class.

    Errors: SchemaError for fields that do not fit LayerParameter; LayerError as for :func:`create_layer`.
    """
    return create_layer(layer_parameter_schema().read(message))


def create_layer(layer: Params, phase: Phase | None = None, index: int | None = None) -> Layer:
    """Instantiates the class of a LayerParameter already read through :func:`layer_parameter_schema`.

    ``phase`` is the net's phase, which Caffe gives every layer (default: the LayerParameter's own); ``index``
    the layer's index in its net (what names a layer without a name in messages). A layer may have no name, as
    in Caffe (whose Net::Init never asks for one): its name is ``""``.

    Errors: LayerError for a type Caffe or the fork defines but this project does not implement, an unknown
    type, a missing type, or another type's ``xxx_param`` set on this layer.
    """
    location = layer.location
    name = layer.name
    if not layer.is_set("type"):
        raise LayerError(location, name, "?", "has no type", layer_index=index)
    if layer.type not in _LAYERS and (definer := _defined_by(layer.type)) is not None:
        raise LayerError(location, name, layer.type,
                         f"the layer type {layer.type} is defined by {definer} but not implemented here",
                         layer_index=index)
    cls = layer_class(layer.type, name, location, index)
    own = _read_fields(cls)
    param_fields = set(layer_parameter_messages()) | {read for c in _LAYERS.values() for read in _read_fields(c)}
    for param_field in sorted(param_fields):
        if param_field not in own and layer.is_set(param_field):
            raise LayerError(layer.location_of(param_field), name, layer.type,
                             f"sets {param_field}, which {layer.type} does not read "
                             f"(read by {', '.join(_readers(param_field))})", layer_index=index)
    params = None
    if cls.param_field is not None:
        params = layer[cls.param_field] if layer.is_set(cls.param_field) else cls.param_schema.defaults()
    spec = LayerSpec(name=name, type=layer.type, bottoms=tuple(layer.bottom), tops=tuple(layer.top), layer=layer,
                     params=params, location=location, phase=layer.phase if phase is None else phase, index=index)
    return cls(spec)

