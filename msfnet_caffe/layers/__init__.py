"""Caffe's layers on PyTorch: the Layer base class (``base``), the registry mapping Caffe type names to layer
classes (``registry``), the caffe.proto messages they share (``common``), Caffe's fillers (``fillers``), and one
module per layer or family. Importing this package registers every layer type listed below."""
from . import (  # noqa: F401  (each module registers its layer types)
    activations,
    concat_slice,
    convolution,
    correlation,
    crop,
    disparity_warp,
    downsample,
    eltwise,
    euclidean_loss,
    input,
    l1_loss,
    neg_relu,
    pooling,
    scale,
    shape_layers,
    stereo_data,
)
from .base import Layer, LayerError, LayerSpec
from .registry import build_layer, create_layer, register_layer, registered_types

__all__ = ["Layer", "LayerError", "LayerSpec", "build_layer", "create_layer", "register_layer", "registered_types"]
