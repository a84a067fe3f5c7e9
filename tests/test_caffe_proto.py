"""caffe.proto as a whole: every LayerParameter field reads (generated from the schema, so a new field is covered
without editing this file), real-file constructs, Caffe's and the fork's layer types that are not implemented,
template variables, and the V1 ``layers { }`` upgrade."""
from __future__ import annotations

import logging

import pytest

import msfnet_caffe.layers  # noqa: F401  (registers the layer types)
from msfnet_caffe.files import caffemodel
from msfnet_caffe.layers.base import LayerError
from msfnet_caffe.layers.registry import layer_parameter_schema, registered_types
from msfnet_caffe.net import Net
from msfnet_caffe.proto import Kind, MessageSchema, Params, PrototxtSyntaxError, SchemaError, parse, to_float32
from msfnet_caffe.proto import caffe_layers as cl
from msfnet_caffe.proto.caffe import LAYER_PARAMETER_BASE, DimCheckMode, Phase
from msfnet_caffe.proto.upgrade import upgrade_net

# ------------------------------------------------------------------------------------------------------------
# Every field, generated from the declarations
# ------------------------------------------------------------------------------------------------------------

MAX_DEPTH = 4


def _sample(spec, depth: int, occurrence: int):
    """(text, expected value) of one occurrence of a field: a value that differs from the default."""
    kind = spec.kind
    if kind is Kind.MESSAGE:
        text, expected = _message(spec.message, depth + 1)
        return "{ " + text + " }", expected
    if kind in (Kind.INT32, Kind.INT64):
        value = (spec.default or 0) - 3 - occurrence
        return str(value), value
    if kind in (Kind.UINT32, Kind.UINT64):
        value = (spec.default or 0) + 3 + occurrence
        return str(value), value
    if kind in (Kind.FLOAT, Kind.DOUBLE):
        value = (spec.default or 0.0) + 0.5 + occurrence
        return repr(value), to_float32(value) if kind is Kind.FLOAT else value
    if kind is Kind.BOOL:
        value = not spec.default if spec.default is not None else True
        return ("true" if value else "false"), value
    if kind is Kind.STRING:
        value = f"{spec.name}_{occurrence}"
        return f'"{value}"', value
    members = list(spec.enum)
    default = spec.default if spec.default is not None else members[0]
    choice = next((m for m in reversed(members) if m != default), default)
    return choice.name, choice


def _message(schema: MessageSchema, depth: int = 0):
    """Prototxt text setting every field of ``schema`` (nested messages down to MAX_DEPTH, then only their
    required fields) and the values expected when it is read."""
    parts, expected = [], {}
    for spec in schema.fields.values():
        if depth >= MAX_DEPTH and not spec.required:
            continue
        count = 2 if spec.repeated else 1
        values = []
        for occurrence in range(count):
            text, value = _sample(spec, depth, occurrence)
            separator = " " if spec.kind is Kind.MESSAGE else ": "
            parts.append(f"{spec.name}{separator}{text}")
            values.append(value)
        expected[spec.name] = tuple(values) if spec.repeated else values[0]
    return " ".join(parts), expected


def _check(params: Params, expected: dict, where: str = "LayerParameter"):
    for name, value in expected.items():
        assert params.is_set(name), f"{where}.{name}"
        got = params[name]
        if isinstance(value, dict):
            _check(got, value, f"{where}.{name}")
        elif isinstance(value, tuple) and value and isinstance(value[0], dict):
            assert len(got) == len(value)
            for item, want in zip(got, value):
                _check(item, want, f"{where}.{name}")
        else:
            assert got == value, f"{where}.{name}: {got!r} != {value!r}"
            if isinstance(value, bool) or hasattr(value, "name"):
                assert type(got) is type(value) or (isinstance(value, tuple)), f"{where}.{name}"


def test_every_layer_parameter_field_reads_with_its_value():
    schema = layer_parameter_schema()
    assert set(cl.LAYER_PARAMETER.fields) <= set(schema.fields)
    text, expected = _message(schema)
    assert set(expected) == set(schema.fields)
    params = schema.read(parse(f"layer {{ {text} }}", "every.prototxt")["layer"])
    _check(params, expected)


def test_every_v1_layer_field_reads():
    text, expected = _message(cl.V1_LAYER_PARAMETER)
    params = cl.V1_LAYER_PARAMETER.read(parse(f"layers {{ {text} }}", "v1.prototxt")["layers"])
    _check(params, expected, "V1LayerParameter")


def _all_messages() -> list[MessageSchema]:
    seen: dict[str, MessageSchema] = {}

    def visit(schema: MessageSchema):
        if id(schema) in {id(s) for s in seen.values()}:
            return
        seen[f"{schema.name}#{len(seen)}"] = schema
        for spec in schema.fields.values():
            if spec.kind is Kind.MESSAGE:
                visit(spec.message)

    visit(cl.LAYER_PARAMETER)
    visit(cl.V1_LAYER_PARAMETER)
    return list(seen.values())


def test_an_empty_layer_reads_every_default():
    params = layer_parameter_schema().read(parse("layer { }", "empty.prototxt")["layer"])
    for name, spec in params.schema.fields.items():
        assert not params.is_set(name)
        assert params[name] == (() if spec.repeated else spec.default)
    for schema in _all_messages():
        defaults = schema.defaults()
        for name, spec in schema.fields.items():
            if spec.kind is Kind.ENUM and spec.default is not None:
                assert isinstance(spec.default, spec.enum), (schema.name, name)
            if spec.kind is Kind.MESSAGE:
                assert defaults[name] in (None, ()), (schema.name, name)


def test_declaration_counts_and_one_declaration_per_message():
    """Each message name has one declaration (the same object wherever it is used)."""
    by_name: dict[str, MessageSchema] = {}
    for schema in _all_messages():
        assert by_name.setdefault(schema.name, schema) is schema, schema.name
    messages = cl.layer_parameter_messages()
    assert len(messages) == 48 + 14 + 1  # BVLC master's xxx_param (with transform_param), the forks', ours
    assert "loss_param" in cl.LAYER_PARAMETER.fields and "blobs" in cl.LAYER_PARAMETER.fields
    assert list(cl.LAYER_PARAMETER.fields)[:len(LAYER_PARAMETER_BASE.fields)] == list(LAYER_PARAMETER_BASE.fields)


# The lmb-freiburg fork's own messages as its caffe.proto declares them (the later version, with accum_param,
# black_augmentation_param and ResampleParameter.factor): field name, caffe.proto type, default (None: no default
# written there, or repeated), in declaration order. The generated test above reads every field; this one pins
# the names, types and defaults to the fork's declaration.
FORK_DECLARATIONS = {
    "AccumParameter": [("top_height", "uint32", 0), ("top_width", "uint32", 0),
                       ("size_divisible_by", "uint32", 0), ("have_reference", "bool", False)],
    "BlackAugmentationParameter": [("black", "RandomGeneratorParameter", None),
                                   ("border", "RandomGeneratorParameter", None)],
    "RandomGeneratorParameter": [("rand_type", "string", "uniform"), ("exp", "bool", False), ("mean", "float", 0.0),
                                 ("spread", "float", 0.0), ("prob", "float", 1.0), ("apply_schedule", "bool", True),
                                 ("discretize", "bool", False), ("multiplier", "float", 1.0)],
    "L1LossParameter": [("l2_per_location", "bool", False), ("l2_prescale_by_channels", "bool", False),
                        ("normalize_by_num_entries", "bool", False), ("epsilon", "float", 1e-2),
                        ("plateau", "float", 0.0)],
    "CorrelationParameter": [("pad", "uint32", 0), ("kernel_size", "uint32", None),
                             ("max_displacement", "uint32", None), ("stride_1", "uint32", 1),
                             ("stride_2", "uint32", 1), ("single_direction", "int32", 0), ("do_abs", "bool", False),
                             ("correlation_type", "CorrelationType", 0)],
    "DownsampleParameter": [("top_height", "uint32", 0), ("top_width", "uint32", 0)],
    "ReaderParameter": [("file", "string", None), ("num", "uint32", 1)],
    "WriterParameter": [("file", "string", ""), ("folder", "string", ""), ("prefix", "string", ""),
                        ("suffix", "string", ""), ("normalize", "bool", False), ("scale", "float", 1.0)],
    "ResampleParameter": [("antialias", "bool", True), ("width", "uint32", None), ("height", "uint32", None),
                          ("type", "ResampleType", 2), ("factor", "float", 1.0)],
    "MeanParameter": [("operation", "MeanOperation", None), ("file", "string", None), ("value", "float", None),
                      ("mean_scale", "float", 1.0), ("input_scale", "float", 1.0), ("output_scale", "float", 1.0)],
    "CoeffScheduleParameter": [("half_life", "float", 1.0), ("initial_coeff", "float", 1.0),
                               ("final_coeff", "float", 1.0)],
    "FlowWarpParameter": [("fill_value", "FillParameter", 1)],
    "LpqLossParameter": [("l2_prescale_by_channels", "bool", False), ("normalize_by_num_entries", "bool", False),
                         ("p_epsilon", "float", 0.0), ("q_epsilon", "float", 1e-2),
                         ("pq_episode_starts_at_iter", "uint32", None), ("p", "float", None), ("q", "float", None)],
}
# LayerParameter's fields that the fork adds to BVLC's, in its order (reshape_every_iter last, as printed there).
FORK_LAYER_FIELDS = ["coeff_schedule_param", "augmentation_param", "correlation_param", "l1_loss_param", "writer_param",
                     "reader_param", "mean_param", "resample_param", "downsample_param", "lpq_loss_param",
                     "flow_warp_param", "accum_param", "black_augmentation_param", "reshape_every_iter"]


def test_the_forks_messages_have_its_fields_types_and_defaults():
    messages = {schema.name: schema for schema in _all_messages()}
    for name, declared in FORK_DECLARATIONS.items():
        schema = messages[name]
        assert [(f.name, f.type_name) for f in schema.fields.values()] == [(n, t) for n, t, _ in declared], name
        for field_name, _, default in declared:
            if default is not None:
                assert schema.fields[field_name].default == default, (name, field_name)
    fields = list(cl.LAYER_PARAMETER.fields)
    assert [f for f in fields if f in FORK_LAYER_FIELDS] == FORK_LAYER_FIELDS
    assert cl.LAYER_PARAMETER.fields["black_augmentation_param"].message is cl.BLACK_AUGMENTATION_PARAMETER
    assert cl.PARAM_READERS["black_augmentation_param"] == ("BlackAugmentation",)
    assert "channel_norm_param" not in fields  # the fork's ChannelNorm reads no parameter message


def test_the_forks_later_fields_read_from_text():
    text = """
layer { name: "b" type: "BlackAugmentation" bottom: "img0" bottom: "img1" top: "a0" top: "a1"
  black_augmentation_param { black { rand_type: "bernoulli" prob: 0.1 } border { rand_type: "uniform" spread: 0.2 } } }
layer { name: "r" type: "Resample" bottom: "a" top: "b" resample_param { factor: 0.5 type: LINEAR } }
layer { name: "l" type: "L1Loss" bottom: "a" bottom: "b" top: "loss" l1_loss_param { l2_per_location: true
  l2_prescale_by_channels: true } }
"""
    black, resample, l1 = _layers(text)
    assert black.black_augmentation_param.black.rand_type == "bernoulli"
    assert black.black_augmentation_param.black.prob == to_float32(0.1)
    assert black.black_augmentation_param.border.spread == to_float32(0.2)
    assert black.black_augmentation_param.border.apply_schedule is True
    assert resample.resample_param.factor == 0.5 and resample.resample_param.antialias is True
    assert l1.l1_loss_param.l2_prescale_by_channels is True


@pytest.mark.parametrize("layer, written, reason", [
    ('type: "L1Loss" bottom: "data" top: "out" l1_loss_param { l2_per_location: true l2_prescale_by_channels: true }',
     "l2_prescale_by_channels", "(L1Loss): l1_loss_param.l2_prescale_by_channels: true is not implemented here"),
])
def test_the_forks_fields_that_are_not_implemented_are_refused_where_written(layer, written, reason):
    line = f'layer {{ name: "x" {layer} }}'
    text = 'layer { name: "data" type: "Input" top: "data" input_param { shape { dim: 1 dim: 2 dim: 3 dim: 3 } } }\n'
    with pytest.raises(LayerError) as info:
        Net(text + line, "TEST")
    assert str(info.value) == f"<string>:2:{line.index(written) + 1}: layer 'x' {reason}"
    default = line.replace("by_channels: true", "by_channels: false")
    assert Net(text + default, "TEST").layer_names == ["data", "x"]


# ------------------------------------------------------------------------------------------------------------
# Hand-written, realistic values
# ------------------------------------------------------------------------------------------------------------

REALISTIC = """
layer {
  name: "img0s_aug"
  type: "DataAugmentation"
  bottom: "img0s"
  top: "img0_aug"
  top: "blob5"
  propagate_down: false
  augmentation_param {
    max_multiplier: 1
    augment_during_test: false
    recompute_mean: 1000
    mean_per_pixel: false
    translate { rand_type: "uniform_bernoulli" exp: false mean: 0 spread: 0.4 prob: 1.0 }
    zoom { rand_type: "uniform_bernoulli" exp: true mean: 0.2 spread: 0.4 prob: 1.0 }
    squeeze { rand_type: "uniform_bernoulli" exp: true mean: 0 spread: 0.3 prob: 1.0 }
    lmult_pow { rand_type: "uniform_bernoulli" exp: true mean: -0.2 spread: 0.4 prob: 1.0 }
    col_rotate { rand_type: "uniform_bernoulli" exp: false mean: 0 spread: 1 prob: 1.0 }
    noise { rand_type: "uniform_bernoulli" exp: false mean: 0.03 spread: 0.03 prob: 1.0 }
    crop_width: 768
    crop_height: 384
  }
  coeff_schedule_param { half_life: 50000 initial_coeff: 0.5 final_coeff: 1 }
  include { phase: TRAIN }
}
layer {
  name: "data"
  type: "Data"
  top: "img0" top: "img1" top: "disp"
  data_param {
    source: "../data/FlyingThings3D_release_TRAIN_lmdb"
    batch_size: 4
    backend: LMDB
    rand_permute: true
    rand_permute_seed: 77
    slice_point: 3
    slice_point: 6
    encoding: UINT8
    encoding: UINT8
    encoding: UINT16FLOW
    verbose: true
  }
  transform_param { mirror: true crop_size: 227 mean_value: 104 mean_value: 117 mean_value: 123 }
}
layer {
  name: "bn" type: "BatchNorm" bottom: "x" top: "x"
  batch_norm_param { use_global_stats: true }
  param { lr_mult: 0 } param { lr_mult: 0 } param { lr_mult: 0 }
  blobs { shape { dim: 2 } data: 0.5 data: -1.5 }
  blobs { num: 1 channels: 2 height: 1 width: 1 double_data: 2.25 double_data: 3 }
  phase: TEST
  reshape_every_iter: false
}
layer { name: "r" type: "Resample" bottom: "a" top: "b" resample_param { width: 960 height: 540 type: CUBIC } }
layer { name: "w" type: "FlowWarp" bottom: "a" bottom: "f" top: "b" flow_warp_param { fill_value: NOT_A_NUMBER } }
layer { name: "o" type: "PFMWriter" bottom: "disp" writer_param { folder: "out" prefix: "disp-" suffix: ".pfm" } }
layer { name: "c" type: "Clip" bottom: "a" top: "b" clip_param { min: -1 max: 1 } }
"""


def _layers(text: str):
    schema = layer_parameter_schema()
    return [schema.read(m) for m in parse(text, "real.prototxt").get_all("layer")]


def test_realistic_values_and_defaults():
    aug, data, bn, resample, warp, writer, clip = _layers(REALISTIC)
    a = aug.augmentation_param
    assert (a.crop_width, a.crop_height, a.recompute_mean, a.mean_per_pixel) == (768, 384, 1000, False)
    assert a.mode == "add" and a.max_multiplier == 1.0 and a.mirror is None
    assert a.zoom.exp is True and a.zoom.mean == pytest.approx(0.2) and a.zoom.discretize is False
    assert a.lmult_pow.mean == pytest.approx(-0.2) and a.noise.multiplier == 1.0
    assert aug.coeff_schedule_param.half_life == 50000.0 and aug.propagate_down == (False,)
    assert aug.include[0].phase is Phase.TRAIN
    d = data.data_param
    assert d.backend is cl.DB.LMDB and d.batch_size == 4 and d.rand_permute and d.rand_permute_seed == 77
    assert d.encoding == (cl.CHANNELENCODING.UINT8, cl.CHANNELENCODING.UINT8, cl.CHANNELENCODING.UINT16FLOW)
    assert d.slice_point == (3, 6) and d.range_end == -1 and d.prefetch == 4
    assert data.transform_param.mean_value == (104.0, 117.0, 123.0) and data.transform_param.scale == 1.0
    assert bn.batch_norm_param.use_global_stats is True and bn.batch_norm_param.eps == pytest.approx(1e-5)
    assert [p.lr_mult for p in bn.param] == [0.0, 0.0, 0.0] and bn.param[0].share_mode is DimCheckMode.STRICT
    assert bn.blobs[0].shape.dim == (2,) and bn.blobs[0].data == (0.5, -1.5)
    assert (bn.blobs[1].channels, bn.blobs[1].double_data) == (2, (2.25, 3.0))
    assert bn.phase is Phase.TEST and bn.reshape_every_iter is False and data.reshape_every_iter is True
    # (by name: a layer that still declares its own message brings its own enum class)
    assert resample.resample_param.type.name == "CUBIC" and resample.resample_param.antialias is True
    assert warp.flow_warp_param.fill_value.name == "NOT_A_NUMBER"
    assert writer.writer_param.scale == 1.0 and writer.writer_param.suffix == ".pfm"
    assert (clip.clip_param.min, clip.clip_param.max) == (-1.0, 1.0)


@pytest.mark.parametrize("text, pattern", [
    ("layer { name: 'a' type: 'DataAugmentation'\n  augmentation_param { crop_widht: 768 } }",
     r"^real.prototxt:2:24: AugmentationParameter has no field 'crop_widht' \(its fields: crop_width, "),
    ("layer { name: 'a'\n augmentation_param {\n  zoom { rand_tpye: 'uniform' } } }",
     r"^real.prototxt:3:10: RandomGeneratorParameter has no field 'rand_tpye'"),
    ("layer { name: 'a' resample_param { type: BILINEAR } }",
     r"^real.prototxt:1:36: field 'type' of ResampleParameter must be one of NEAREST, LINEAR, CUBIC, AREA"),
    ("layer { name: 'a' data_param { encoding: UINT32 } }", r"^real.prototxt:1:32: field 'encoding'"),
    ("layer { name: 'a' clip_param { min: 0 } }", r"^real.prototxt:1:30: ClipParameter is missing its required "
                                                  r"field 'max'"),
    ("layer { name: 'a' reader_param { num: 2 } }", r"ReaderParameter is missing its required field 'file'"),
    ("layer { name: 'a' blobs { shape { dims: 2 } } }", r"^real.prototxt:1:35: BlobShape has no field 'dims'"),
])
def test_misspelt_or_mistyped_fields_are_located(text, pattern):
    with pytest.raises(SchemaError, match=pattern):
        _layers(text)


# ------------------------------------------------------------------------------------------------------------
# Layer types: defined by Caffe or the fork but not implemented here
# ------------------------------------------------------------------------------------------------------------

BVLC_STYLE = """name: "CaffeNetLike"
layer {
  name: "data"
  type: "Input"
  top: "data"
  input_param { shape { dim: 2 dim: 3 dim: 8 dim: 8 } }
}
layer {
  name: "conv1"
  type: "Convolution"
  bottom: "data"
  top: "conv1"
  convolution_param { num_output: 4 kernel_size: 3 }
}
layer {
  name: "conv1_bn"
  type: "{type}"
  bottom: "conv1"
  top: "conv1"
{param}
}
"""

UNIMPLEMENTED = [
    ("Data", 'data_param { source: "train_lmdb" batch_size: 64 backend: LMDB }', "Caffe"),
    ("Accuracy", "accuracy_param { top_k: 5 }", "Caffe"),
    ("BatchNorm", "batch_norm_param { use_global_stats: false }", "Caffe"),
    ("InnerProduct", 'inner_product_param { num_output: 10 weight_filler { type: "xavier" } }', "Caffe"),
    ("Softmax", "softmax_param { axis: 1 }", "Caffe"),
    ("LRN", "lrn_param { local_size: 5 alpha: 0.0001 beta: 0.75 }", "Caffe"),
    ("ChannelNorm", "", "the lmb-freiburg Caffe fork (DispNet / FlowNet)"),
    ("LpqLoss", "lpq_loss_param { p: 2 q: 0.4 pq_episode_starts_at_iter: 0 }",
     "the lmb-freiburg Caffe fork (DispNet / FlowNet)"),
]


@pytest.mark.parametrize("type_name, param, definer", UNIMPLEMENTED)
def test_caffe_types_not_implemented_here_fail_at_net_build(tmp_path, type_name, param, definer):
    assert type_name not in registered_types()  # once implemented, it belongs in another test
    path = tmp_path / "net.prototxt"
    path.write_text(BVLC_STYLE.replace("{type}", type_name).replace("{param}", f"  {param}"))
    with pytest.raises(LayerError) as info:
        Net(path, "TEST")
    assert str(info.value) == (f"{path}:15:7: layer 'conv1_bn' ({type_name}): the layer type {type_name} is "
                               f"defined by {definer} but not implemented here")


def test_a_not_implemented_type_in_an_excluded_layer_is_never_built():
    text = BVLC_STYLE.replace("{type}", "BatchNorm").replace("{param}", "  include { phase: TRAIN }")
    assert Net(text, "TEST").layer_names == ["data", "conv1"]


def test_a_truly_unknown_type_lists_the_known_types():
    text = BVLC_STYLE.replace("{type}", "BatchNrom").replace("{param}", "")
    with pytest.raises(LayerError, match=r"layer 'conv1_bn' \(BatchNrom\): unknown layer type 'BatchNrom' "
                                         r"\(known types: AbsVal, .*Convolution, "):
        Net(text, "TEST")


def test_layer_type_facts_are_consistent():
    known = (cl.CAFFE_LAYER_TYPES | cl.FORK_LAYER_TYPES | cl.IRESNET_LAYER_TYPES | cl.CRL_LAYER_TYPES
             | {"StereoData", "DisparityWarp"})
    assert set(registered_types()) <= known
    assert not cl.CAFFE_LAYER_TYPES & cl.FORK_LAYER_TYPES and not cl.IRESNET_LAYER_TYPES & cl.FORK_LAYER_TYPES
    assert not cl.CRL_LAYER_TYPES & (cl.CAFFE_LAYER_TYPES | cl.FORK_LAYER_TYPES | cl.IRESNET_LAYER_TYPES)
    assert set(cl.PARAM_READERS) == set(cl.layer_parameter_messages())
    for readers in cl.PARAM_READERS.values():
        assert set(readers) <= known
    assert {t for t in cl.V1_LAYER_TYPES.values() if t} <= cl.CAFFE_LAYER_TYPES
    assert set(cl.V0_LAYER_TYPES.values()) <= cl.CAFFE_LAYER_TYPES
    assert {m.value: cl.V1_LAYER_TYPES[m.value] for m in cl.V1LayerType}  # every V1 number has its string
    assert caffemodel.V1_LAYER_TYPES is cl.V1_LAYER_TYPES and caffemodel.V0_LAYER_TYPES is cl.V0_LAYER_TYPES


@pytest.mark.parametrize("type_name", ["Convolution", "Deconvolution", "Pooling", "ReLU", "NegReLU", "Sigmoid",
                                       "TanH", "Power", "Scale", "Eltwise", "Concat", "Slice", "Flatten", "Reshape",
                                       "Crop", "Dropout", "Input", "DummyData", "Correlation1D", "L1Loss",
                                       "Downsample", "StereoData"])
def test_layers_read_the_caffe_proto_declaration(type_name):
    """The messages these layers read are declared once, in caffe_layers, and the layers use that declaration."""
    from msfnet_caffe.layers.registry import layer_class
    from msfnet_caffe.proto import Location

    cls = layer_class(type_name, "x", Location("<test>", 0, 0))
    assert cls.param_schema is cl.LAYER_PARAMETER.fields[cls.param_field].message


# ------------------------------------------------------------------------------------------------------------
# Template variables
# ------------------------------------------------------------------------------------------------------------

def test_an_unsubstituted_template_variable_is_a_located_error(tmp_path):
    path = tmp_path / "deploy.tpl.prototxt"
    path.write_text('layer {\n  name: "aug"\n  augmentation_param {\n    crop_width: $TARGET_WIDTH\n  }\n}\n')
    with pytest.raises(PrototxtSyntaxError) as info:
        Net(path)
    assert str(info.value).startswith(f"{path}:4:17: unsubstituted template variable $TARGET_WIDTH: ")
    # Substituted, the same text reads (and fails later, for the layer's missing type).
    substituted = path.read_text().replace("$TARGET_WIDTH", "768")
    with pytest.raises(LayerError, match=r"has no type"):
        Net(substituted)


# ------------------------------------------------------------------------------------------------------------
# V1 `layers { }` files
# ------------------------------------------------------------------------------------------------------------

V1_NET = """name: "LegacyNet"
input: "data"
input_dim: 1 input_dim: 3 input_dim: 6 input_dim: 6
layers {
  name: "conv1"
  type: CONVOLUTION
  bottom: "data"
  top: "conv1"
  blobs_lr: 1
  blobs_lr: 2
  weight_decay: 1
  weight_decay: 0
  param: "shared_w"
  convolution_param { num_output: 3 kernel_size: 3 weight_filler { type: "gaussian" std: 0.01 } }
}
layers { name: "relu1" type: RELU bottom: "conv1" top: "conv1" relu_param { negative_slope: 0.1 } }
layers {
  name: "conv2"
  type: 4
  bottom: "conv1"
  top: "conv2"
  param: "shared_w"
  blobs_lr: 1
  convolution_param { num_output: 3 kernel_size: 3 bias_term: false }
  include { phase: TEST }
}
layers { name: "pool" type: POOLING bottom: "conv2" top: "pool" pooling_param { pool: AVE kernel_size: 2 } }
layers { name: "loss" type: EUCLIDEAN_LOSS bottom: "pool" bottom: "pool" top: "loss" loss_weight: 0.5 }
"""


def test_a_v1_file_upgrades_and_builds(caplog):
    with caplog.at_level(logging.INFO, logger="msfnet_caffe.proto.upgrade"):
        net = Net(V1_NET, "TEST")
    messages = [r.getMessage() for r in caplog.records if r.name == "msfnet_caffe.proto.upgrade"]
    assert messages == ["Attempting to upgrade input file specified using deprecated V1LayerParameter: <string>",
                        "Successfully upgraded file specified using deprecated V1LayerParameter"]
    assert net.layer_names == ["conv1", "relu1", "conv2", "pool", "loss"]
    assert [type(layer).__name__ for layer in net.layers] == ["ConvolutionLayer", "ReLULayer", "ConvolutionLayer",
                                                              "PoolingLayer", "EuclideanLossLayer"]
    assert net.layer("relu1").params.negative_slope == pytest.approx(0.1)
    infos = {(i.layer, i.index): (i.lr_mult, i.decay_mult) for i in net.learnable_params()}
    assert infos[("conv1", 0)] == (1.0, 1.0) and infos[("conv1", 1)] == (2.0, 0.0)
    assert net.params["conv1"][0] is net.params["conv2"][0]  # param: "shared_w" became param { name: }
    assert net.loss_weights == {"loss": 0.5}
    conv2 = layer_parameter_schema().read(upgrade_net(parse(V1_NET)).get_all("layer")[2])
    assert conv2.include[0].phase is Phase.TEST  # include rules carried over


def test_the_upgraded_tree_keeps_locations_and_moves_data_transformations():
    text = ("layers {\n  name: 'd' type: DATA top: 'x'\n  data_param { source: 'db' scale: 0.5 mirror: true }\n"
            "  transform_param { crop_size: 7 }\n  param: 'p' blob_share_mode: PERMISSIVE\n}\n")
    original = parse(text, "v1.prototxt")
    upgraded = upgrade_net(original)
    assert original.has("layers") and not upgraded.has("layers")  # the input is not modified
    layer = layer_parameter_schema().read(upgraded["layer"])
    assert layer.type == "Data" and str(layer.location_of("type")) == "v1.prototxt:2:13"
    assert layer.data_param.source == "db" and not layer.data_param.is_set("scale")
    t = layer.transform_param
    assert (t.crop_size, t.scale, t.mirror) == (7, 0.5, True)
    assert str(t.location_of("scale")) == "v1.prototxt:3:29"
    assert layer.param[0].name == "p" and layer.param[0].share_mode is DimCheckMode.PERMISSIVE
    assert upgrade_net(parse("layer { name: 'x' }")) is not None


@pytest.mark.parametrize("text, pattern", [
    ("layer { name: 'a' }\nlayers { name: 'b' }", r"^v1.prototxt:2:1: the net gives both 'layer' and legacy 'layers'"),
    ("layers {\n  name: 'b' type: CONVOLUTOIN }", r"^v1.prototxt:2:13: field 'type' of V1LayerParameter must be one "
                                                  r"of NONE, ABSVAL, "),
    ("layers {\n  name: 'b' blob_lr: 1 }", r"^v1.prototxt:2:13: V1LayerParameter has no field 'blob_lr'"),
    ("layers {\n  layer { name: 'old' type: 'conv' num_output: 4 } }", r"^v1.prototxt:2:3: a V0 layer "
                                                                        r"\(layers \{ layer \{ \.\.\. \} \}"),
])
def test_what_cannot_be_upgraded_is_refused_with_one_located_error(text, pattern):
    with pytest.raises(SchemaError, match=pattern):
        Net(parse(text, "v1.prototxt"))
