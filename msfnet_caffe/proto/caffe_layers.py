"""caffe.proto's LayerParameter with every per-layer parameter message: BVLC Caffe master's, the lmb-freiburg
fork's (DispNet / FlowNet 2.0, ``lmb-freiburg/flownet2``; with ``accum_param``, ``black_augmentation_param`` and
ResampleParameter's ``factor`` of its later caffe.proto, and iResNet's ``random_crop_param``, so that the published
stereo files read) and this project's own, declared by the rules of
:mod:`msfnet_caffe.proto.caffe` (which holds the messages every part of the project shares).

What is here:

- the enums and the ``xxx_param`` messages, in the order LayerParameter lists its fields, then the fork's, then
  this project's; :data:`LAYER_PARAMETER` is the whole of LayerParameter (the layer registry reads every
  ``layer { }`` through it, so any field of any Caffe-era file is known, and a misspelt one is located);
- where BVLC and the fork declare the same message differently, the union, with the fork's fields marked
  ``# fork``;
- :data:`V1_LAYER_PARAMETER` (the legacy ``layers { }`` message) and the tables that upgrade it:
  :data:`V1_LAYER_TYPES` (V1 type number to type string) and :data:`V0_LAYER_TYPES` (V0 type string to type
  string), as ``upgrade_proto.cpp`` maps them;
- facts about layer types: :data:`CAFFE_LAYER_TYPES` (the types BVLC master registers),
  :data:`FORK_LAYER_TYPES` (the fork's), :data:`IRESNET_LAYER_TYPES` (iResNet's, whose published training files
  build on the fork), :data:`CRL_LAYER_TYPES` (CRL's, on the fork too), :data:`PARAM_READERS` (which types read
  which ``xxx_param``).

An enum that several messages declare with the same names and numbers (``Engine``, ``PoolMethod``) is one
class; ConvolutionParameter's and PoolingParameter's own ``Engine`` keep the names the layers had
(``ConvolutionEngine``, ``PoolingEngine``). Where caffe.proto gives no default the type's zero value is the
default, or None where the layer needs to know whether the field was written (``has_xxx()``).
"""
from __future__ import annotations

import enum

from .caffe import (
    BLOB_PROTO,
    BLOB_SHAPE,
    FILLER_PARAMETER,
    LAYER_PARAMETER_BASE,
    LOSS_PARAMETER,
    NET_STATE_RULE,
    DimCheckMode,
)
from .schema import Kind, MessageSchema, field

__all__ = [
    "CAFFE_LAYER_TYPES",
    "CRL_LAYER_TYPES",
    "FORK_LAYER_TYPES",
    "IRESNET_LAYER_TYPES",
    "LAYER_PARAMETER",
    "PARAM_READERS",
    "V0_LAYER_PARAMETER",
    "V0_LAYER_TYPES",
    "V1_LAYER_PARAMETER",
    "V1_LAYER_TYPES",
    "V1_PARAM_FIELDS",
    "CHANNELENCODING",
    "ConvolutionEngine",
    "CorrelationType",
    "DB",
    "Dataset",
    "EltwiseOp",
    "Engine",
    "FillParameter",
    "MeanOperation",
    "Norm",
    "NormRegion",
    "Pass",
    "PoolMethod",
    "PoolingEngine",
    "RANDPERMORDER",
    "ReductionOp",
    "ResampleType",
    "RoundMode",
    "Split",
    "V1LayerType",
    "layer_parameter_messages",
]


# ---------------------------------------------------------------------------------------------------------------
# Enums
# ---------------------------------------------------------------------------------------------------------------

class Engine(enum.IntEnum):
    """The ``Engine`` enum of ReLUParameter, SigmoidParameter, TanHParameter, SoftmaxParameter, LRNParameter and
    SPPParameter (each declares its own, all with these names and numbers). Accepted; it changes nothing here."""

    DEFAULT = 0
    CAFFE = 1
    CUDNN = 2


class ConvolutionEngine(enum.IntEnum):
    """ConvolutionParameter.Engine (no effect here: every engine computes the same function)."""

    DEFAULT = 0
    CAFFE = 1
    CUDNN = 2


class PoolingEngine(enum.IntEnum):
    """PoolingParameter.Engine (no effect here)."""

    DEFAULT = 0
    CAFFE = 1
    CUDNN = 2


class PoolMethod(enum.IntEnum):
    """PoolingParameter.PoolMethod (also SPPParameter's and V0LayerParameter's, same names and numbers)."""

    MAX = 0
    AVE = 1
    STOCHASTIC = 2


class RoundMode(enum.IntEnum):
    """PoolingParameter.RoundMode: how the output size is rounded."""

    CEIL = 0
    FLOOR = 1


class EltwiseOp(enum.IntEnum):
    """EltwiseParameter.EltwiseOp."""

    PROD = 0
    SUM = 1
    MAX = 2


class DB(enum.IntEnum):
    """DataParameter.DB."""

    LEVELDB = 0
    LMDB = 1


class CHANNELENCODING(enum.IntEnum):
    """DataParameter.CHANNELENCODING (the fork's)."""

    UINT8 = 1
    UINT16FLOW = 2
    BOOL1 = 3


class RANDPERMORDER(enum.IntEnum):
    """DataParameter.RANDPERMORDER (the fork's)."""

    FIRST_PERMUTE_THEN_RANGE = 0
    FIRST_RANGE_THEN_PERMUTE = 1


class Norm(enum.IntEnum):
    """HingeLossParameter.Norm."""

    L1 = 1
    L2 = 2


class NormRegion(enum.IntEnum):
    """LRNParameter.NormRegion."""

    ACROSS_CHANNELS = 0
    WITHIN_CHANNEL = 1


class ReductionOp(enum.IntEnum):
    """ReductionParameter.ReductionOp."""

    SUM = 1
    ASUM = 2
    SUMSQ = 3
    MEAN = 4


class CorrelationType(enum.IntEnum):
    """CorrelationParameter.CorrelationType (the fork's); the operator's own argument type is
    :class:`msfnet_caffe.ops.CorrelationType`, with the same names and numbers."""

    MULTIPLY = 0
    SUBTRACT = 1


class ResampleType(enum.IntEnum):
    """ResampleParameter.ResampleType (the fork's)."""

    NEAREST = 1
    LINEAR = 2
    CUBIC = 3
    AREA = 4


class FillParameter(enum.IntEnum):
    """FlowWarpParameter.FillParameter (the fork's): what a sample from outside the image becomes."""

    ZERO = 1
    NOT_A_NUMBER = 2


class MeanOperation(enum.IntEnum):
    """MeanParameter.MeanOperation (the fork's)."""

    ADD = 1
    SUBTRACT = 4


class Dataset(enum.IntEnum):
    """StereoDataParameter.Dataset (this project's)."""

    SYNTHETIC = 0
    SCENEFLOW = 1
    KITTI2015 = 2


class Split(enum.IntEnum):
    """StereoDataParameter.Split (this project's)."""

    TRAIN = 0
    TEST = 1


class Pass(enum.IntEnum):
    """StereoDataParameter.Pass (this project's)."""

    CLEAN = 0
    FINAL = 1


class V1LayerType(enum.IntEnum):
    """V1LayerParameter.LayerType: the legacy ``type: CONVOLUTION`` of ``layers { }`` (see :data:`V1_LAYER_TYPES`
    for the type strings they upgrade to)."""

    NONE = 0
    ABSVAL = 35
    ACCURACY = 1
    ARGMAX = 30
    BNLL = 2
    CONCAT = 3
    CONTRASTIVE_LOSS = 37
    CONVOLUTION = 4
    DATA = 5
    DECONVOLUTION = 39
    DROPOUT = 6
    DUMMY_DATA = 32
    EUCLIDEAN_LOSS = 7
    ELTWISE = 25
    EXP = 38
    FLATTEN = 8
    HDF5_DATA = 9
    HDF5_OUTPUT = 10
    HINGE_LOSS = 28
    IM2COL = 11
    IMAGE_DATA = 12
    INFOGAIN_LOSS = 13
    INNER_PRODUCT = 14
    LRN = 15
    MEMORY_DATA = 29
    MULTINOMIAL_LOGISTIC_LOSS = 16
    MVN = 34
    POOLING = 17
    POWER = 26
    RELU = 18
    SIGMOID = 19
    SIGMOID_CROSS_ENTROPY_LOSS = 27
    SILENCE = 36
    SOFTMAX = 20
    SOFTMAX_LOSS = 21
    SPLIT = 22
    SLICE = 33
    TANH = 23
    WINDOW_DATA = 24
    THRESHOLD = 31


# ---------------------------------------------------------------------------------------------------------------
# BVLC master's per-layer messages, in LayerParameter's order
# ---------------------------------------------------------------------------------------------------------------

TRANSFORMATION_PARAMETER = MessageSchema(
    "TransformationParameter",
    field("scale", Kind.FLOAT, 1.0),
    field("mirror", Kind.BOOL, False),
    field("crop_size", Kind.UINT32, 0),
    field("mean_file", Kind.STRING, ""),
    field("mean_value", Kind.FLOAT, repeated=True),
    field("force_color", Kind.BOOL, False),
    field("force_gray", Kind.BOOL, False),
)

ACCURACY_PARAMETER = MessageSchema(
    "AccuracyParameter",
    field("top_k", Kind.UINT32, 1),
    field("axis", Kind.INT32, 1),
    field("ignore_label", Kind.INT32, None),
)

ARGMAX_PARAMETER = MessageSchema(
    "ArgMaxParameter",
    field("out_max_val", Kind.BOOL, False),
    field("top_k", Kind.UINT32, 1),
    field("axis", Kind.INT32, None),
)

BATCH_NORM_PARAMETER = MessageSchema(
    "BatchNormParameter",
    field("use_global_stats", Kind.BOOL, None),
    field("moving_average_fraction", Kind.FLOAT, 0.999),
    field("eps", Kind.FLOAT, 1e-5),
)

BIAS_PARAMETER = MessageSchema(
    "BiasParameter",
    field("axis", Kind.INT32, 1),
    field("num_axes", Kind.INT32, 1),
    field("filler", Kind.MESSAGE, message=FILLER_PARAMETER),
)

CLIP_PARAMETER = MessageSchema(
    "ClipParameter",
    field("min", Kind.FLOAT, 0.0, required=True),
    field("max", Kind.FLOAT, 0.0, required=True),
)

CONCAT_PARAMETER = MessageSchema(
    "ConcatParameter",
    field("axis", Kind.INT32, 1),
    field("concat_dim", Kind.UINT32, 1),
)

CONTRASTIVE_LOSS_PARAMETER = MessageSchema(
    "ContrastiveLossParameter",
    field("margin", Kind.FLOAT, 1.0),
    field("legacy_version", Kind.BOOL, False),
)

# Field for field as caffe.proto (defaults: caffe.proto's, else the type's zero value).
CONVOLUTION_PARAMETER = MessageSchema(
    "ConvolutionParameter",
    field("num_output", Kind.UINT32, 0),
    field("bias_term", Kind.BOOL, True),
    field("pad", Kind.UINT32, repeated=True),
    field("kernel_size", Kind.UINT32, repeated=True),
    field("stride", Kind.UINT32, repeated=True),
    field("dilation", Kind.UINT32, repeated=True),
    field("pad_h", Kind.UINT32, 0),
    field("pad_w", Kind.UINT32, 0),
    field("kernel_h", Kind.UINT32, 0),
    field("kernel_w", Kind.UINT32, 0),
    field("stride_h", Kind.UINT32, 0),
    field("stride_w", Kind.UINT32, 0),
    field("group", Kind.UINT32, 1),
    field("weight_filler", Kind.MESSAGE, message=FILLER_PARAMETER),
    field("bias_filler", Kind.MESSAGE, message=FILLER_PARAMETER),
    field("engine", Kind.ENUM, ConvolutionEngine.DEFAULT, enum=ConvolutionEngine),
    field("axis", Kind.INT32, 1),
    field("force_nd_im2col", Kind.BOOL, False),
)

CROP_PARAMETER = MessageSchema(
    "CropParameter",
    field("axis", Kind.INT32, 2),
    field("offset", Kind.UINT32, repeated=True),
)

DATA_PARAMETER = MessageSchema(
    "DataParameter",
    field("source", Kind.STRING, ""),
    field("batch_size", Kind.UINT32, 0),  # the fork declares [default = 1]
    field("rand_skip", Kind.UINT32, 0),
    field("backend", Kind.ENUM, DB.LEVELDB, enum=DB),
    field("scale", Kind.FLOAT, 1.0),
    field("mean_file", Kind.STRING, ""),
    field("crop_size", Kind.UINT32, 0),
    field("mirror", Kind.BOOL, False),
    field("force_encoded_color", Kind.BOOL, False),
    field("prefetch", Kind.UINT32, 4),
    field("disk_reader_threads", Kind.UINT32, 1),  # fork
    field("huge_video_dataset", Kind.BOOL, False),  # fork
    field("limit_samples", Kind.INT32, -1),  # fork
    field("preselection_file", Kind.STRING, ""),  # fork
    field("preselection_label", Kind.INT32, 0),  # fork
    field("range_start", Kind.INT32, 0),  # fork
    field("range_end", Kind.INT32, -1),  # fork
    field("rand_permute", Kind.BOOL, False),  # fork
    field("rand_permute_order", Kind.ENUM, RANDPERMORDER.FIRST_PERMUTE_THEN_RANGE, enum=RANDPERMORDER),  # fork
    field("rand_permute_seed", Kind.UINT32, 0),  # fork
    field("slice_point", Kind.UINT32, repeated=True),  # fork
    field("encoding", Kind.ENUM, repeated=True, enum=CHANNELENCODING),  # fork
    field("verbose", Kind.BOOL, False),  # fork
    field("subtract", Kind.FLOAT, repeated=True),  # fork
    field("permute_every_iter", Kind.UINT32, 0),  # fork
    field("block_size", Kind.UINT32, 0),  # fork
)

DROPOUT_PARAMETER = MessageSchema(
    "DropoutParameter",
    field("dropout_ratio", Kind.FLOAT, 0.5),
    field("scale_train", Kind.BOOL, True),
)

DUMMY_DATA_PARAMETER = MessageSchema(
    "DummyDataParameter",
    field("data_filler", Kind.MESSAGE, repeated=True, message=FILLER_PARAMETER),
    field("shape", Kind.MESSAGE, repeated=True, message=BLOB_SHAPE),
    field("num", Kind.UINT32, repeated=True),
    field("channels", Kind.UINT32, repeated=True),
    field("height", Kind.UINT32, repeated=True),
    field("width", Kind.UINT32, repeated=True),
)

ELTWISE_PARAMETER = MessageSchema(
    "EltwiseParameter",
    field("operation", Kind.ENUM, EltwiseOp.SUM, enum=EltwiseOp),
    field("coeff", Kind.FLOAT, repeated=True),
    field("stable_prod_grad", Kind.BOOL, True),
)

ELU_PARAMETER = MessageSchema("ELUParameter", field("alpha", Kind.FLOAT, 1.0))

EMBED_PARAMETER = MessageSchema(
    "EmbedParameter",
    field("num_output", Kind.UINT32, 0),
    field("input_dim", Kind.UINT32, 0),
    field("bias_term", Kind.BOOL, True),
    field("weight_filler", Kind.MESSAGE, message=FILLER_PARAMETER),
    field("bias_filler", Kind.MESSAGE, message=FILLER_PARAMETER),
)

EXP_PARAMETER = MessageSchema(
    "ExpParameter",
    field("base", Kind.FLOAT, -1.0),
    field("scale", Kind.FLOAT, 1.0),
    field("shift", Kind.FLOAT, 0.0),
)

FLATTEN_PARAMETER = MessageSchema(
    "FlattenParameter",
    field("axis", Kind.INT32, 1),
    field("end_axis", Kind.INT32, -1),
)

HDF5_DATA_PARAMETER = MessageSchema(
    "HDF5DataParameter",
    field("source", Kind.STRING, ""),
    field("batch_size", Kind.UINT32, 0),
    field("shuffle", Kind.BOOL, False),
)

HDF5_OUTPUT_PARAMETER = MessageSchema("HDF5OutputParameter", field("file_name", Kind.STRING, ""))

HINGE_LOSS_PARAMETER = MessageSchema("HingeLossParameter", field("norm", Kind.ENUM, Norm.L1, enum=Norm))

IMAGE_DATA_PARAMETER = MessageSchema(
    "ImageDataParameter",
    field("source", Kind.STRING, ""),
    field("batch_size", Kind.UINT32, 1),
    field("rand_skip", Kind.UINT32, 0),
    field("shuffle", Kind.BOOL, False),
    field("new_height", Kind.UINT32, 0),
    field("new_width", Kind.UINT32, 0),
    field("is_color", Kind.BOOL, True),
    field("scale", Kind.FLOAT, 1.0),
    field("mean_file", Kind.STRING, ""),
    field("crop_size", Kind.UINT32, 0),
    field("mirror", Kind.BOOL, False),
    field("root_folder", Kind.STRING, ""),
)

INFOGAIN_LOSS_PARAMETER = MessageSchema(
    "InfogainLossParameter",
    field("source", Kind.STRING, ""),
    field("axis", Kind.INT32, 1),  # BVLC master (the fork's older copy has only source)
)

INNER_PRODUCT_PARAMETER = MessageSchema(
    "InnerProductParameter",
    field("num_output", Kind.UINT32, 0),
    field("bias_term", Kind.BOOL, True),
    field("weight_filler", Kind.MESSAGE, message=FILLER_PARAMETER),
    field("bias_filler", Kind.MESSAGE, message=FILLER_PARAMETER),
    field("axis", Kind.INT32, 1),
    field("transpose", Kind.BOOL, False),
)

INPUT_PARAMETER = MessageSchema("InputParameter", field("shape", Kind.MESSAGE, repeated=True, message=BLOB_SHAPE))

LOG_PARAMETER = MessageSchema(
    "LogParameter",
    field("base", Kind.FLOAT, -1.0),
    field("scale", Kind.FLOAT, 1.0),
    field("shift", Kind.FLOAT, 0.0),
)

LRN_PARAMETER = MessageSchema(
    "LRNParameter",
    field("local_size", Kind.UINT32, 5),
    field("alpha", Kind.FLOAT, 1.0),
    field("beta", Kind.FLOAT, 0.75),
    field("norm_region", Kind.ENUM, NormRegion.ACROSS_CHANNELS, enum=NormRegion),
    field("k", Kind.FLOAT, 1.0),
    field("engine", Kind.ENUM, Engine.DEFAULT, enum=Engine),
)

MEMORY_DATA_PARAMETER = MessageSchema(
    "MemoryDataParameter",
    field("batch_size", Kind.UINT32, 0),
    field("channels", Kind.UINT32, 0),
    field("height", Kind.UINT32, 0),
    field("width", Kind.UINT32, 0),
)

MVN_PARAMETER = MessageSchema(
    "MVNParameter",
    field("normalize_variance", Kind.BOOL, True),
    field("across_channels", Kind.BOOL, False),
    field("eps", Kind.FLOAT, 1e-9),
)

PARAMETER_PARAMETER = MessageSchema("ParameterParameter", field("shape", Kind.MESSAGE, message=BLOB_SHAPE))

POOLING_PARAMETER = MessageSchema(
    "PoolingParameter",
    field("pool", Kind.ENUM, PoolMethod.MAX, enum=PoolMethod),
    field("pad", Kind.UINT32, 0),
    field("pad_h", Kind.UINT32, 0),
    field("pad_w", Kind.UINT32, 0),
    field("kernel_size", Kind.UINT32, 0),
    field("kernel_h", Kind.UINT32, 0),
    field("kernel_w", Kind.UINT32, 0),
    field("stride", Kind.UINT32, 1),
    field("stride_h", Kind.UINT32, 0),
    field("stride_w", Kind.UINT32, 0),
    field("engine", Kind.ENUM, PoolingEngine.DEFAULT, enum=PoolingEngine),
    field("global_pooling", Kind.BOOL, False),
    field("round_mode", Kind.ENUM, RoundMode.CEIL, enum=RoundMode),  # BVLC master (not in the fork)
)

POWER_PARAMETER = MessageSchema(
    "PowerParameter",
    field("power", Kind.FLOAT, 1.0),
    field("scale", Kind.FLOAT, 1.0),
    field("shift", Kind.FLOAT, 0.0),
)

PRELU_PARAMETER = MessageSchema(
    "PReLUParameter",
    field("filler", Kind.MESSAGE, message=FILLER_PARAMETER),
    field("channel_shared", Kind.BOOL, False),
)

PYTHON_PARAMETER = MessageSchema(
    "PythonParameter",
    field("module", Kind.STRING, ""),
    field("layer", Kind.STRING, ""),
    field("param_str", Kind.STRING, ""),
    field("share_in_parallel", Kind.BOOL, False),
)

RECURRENT_PARAMETER = MessageSchema(
    "RecurrentParameter",
    field("num_output", Kind.UINT32, 0),
    field("weight_filler", Kind.MESSAGE, message=FILLER_PARAMETER),
    field("bias_filler", Kind.MESSAGE, message=FILLER_PARAMETER),
    field("debug_info", Kind.BOOL, False),
    field("expose_hidden", Kind.BOOL, False),
)

REDUCTION_PARAMETER = MessageSchema(
    "ReductionParameter",
    field("operation", Kind.ENUM, ReductionOp.SUM, enum=ReductionOp),
    field("axis", Kind.INT32, 0),
    field("coeff", Kind.FLOAT, 1.0),
)

RELU_PARAMETER = MessageSchema(
    "ReLUParameter",
    field("negative_slope", Kind.FLOAT, 0.0),
    field("engine", Kind.ENUM, Engine.DEFAULT, enum=Engine),
)

RESHAPE_PARAMETER = MessageSchema(
    "ReshapeParameter",
    field("shape", Kind.MESSAGE, message=BLOB_SHAPE),
    field("axis", Kind.INT32, 0),
    field("num_axes", Kind.INT32, -1),
)

SCALE_PARAMETER = MessageSchema(
    "ScaleParameter",
    field("axis", Kind.INT32, 1),
    field("num_axes", Kind.INT32, 1),
    field("filler", Kind.MESSAGE, message=FILLER_PARAMETER),
    field("bias_term", Kind.BOOL, False),
    field("bias_filler", Kind.MESSAGE, message=FILLER_PARAMETER),
)

SIGMOID_PARAMETER = MessageSchema("SigmoidParameter", field("engine", Kind.ENUM, Engine.DEFAULT, enum=Engine))

SOFTMAX_PARAMETER = MessageSchema(
    "SoftmaxParameter",
    field("engine", Kind.ENUM, Engine.DEFAULT, enum=Engine),
    field("axis", Kind.INT32, 1),
)

SPP_PARAMETER = MessageSchema(
    "SPPParameter",
    field("pyramid_height", Kind.UINT32, 0),
    field("pool", Kind.ENUM, PoolMethod.MAX, enum=PoolMethod),
    field("engine", Kind.ENUM, Engine.DEFAULT, enum=Engine),
)

SLICE_PARAMETER = MessageSchema(
    "SliceParameter",
    field("axis", Kind.INT32, 1),
    field("slice_point", Kind.UINT32, repeated=True),
    field("slice_dim", Kind.UINT32, 1),
)

SWISH_PARAMETER = MessageSchema("SwishParameter", field("beta", Kind.FLOAT, 1.0))

TANH_PARAMETER = MessageSchema("TanHParameter", field("engine", Kind.ENUM, Engine.DEFAULT, enum=Engine))

THRESHOLD_PARAMETER = MessageSchema("ThresholdParameter", field("threshold", Kind.FLOAT, 0.0))

TILE_PARAMETER = MessageSchema(
    "TileParameter",
    field("axis", Kind.INT32, 1),
    field("tiles", Kind.INT32, 0),
)

WINDOW_DATA_PARAMETER = MessageSchema(
    "WindowDataParameter",
    field("source", Kind.STRING, ""),
    field("scale", Kind.FLOAT, 1.0),
    field("mean_file", Kind.STRING, ""),
    field("batch_size", Kind.UINT32, 0),
    field("crop_size", Kind.UINT32, 0),
    field("mirror", Kind.BOOL, False),
    field("fg_threshold", Kind.FLOAT, 0.5),
    field("bg_threshold", Kind.FLOAT, 0.5),
    field("fg_fraction", Kind.FLOAT, 0.25),
    field("context_pad", Kind.UINT32, 0),
    field("crop_mode", Kind.STRING, "warp"),
    field("cache_images", Kind.BOOL, False),
    field("root_folder", Kind.STRING, ""),
)


# ---------------------------------------------------------------------------------------------------------------
# The fork's messages (lmb-freiburg/flownet2 caffe.proto)
# ---------------------------------------------------------------------------------------------------------------

COEFF_SCHEDULE_PARAMETER = MessageSchema(
    "CoeffScheduleParameter",
    field("half_life", Kind.FLOAT, 1.0),
    field("initial_coeff", Kind.FLOAT, 1.0),
    field("final_coeff", Kind.FLOAT, 1.0),
)

# The coefficients of one drawn transformation (the fork's): 0 or 1 by default, i.e. the identity.
AUGMENTATION_COEFF = MessageSchema(
    "AugmentationCoeff",
    # spatial
    field("mirror", Kind.FLOAT, 0.0),
    field("dx", Kind.FLOAT, 0.0),
    field("dy", Kind.FLOAT, 0.0),
    field("angle", Kind.FLOAT, 0.0),
    field("zoom_x", Kind.FLOAT, 1.0),
    field("zoom_y", Kind.FLOAT, 1.0),
    # chromatic
    field("gamma", Kind.FLOAT, 1.0),
    field("brightness", Kind.FLOAT, 0.0),
    field("contrast", Kind.FLOAT, 1.0),
    field("color1", Kind.FLOAT, 1.0),
    field("color2", Kind.FLOAT, 1.0),
    field("color3", Kind.FLOAT, 1.0),
    # chromatic, in the eigenbasis of the colours
    field("pow_nomean0", Kind.FLOAT, 1.0),
    field("pow_nomean1", Kind.FLOAT, 1.0),
    field("pow_nomean2", Kind.FLOAT, 1.0),
    field("add_nomean0", Kind.FLOAT, 0.0),
    field("add_nomean1", Kind.FLOAT, 0.0),
    field("add_nomean2", Kind.FLOAT, 0.0),
    field("mult_nomean0", Kind.FLOAT, 1.0),
    field("mult_nomean1", Kind.FLOAT, 1.0),
    field("mult_nomean2", Kind.FLOAT, 1.0),
    field("pow_withmean0", Kind.FLOAT, 1.0),
    field("pow_withmean1", Kind.FLOAT, 1.0),
    field("pow_withmean2", Kind.FLOAT, 1.0),
    field("add_withmean0", Kind.FLOAT, 0.0),
    field("add_withmean1", Kind.FLOAT, 0.0),
    field("add_withmean2", Kind.FLOAT, 0.0),
    field("mult_withmean0", Kind.FLOAT, 1.0),
    field("mult_withmean1", Kind.FLOAT, 1.0),
    field("mult_withmean2", Kind.FLOAT, 1.0),
    field("lmult_pow", Kind.FLOAT, 1.0),
    field("lmult_add", Kind.FLOAT, 0.0),
    field("lmult_mult", Kind.FLOAT, 1.0),
    field("col_angle", Kind.FLOAT, 0.0),
    # effects
    field("fog_amount", Kind.FLOAT, 0.0),
    field("fog_size", Kind.FLOAT, 0.0),
    field("motion_blur_angle", Kind.FLOAT, 0.0),
    field("motion_blur_size", Kind.FLOAT, 0.0),
    field("shadow_angle", Kind.FLOAT, 0.0),
    field("shadow_distance", Kind.FLOAT, 0.0),
    field("shadow_strength", Kind.FLOAT, 0.0),
    field("noise", Kind.FLOAT, 0.0),
)

# How one augmentation coefficient is drawn (the fork's).
RANDOM_GENERATOR_PARAMETER = MessageSchema(
    "RandomGeneratorParameter",
    field("rand_type", Kind.STRING, "uniform"),  # uniform, gaussian or bernoulli
    field("exp", Kind.BOOL, False),
    field("mean", Kind.FLOAT, 0.0),
    field("spread", Kind.FLOAT, 0.0),
    field("prob", Kind.FLOAT, 1.0),
    field("apply_schedule", Kind.BOOL, True),
    field("discretize", Kind.BOOL, False),
    field("multiplier", Kind.FLOAT, 1.0),
)


def _generators(*names: str):
    return [field(name, Kind.MESSAGE, message=RANDOM_GENERATOR_PARAMETER) for name in names]


AUGMENTATION_PARAMETER = MessageSchema(
    "AugmentationParameter",
    field("crop_width", Kind.UINT32, 0),
    field("crop_height", Kind.UINT32, 0),
    field("write_augmented", Kind.STRING, ""),
    field("max_multiplier", Kind.FLOAT, 255.0),
    field("augment_during_test", Kind.BOOL, False),
    field("recompute_mean", Kind.UINT32, 0),
    field("write_mean", Kind.STRING, ""),
    field("mean_per_pixel", Kind.BOOL, True),
    field("mean", Kind.FLOAT, repeated=True),
    field("mode", Kind.STRING, "add"),  # add, replace or regenerate
    field("bottomwidth", Kind.UINT32, 0),
    field("bottomheight", Kind.UINT32, 0),
    field("num", Kind.UINT32, 0),
    field("chromatic_eigvec", Kind.FLOAT, repeated=True),
    *_generators("mirror", "translate", "rotate", "zoom", "squeeze", "translate_x", "translate_y"),
    *_generators("gamma", "brightness", "contrast", "color"),
    *_generators("lmult_pow", "lmult_mult", "lmult_add", "sat_pow", "sat_mult", "sat_add", "col_pow", "col_mult",
                 "col_add", "ladd_pow", "ladd_mult", "ladd_add", "col_rotate"),
    *_generators("fog_amount", "fog_size", "motion_blur_angle", "motion_blur_size", "shadow_angle",
                 "shadow_distance", "shadow_strength", "noise"),
)

# kernel_size and max_displacement have no default in the fork's caffe.proto (0 here).
CORRELATION_PARAMETER = MessageSchema(
    "CorrelationParameter",
    field("pad", Kind.UINT32, 0),
    field("kernel_size", Kind.UINT32, 0),
    field("max_displacement", Kind.UINT32, 0),
    field("stride_1", Kind.UINT32, 1),
    field("stride_2", Kind.UINT32, 1),
    field("single_direction", Kind.INT32, 0),
    field("do_abs", Kind.BOOL, False),
    field("correlation_type", Kind.ENUM, CorrelationType.MULTIPLY, enum=CorrelationType),
)

# ``l2_prescale_by_channels`` (the fork's "old style" flag) is declared so that files carrying it read; the L1Loss
# layer here does not implement it and refuses it when it is true (false is the default behaviour).
L1_LOSS_PARAMETER = MessageSchema(
    "L1LossParameter",
    field("l2_per_location", Kind.BOOL, False),
    field("l2_prescale_by_channels", Kind.BOOL, False),
    field("normalize_by_num_entries", Kind.BOOL, False),
    field("epsilon", Kind.FLOAT, 1e-2),
    field("plateau", Kind.FLOAT, 0.0),
)

WRITER_PARAMETER = MessageSchema(
    "WriterParameter",
    field("file", Kind.STRING, ""),
    field("folder", Kind.STRING, ""),
    field("prefix", Kind.STRING, ""),
    field("suffix", Kind.STRING, ""),
    field("normalize", Kind.BOOL, False),
    field("scale", Kind.FLOAT, 1.0),
)

READER_PARAMETER = MessageSchema(
    "ReaderParameter",
    field("file", Kind.STRING, "", required=True),
    field("num", Kind.UINT32, 1),
)

MEAN_PARAMETER = MessageSchema(
    "MeanParameter",
    field("operation", Kind.ENUM, MeanOperation.ADD, required=True, enum=MeanOperation),
    field("file", Kind.STRING, ""),
    field("value", Kind.FLOAT, repeated=True),
    field("mean_scale", Kind.FLOAT, 1.0),
    field("input_scale", Kind.FLOAT, 1.0),
    field("output_scale", Kind.FLOAT, 1.0),
)

# width and height have no default in the fork's caffe.proto (0 here). ``factor`` is in the fork's later
# caffe.proto only (next to accum_param); its sources that can be read do not use it, and the Resample layer here
# refuses a value other than 1 rather than guess.
RESAMPLE_PARAMETER = MessageSchema(
    "ResampleParameter",
    field("antialias", Kind.BOOL, True),
    field("width", Kind.UINT32, 0),
    field("height", Kind.UINT32, 0),
    field("type", Kind.ENUM, ResampleType.LINEAR, enum=ResampleType),
    field("factor", Kind.FLOAT, 1.0),
)

DOWNSAMPLE_PARAMETER = MessageSchema(
    "DownsampleParameter",
    field("top_height", Kind.UINT32, 0),
    field("top_width", Kind.UINT32, 0),
)

LPQ_LOSS_PARAMETER = MessageSchema(
    "LpqLossParameter",
    field("l2_prescale_by_channels", Kind.BOOL, False),
    field("normalize_by_num_entries", Kind.BOOL, False),
    field("p_epsilon", Kind.FLOAT, 0.0),
    field("q_epsilon", Kind.FLOAT, 1e-2),
    field("pq_episode_starts_at_iter", Kind.UINT32, repeated=True),
    field("p", Kind.FLOAT, repeated=True),
    field("q", Kind.FLOAT, repeated=True),
)

FLOW_WARP_PARAMETER = MessageSchema(
    "FlowWarpParameter",
    field("fill_value", Kind.ENUM, FillParameter.ZERO, enum=FillParameter),
)

# The fork's later Accum layer (in flownet2's sources and iResNet's copy of its caffe.proto).
ACCUM_PARAMETER = MessageSchema(
    "AccumParameter",
    field("top_height", Kind.UINT32, 0),
    field("top_width", Kind.UINT32, 0),
    field("size_divisible_by", Kind.UINT32, 0),
    field("have_reference", Kind.BOOL, False),
)

# The fork's later BlackAugmentation layer (FlowNet 2.0's sources): how often to black out an image and its
# border, each drawn like an augmentation coefficient. The fork's ChannelNorm layer has no parameter message.
BLACK_AUGMENTATION_PARAMETER = MessageSchema(
    "BlackAugmentationParameter",
    field("black", Kind.MESSAGE, message=RANDOM_GENERATOR_PARAMETER),
    field("border", Kind.MESSAGE, message=RANDOM_GENERATOR_PARAMETER),
)

# iResNet's fork of the fork (leonzfa/iResNet caffe.proto): the RandomCrop layer its training files use.
RANDOM_CROP_PARAMETER = MessageSchema(
    "RandomCropParameter",
    field("target_height", Kind.INT32, 128),
    field("target_width", Kind.INT32, 320),
)


# ---------------------------------------------------------------------------------------------------------------
# This project's messages
# ---------------------------------------------------------------------------------------------------------------

STEREO_DATA_PARAMETER = MessageSchema(
    "StereoDataParameter",
    field("dataset", Kind.ENUM, Dataset.SYNTHETIC, enum=Dataset),
    field("root", Kind.STRING, ""),
    field("list_file", Kind.STRING, ""),
    field("split", Kind.ENUM, Split.TRAIN, enum=Split),
    field("pass", Kind.ENUM, Pass.CLEAN, enum=Pass),
    field("batch_size", Kind.UINT32, 1),
    field("crop_height", Kind.UINT32, 0),
    field("crop_width", Kind.UINT32, 0),
    field("shuffle", Kind.BOOL, False),
    field("seed", Kind.UINT32, 0),
    field("num_workers", Kind.UINT32, 2),
    field("prefetch", Kind.UINT32, 4),
    field("skip_bad_samples", Kind.BOOL, False),
    field("scale", Kind.FLOAT, 1.0),
    field("mean_value", Kind.FLOAT, repeated=True),
)


# ---------------------------------------------------------------------------------------------------------------
# LayerParameter
# ---------------------------------------------------------------------------------------------------------------

# The xxx_param fields after LayerParameter's common ones (name ... loss_param), in caffe.proto's order: BVLC
# master's, then the fork's, then this project's.
_BVLC_PARAMS = (
    ("transform_param", TRANSFORMATION_PARAMETER),
    ("accuracy_param", ACCURACY_PARAMETER),
    ("argmax_param", ARGMAX_PARAMETER),
    ("batch_norm_param", BATCH_NORM_PARAMETER),
    ("bias_param", BIAS_PARAMETER),
    ("clip_param", CLIP_PARAMETER),
    ("concat_param", CONCAT_PARAMETER),
    ("contrastive_loss_param", CONTRASTIVE_LOSS_PARAMETER),
    ("convolution_param", CONVOLUTION_PARAMETER),
    ("crop_param", CROP_PARAMETER),
    ("data_param", DATA_PARAMETER),
    ("dropout_param", DROPOUT_PARAMETER),
    ("dummy_data_param", DUMMY_DATA_PARAMETER),
    ("eltwise_param", ELTWISE_PARAMETER),
    ("elu_param", ELU_PARAMETER),
    ("embed_param", EMBED_PARAMETER),
    ("exp_param", EXP_PARAMETER),
    ("flatten_param", FLATTEN_PARAMETER),
    ("hdf5_data_param", HDF5_DATA_PARAMETER),
    ("hdf5_output_param", HDF5_OUTPUT_PARAMETER),
    ("hinge_loss_param", HINGE_LOSS_PARAMETER),
    ("image_data_param", IMAGE_DATA_PARAMETER),
    ("infogain_loss_param", INFOGAIN_LOSS_PARAMETER),
    ("inner_product_param", INNER_PRODUCT_PARAMETER),
    ("input_param", INPUT_PARAMETER),
    ("log_param", LOG_PARAMETER),
    ("lrn_param", LRN_PARAMETER),
    ("memory_data_param", MEMORY_DATA_PARAMETER),
    ("mvn_param", MVN_PARAMETER),
    ("parameter_param", PARAMETER_PARAMETER),
    ("pooling_param", POOLING_PARAMETER),
    ("power_param", POWER_PARAMETER),
    ("prelu_param", PRELU_PARAMETER),
    ("python_param", PYTHON_PARAMETER),
    ("recurrent_param", RECURRENT_PARAMETER),
    ("reduction_param", REDUCTION_PARAMETER),
    ("relu_param", RELU_PARAMETER),
    ("reshape_param", RESHAPE_PARAMETER),
    ("scale_param", SCALE_PARAMETER),
    ("sigmoid_param", SIGMOID_PARAMETER),
    ("softmax_param", SOFTMAX_PARAMETER),
    ("spp_param", SPP_PARAMETER),
    ("slice_param", SLICE_PARAMETER),
    ("swish_param", SWISH_PARAMETER),
    ("tanh_param", TANH_PARAMETER),
    ("threshold_param", THRESHOLD_PARAMETER),
    ("tile_param", TILE_PARAMETER),
    ("window_data_param", WINDOW_DATA_PARAMETER),
)
_FORK_PARAMS = (
    ("coeff_schedule_param", COEFF_SCHEDULE_PARAMETER),
    ("augmentation_param", AUGMENTATION_PARAMETER),
    ("correlation_param", CORRELATION_PARAMETER),
    ("l1_loss_param", L1_LOSS_PARAMETER),
    ("writer_param", WRITER_PARAMETER),
    ("reader_param", READER_PARAMETER),
    ("mean_param", MEAN_PARAMETER),
    ("resample_param", RESAMPLE_PARAMETER),
    ("downsample_param", DOWNSAMPLE_PARAMETER),
    ("lpq_loss_param", LPQ_LOSS_PARAMETER),
    ("flow_warp_param", FLOW_WARP_PARAMETER),
    ("accum_param", ACCUM_PARAMETER),
    ("black_augmentation_param", BLACK_AUGMENTATION_PARAMETER),
    ("random_crop_param", RANDOM_CROP_PARAMETER),  # iResNet's
)
_PROJECT_PARAMS = (
    ("stereo_data_param", STEREO_DATA_PARAMETER),
)

LAYER_PARAMETER = LAYER_PARAMETER_BASE.extend(
    field("blobs", Kind.MESSAGE, repeated=True, message=BLOB_PROTO),
    *(field(name, Kind.MESSAGE, message=schema) for name, schema in _BVLC_PARAMS),
    *(field(name, Kind.MESSAGE, message=schema) for name, schema in _FORK_PARAMS),
    field("reshape_every_iter", Kind.BOOL, True),  # fork
    *(field(name, Kind.MESSAGE, message=schema) for name, schema in _PROJECT_PARAMS),
)


def layer_parameter_messages() -> dict[str, MessageSchema]:
    """LayerParameter's ``xxx_param`` fields (``transform_param`` included, ``loss_param`` not: every layer may
    carry it) and their messages, in declaration order."""
    return dict((*_BVLC_PARAMS, *_FORK_PARAMS, *_PROJECT_PARAMS))


# Which layer types read each xxx_param (BVLC master's and the fork's sources; this project's layers register
# their own too). Setting one on a layer of another type is an error (Caffe would ignore it).
PARAM_READERS: dict[str, tuple[str, ...]] = {
    "transform_param": ("Data", "ImageData", "MemoryData", "WindowData"),
    "accuracy_param": ("Accuracy",),
    "argmax_param": ("ArgMax",),
    "batch_norm_param": ("BatchNorm",),
    "bias_param": ("Bias",),
    "clip_param": ("Clip",),
    "concat_param": ("Concat",),
    "contrastive_loss_param": ("ContrastiveLoss",),
    "convolution_param": ("Convolution", "Deconvolution", "Im2col"),
    "crop_param": ("Crop",),
    "data_param": ("CustomData", "Data"),
    "dropout_param": ("Dropout",),
    "dummy_data_param": ("DummyData",),
    "eltwise_param": ("Eltwise",),
    "elu_param": ("ELU",),
    "embed_param": ("Embed",),
    "exp_param": ("Exp",),
    "flatten_param": ("Flatten",),
    "hdf5_data_param": ("HDF5Data",),
    "hdf5_output_param": ("HDF5Output",),
    "hinge_loss_param": ("HingeLoss",),
    "image_data_param": ("ImageData",),
    "infogain_loss_param": ("InfogainLoss",),
    "inner_product_param": ("InnerProduct",),
    "input_param": ("Input",),
    "log_param": ("Log",),
    "lrn_param": ("LRN",),
    "memory_data_param": ("MemoryData",),
    "mvn_param": ("MVN",),
    "parameter_param": ("Parameter",),
    "pooling_param": ("Pooling",),
    "power_param": ("Power",),
    "prelu_param": ("PReLU",),
    "python_param": ("Python",),
    "recurrent_param": ("LSTM", "RNN"),
    "reduction_param": ("Reduction",),
    "relu_param": ("ReLU",),
    "reshape_param": ("Reshape",),
    "scale_param": ("Scale",),
    "sigmoid_param": ("Sigmoid",),
    "softmax_param": ("Softmax", "SoftmaxWithLoss"),
    "spp_param": ("SPP",),
    "slice_param": ("Slice",),
    "swish_param": ("Swish",),
    "tanh_param": ("TanH",),
    "threshold_param": ("Threshold",),
    "tile_param": ("Tile",),
    "window_data_param": ("WindowData",),
    "coeff_schedule_param": ("DataAugmentation", "FlowAugmentation", "GenerateAugmentationParameters"),
    "augmentation_param": ("DataAugmentation", "FlowAugmentation", "GenerateAugmentationParameters"),
    "correlation_param": ("Correlation", "Correlation1D"),
    "l1_loss_param": ("L1Loss",),
    "writer_param": ("FLOWriter", "FloatWriter", "ImgWriter", "PFMWriter"),
    "reader_param": ("FloatReader", "ImgReader"),
    "mean_param": ("Mean",),
    "resample_param": ("Resample",),
    "downsample_param": ("Downsample",),
    "lpq_loss_param": ("LpqLoss",),
    "flow_warp_param": ("FlowWarp",),
    "accum_param": ("Accum",),
    "black_augmentation_param": ("BlackAugmentation",),
    "random_crop_param": ("RandomCrop",),
    "stereo_data_param": ("StereoData",),
}

# The layer types BVLC Caffe master registers (REGISTER_LAYER_CLASS / REGISTER_LAYER_CREATOR).
CAFFE_LAYER_TYPES = frozenset({
    "AbsVal", "Accuracy", "ArgMax", "BNLL", "BatchNorm", "BatchReindex", "Bias", "Clip", "Concat",
    "ContrastiveLoss", "Convolution", "Crop", "Data", "Deconvolution", "Dropout", "DummyData", "ELU", "Eltwise",
    "Embed", "EuclideanLoss", "Exp", "Filter", "Flatten", "HDF5Data", "HDF5Output", "HingeLoss", "Im2col",
    "ImageData", "InfogainLoss", "InnerProduct", "Input", "LRN", "LSTM", "LSTMUnit", "Log", "MVN", "MemoryData",
    "MultinomialLogisticLoss", "PReLU", "Parameter", "Pooling", "Power", "Python", "RNN", "ReLU", "Reduction",
    "Reshape", "SPP", "Scale", "Sigmoid", "SigmoidCrossEntropyLoss", "Silence", "Slice", "Softmax",
    "SoftmaxWithLoss", "Split", "Swish", "TanH", "Threshold", "Tile", "WindowData",
})

# The layer types the lmb-freiburg fork adds (DispNet / FlowNet 2.0 sources).
FORK_LAYER_TYPES = frozenset({
    "Accum", "BlackAugmentation", "ChannelNorm", "Correlation", "Correlation1D", "CustomData", "DataAugmentation",
    "Downsample", "FLOWriter", "FloatReader", "FloatWriter", "FlowAugmentation", "FlowWarp",
    "GenerateAugmentationParameters", "ImgReader", "ImgWriter", "L1Loss", "LpqLoss", "Mean", "NegReLU",
    "PFMWriter", "Resample",
})

# The layer types iResNet's Caffe (leonzfa/iResNet, built on the fork) adds and its published files use.
IRESNET_LAYER_TYPES = frozenset({"DataSwitch", "RandomCrop"})

# The layer types CRL's Caffe (Artifineuro/crl, built on the fork) adds and its released deploy file uses.
CRL_LAYER_TYPES = frozenset({"Remap"})


# ---------------------------------------------------------------------------------------------------------------
# The legacy layer messages and their upgrade tables (upgrade_proto.cpp)
# ---------------------------------------------------------------------------------------------------------------

# V1LayerParameter.LayerType number -> layer type string (UpgradeV1LayerType; NONE -> "").
V1_LAYER_TYPES: dict[int, str] = {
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

# V0LayerParameter.type string -> layer type string (UpgradeV0LayerType).
V0_LAYER_TYPES: dict[str, str] = {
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

V0_LAYER_PARAMETER = MessageSchema(
    "V0LayerParameter",
    field("name", Kind.STRING, ""),
    field("type", Kind.STRING, ""),
    field("num_output", Kind.UINT32, 0),
    field("biasterm", Kind.BOOL, True),
    field("weight_filler", Kind.MESSAGE, message=FILLER_PARAMETER),
    field("bias_filler", Kind.MESSAGE, message=FILLER_PARAMETER),
    field("pad", Kind.UINT32, 0),
    field("kernelsize", Kind.UINT32, 0),
    field("group", Kind.UINT32, 1),
    field("stride", Kind.UINT32, 1),
    field("pool", Kind.ENUM, PoolMethod.MAX, enum=PoolMethod),
    field("dropout_ratio", Kind.FLOAT, 0.5),
    field("local_size", Kind.UINT32, 5),
    field("alpha", Kind.FLOAT, 1.0),
    field("beta", Kind.FLOAT, 0.75),
    field("k", Kind.FLOAT, 1.0),
    field("source", Kind.STRING, ""),
    field("scale", Kind.FLOAT, 1.0),
    field("meanfile", Kind.STRING, ""),
    field("batchsize", Kind.UINT32, 0),
    field("cropsize", Kind.UINT32, 0),
    field("mirror", Kind.BOOL, False),
    field("blobs", Kind.MESSAGE, repeated=True, message=BLOB_PROTO),
    field("blobs_lr", Kind.FLOAT, repeated=True),
    field("weight_decay", Kind.FLOAT, repeated=True),
    field("rand_skip", Kind.UINT32, 0),
    field("det_fg_threshold", Kind.FLOAT, 0.5),
    field("det_bg_threshold", Kind.FLOAT, 0.5),
    field("det_fg_fraction", Kind.FLOAT, 0.25),
    field("det_context_pad", Kind.UINT32, 0),
    field("det_crop_mode", Kind.STRING, "warp"),
    field("new_num", Kind.INT32, 0),
    field("new_channels", Kind.INT32, 0),
    field("new_height", Kind.INT32, 0),
    field("new_width", Kind.INT32, 0),
    field("shuffle_images", Kind.BOOL, False),
    field("concat_dim", Kind.UINT32, 1),
    field("hdf5_output_param", Kind.MESSAGE, message=HDF5_OUTPUT_PARAMETER),
)

# The xxx_param fields of V1LayerParameter, which the upgrade carries over to LayerParameter unchanged.
V1_PARAM_FIELDS = (
    "accuracy_param", "argmax_param", "concat_param", "contrastive_loss_param", "convolution_param", "data_param",
    "dropout_param", "dummy_data_param", "eltwise_param", "exp_param", "hdf5_data_param", "hdf5_output_param",
    "hinge_loss_param", "image_data_param", "infogain_loss_param", "inner_product_param", "lrn_param",
    "memory_data_param", "mvn_param", "pooling_param", "power_param", "relu_param", "sigmoid_param",
    "softmax_param", "slice_param", "tanh_param", "threshold_param", "window_data_param", "transform_param",
    "loss_param",
)

_V1_MESSAGES = {**layer_parameter_messages(), "loss_param": LOSS_PARAMETER}

V1_LAYER_PARAMETER = MessageSchema(
    "V1LayerParameter",
    field("bottom", Kind.STRING, repeated=True),
    field("top", Kind.STRING, repeated=True),
    field("name", Kind.STRING, ""),
    field("include", Kind.MESSAGE, repeated=True, message=NET_STATE_RULE),
    field("exclude", Kind.MESSAGE, repeated=True, message=NET_STATE_RULE),
    field("type", Kind.ENUM, V1LayerType.NONE, enum=V1LayerType),
    field("blobs", Kind.MESSAGE, repeated=True, message=BLOB_PROTO),
    field("param", Kind.STRING, repeated=True),
    field("blob_share_mode", Kind.ENUM, repeated=True, enum=DimCheckMode),
    field("blobs_lr", Kind.FLOAT, repeated=True),
    field("weight_decay", Kind.FLOAT, repeated=True),
    field("loss_weight", Kind.FLOAT, repeated=True),
    *(field(name, Kind.MESSAGE, message=_V1_MESSAGES[name]) for name in V1_PARAM_FIELDS),
    field("layer", Kind.MESSAGE, message=V0_LAYER_PARAMETER),
)
