"""Caffe's NeuronLayer (``neuron_layer.hpp``), the base of the element-wise activation layers (ReLU, NegReLU,
Sigmoid, TanH, AbsVal, Power, each in its own module), and the ``Engine`` enum of their parameter messages.

Every neuron layer takes exactly one bottom and produces exactly one top of the same shape (Caffe's
``NeuronLayer``: ``top.shape == bottom.shape``); ReLU, Sigmoid, TanH and Power may run in place (top named as
the bottom), AbsVal may not (Caffe: ``CHECK_NE(top[0], bottom[0])``). The gradients are Caffe's, including at
the non-differentiable points (see each layer).

The ``engine`` fields (DEFAULT / CAFFE / CUDNN) are read and accepted but change nothing: there is one
implementation, Caffe's own CPU one.
"""
from __future__ import annotations

import torch

from msfnet_caffe.proto.caffe_layers import Engine

from .base import ElementwiseLayer, Shape

__all__ = ["Engine", "NeuronLayer"]


class NeuronLayer(ElementwiseLayer):
    """Caffe's NeuronLayer: one bottom, one top of the bottom's shape (in place unless ``allows_in_place`` is
    False)."""

    exact_bottoms = 1
    exact_tops = 1
    allows_in_place = True

    def layer_setup(self, bottom_shapes: list[Shape], generator: torch.Generator | None) -> None:
        if not self.allows_in_place:
            self.check_not_in_place()

    def top_shapes(self, bottom_shapes: list[Shape]) -> list[Shape]:
        return [tuple(bottom_shapes[0])]

    def may_overwrite_top(self, index: int, autograd: bool) -> bool:
        # Every neuron layer's top is a new tensor, or, computed in place, the bottom's tensor that the Net
        # handed over as overwritable. Some backward formulas read the top (Sigmoid's, TanH's, Power's, an
        # in-place ReLU's), so with autograd: no.
        return not autograd
