"""Caffe's layers on PyTorch: the Layer base class (``base``), the registry mapping Caffe type names to layer
classes (``registry``), Caffe's fillers (``fillers``; the caffe.proto messages they read are in
:mod:`msfnet_caffe.proto.caffe`), and one module per layer type, named after it as in Caffe (``relu.py``,
``dummy_data.py``, ``correlation1d.py``, ...), with the shared code of a family in a module of its own
(``neuron.py``, ``base_conv.py``, ``concat_axis.py``, ``source_shapes.py``). Importing this package registers
every layer type listed below."""
from . import (  # noqa: F401  (each module registers its layer type)
    absval,
    concat,
    convolution,
    correlation1d,
    crop,
    data_augmentation,
    deconvolution,
    disparity_warp,
    downsample,
    dropout,
    dummy_data,
    eltwise,
    euclidean_loss,
    flatten,
    float_writer,
    flow_warp,
    image_data,
    input,
    l1_loss,
    neg_relu,
    pfm_writer,
    pooling,
    power,
    relu,
    remap,
    resample,
    reshape,
    scale,
    sigmoid,
    silence,
    slice,
    split,
    stereo_data,
    tanh,
)
from .base import Layer, LayerError, LayerSpec
from .registry import build_layer, create_layer, register_layer, registered_types

__all__ = ["Layer", "LayerError", "LayerSpec", "build_layer", "create_layer", "register_layer", "registered_types"]
