"""The layer registry and the Layer base class's set-up sequence: type lookup, LayerParameter schema,
arity checks and their errors."""
from __future__ import annotations

import pytest

import msfnet_caffe.layers  # noqa: F401  (registers the layer types)
from msfnet_caffe.layers.base import Layer, LayerError
from msfnet_caffe.layers.registry import build_layer, layer_parameter_schema, register_layer, registered_types
from msfnet_caffe.layers.relu import ReLULayer
from msfnet_caffe.proto import Kind, MessageSchema, SchemaError, field, parse


def layer(text: str):
    return build_layer(parse(text, "net.prototxt")["layer"])


def test_known_types_and_schema():
    types = registered_types()
    for name in ("Convolution", "Deconvolution", "Pooling", "ReLU", "Eltwise", "Concat", "Input", "EuclideanLoss"):
        assert name in types
    fields = layer_parameter_schema().fields
    assert {"name", "type", "bottom", "top", "param", "include", "loss_weight", "convolution_param",
            "pooling_param", "relu_param", "loss_param"} <= set(fields)


def test_build_layer_spec():
    relu = layer('layer { name: "r" type: "ReLU" bottom: "a" top: "a" relu_param { negative_slope: 0.5 } }')
    assert isinstance(relu, ReLULayer)
    assert relu.spec.name == "r" and relu.spec.bottoms == ("a",) and relu.spec.tops == ("a",)
    assert relu.params.negative_slope == 0.5
    assert str(relu.spec.location) == "net.prototxt:1:7"
    defaults = layer('layer { name: "r" type: "ReLU" bottom: "a" top: "b" }')
    assert defaults.params.negative_slope == 0.0 and not defaults.params.is_set("negative_slope")


@pytest.mark.parametrize("text, error, pattern", [
    ('layer { name: "x" type: "Convolutoin" bottom: "a" top: "b" }', LayerError,
     r"net.prototxt:1:7: layer 'x' \(Convolutoin\): unknown layer type 'Convolutoin' \(known types: .*Convolution, "),
    ('layer { name: "x" bottom: "a" top: "b" }', LayerError, r"layer 'x' \(\?\): has no type"),
    ('layer { type: "ReLU" bottom: "a" top: "b" pooling_param { pool: MAX } }', LayerError,
     r"net.prototxt:1:43: layer without a name \(ReLU\): sets pooling_param, which ReLU does not read"),
    ('layer { name: "x" type: "ReLU" bottom: "a" top: "b" pooling_param { pool: MAX } }', LayerError,
     r"net.prototxt:1:53: layer 'x' \(ReLU\): sets pooling_param, which ReLU does not read \(read by Pooling\)"),
    ('layer { name: "x" type: "ReLU" bottom: "a" top: "b" transform_param { scale: 1 } }', LayerError,
     r"net.prototxt:1:53: layer 'x' \(ReLU\): sets transform_param, which ReLU does not read \(read by Data, "
     r"ImageData, "),
    ('layer { name: "x" type: "ReLU" bottom: "a" top: "b" batch_norm_param { eps: 1 } }', LayerError,
     r"net.prototxt:1:53: layer 'x' \(ReLU\): sets batch_norm_param, which ReLU does not read \(read by "
     r"BatchNorm\)"),
    ('layer { name: "x" type: "ReLU" bottom: "a" top: "b" transfrom_param { scale: 1 } }', SchemaError,
     r"net.prototxt:1:53: LayerParameter has no field 'transfrom_param'"),
    ('layer { name: "x" type: "ReLU" bottom: "a" top: "b" relu_param { slope: 1 } }', SchemaError,
     r"net.prototxt:1:66: ReLUParameter has no field 'slope'"),
])
def test_build_errors(text, error, pattern):
    with pytest.raises(error, match=pattern):
        layer(text)


def test_arity_is_checked_at_setup():
    relu = layer('layer { name: "x" type: "ReLU" bottom: "a" bottom: "b" top: "c" }')
    with pytest.raises(LayerError, match=r"layer 'x' \(ReLU\): takes exactly 1 bottom blob, got 2"):
        relu.setup([(1, 2), (1, 2)])
    concat = layer('layer { name: "c" type: "Concat" top: "c" }')
    with pytest.raises(LayerError, match=r"takes at least 1 bottom blob, got 0"):
        concat.setup([])


@pytest.mark.parametrize("text, shapes", [
    ('layer { name: "x" type: "Concat" top: "c" concat_param { axis: 1 concat_dim: 1 } }', []),
    ('layer { name: "x" type: "Slice" bottom: "a" bottom: "b" top: "c" top: "d" slice_param { axis: 0 slice_dim: 0 } }',
     [(2, 4), (2, 4)]),
    ('layer { name: "x" type: "Eltwise" top: "c" eltwise_param { coeff: 1 coeff: 2 } }', []),
    ('layer { name: "x" type: "Reshape" bottom: "a" bottom: "b" top: "c" reshape_param { shape { dim: -1 dim: -1 } } }',
     [(2, 3), (2, 3)]),
    ('layer { name: "x" type: "Dropout" bottom: "a" bottom: "b" top: "c" dropout_param { dropout_ratio: 1 } }',
     [(2,), (2,)]),
])
def test_parameters_are_checked_after_the_arity(text, shapes):
    """Caffe's SetUp order: building never checks parameters; setup checks the arity first, then LayerSetUp
    reads the parameters."""
    built = layer(text)  # bad parameters, but nothing is checked yet
    with pytest.raises(LayerError, match=r"takes (exactly|at least) 1 bottom blob"):
        built.setup(shapes)


def test_one_layer_per_file_named_after_its_type():
    """As in Caffe, each registered type has its own module, named after the type (``DummyData`` in
    ``dummy_data.py``), and its class is ``<Type>Layer``."""
    from msfnet_caffe.layers.registry import layer_class
    from msfnet_caffe.proto import Location

    modules = {}
    for name in registered_types():
        cls = layer_class(name, "x", Location("<test>", 0, 0))
        assert cls.__name__ == f"{name}Layer"
        module = cls.__module__.rsplit(".", 1)[-1]
        assert module.replace("_", "") == name.lower(), (name, module)
        assert module not in modules, (name, modules.get(module))
        modules[module] = name


def test_registration_rules():
    class Duplicate(Layer):
        type_name = "ReLU"

    with pytest.raises(TypeError, match="registered twice"):
        register_layer(Duplicate)

    class Nameless(Layer):
        pass

    with pytest.raises(TypeError, match="has no type_name"):
        register_layer(Nameless)

    class HalfDeclared(Layer):
        type_name = "HalfDeclaredForTest"
        param_field = "half_param"

    with pytest.raises(TypeError, match="param_field and param_schema go together"):
        register_layer(HalfDeclared)

    class OtherSchema(Layer):
        type_name = "OtherSchemaForTest"
        param_field = "relu_param"
        param_schema = MessageSchema("ReLUParameter", field("negative_slope", Kind.FLOAT, 0.0))

    with pytest.raises(TypeError, match="read relu_param with different schemas"):
        register_layer(OtherSchema)
    assert "HalfDeclaredForTest" not in registered_types() and "OtherSchemaForTest" not in registered_types()
