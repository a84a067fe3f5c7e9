"""Caffe's Convolution layer (BVLC ``conv_layer.cpp``; the shared parameter reading and shapes are
:class:`~msfnet_caffe.layers.base_conv.BaseConvolutionLayer`). The arithmetic is
``torch.nn.functional.conv{1,2,3}d``, or on the CPU, for a 2-D convolution with stride 1, one group and at most
``FEW_OUTPUTS_MAX`` outputs (MSFNet's disparity predictions), the ``few_output_conv2d`` operator, which computes
the same and is 3 to 7 times faster there than oneDNN's kernels; Caffe's im2col + GEMM gives the same sums in
another order (float32 rounding differences only)."""
from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

from msfnet_caffe.ops import FEW_OUTPUTS_MAX, few_output_conv2d

from .base_conv import BaseConvolutionLayer
from .registry import register_layer

__all__ = ["ConvolutionLayer"]

_CONV = {1: F.conv1d, 2: F.conv2d, 3: F.conv3d}


@register_layer
class ConvolutionLayer(BaseConvolutionLayer):
    """Caffe's Convolution: cross-correlation of each bottom with ``num_output`` filters, plus a bias.

    Blobs, in Caffe's order: weight ``(num_output, C/group, *kernel)`` filled by ``weight_filler``, and (when
    ``bias_term``, the default) bias ``(num_output,)`` filled by ``bias_filler`` (an unset filler is Caffe's
    default FillerParameter: constant 0).

    Shape (per spatial axis, with the channel axis ``axis``, default 1)::

        input:  (N, C, H_in, W_in)
        output: (N, num_output, H_out, W_out)
        H_out = floor((H_in + 2 * pad_h - (dilation_h * (kernel_h - 1) + 1)) / stride_h) + 1

    Caffe's parameter rules: the kernel is ``kernel_size`` (once for all spatial axes, or once per axis) or
    ``kernel_h`` and ``kernel_w`` (2-D only, never both forms); ``stride`` (default 1), ``pad`` (default 0) and
    ``dilation`` (default 1) likewise, with ``stride_h/stride_w`` and ``pad_h/pad_w`` as the 2-D forms.
    ``num_output`` must be > 0, and both C and ``num_output`` multiples of ``group``. See
    :class:`~msfnet_caffe.layers.base_conv.BaseConvolutionLayer` for what is refused where Caffe would not stop.
    """

    type_name = "Convolution"
    draw_colour = "#ff5050"

    def _output_dims(self, spatial: Sequence[int]) -> tuple[int, ...]:
        dims = []
        for size, k, s, p, d in zip(spatial, self.kernel, self.stride, self.pad, self.dilation):
            extent = d * (k - 1) + 1
            if size + 2 * p < extent:
                raise self.error(f"the kernel extent {extent} is larger than the padded input {size} + 2*{p} "
                                 f"(bottom spatial shape {list(spatial)})")
            dims.append((size + 2 * p - extent) // s + 1)
        return tuple(dims)

    @property
    def few_outputs(self) -> bool:
        """Whether the CPU forward takes the few-output operator (same results, another summation order)."""
        return (self.num_spatial == 2 and self.group == 1 and self.num_output <= FEW_OUTPUTS_MAX
                and all(s == 1 for s in self.stride))

    def _convolve(self, x: torch.Tensor) -> torch.Tensor:
        if x.device.type == "cpu" and x.dtype in (torch.float32, torch.float64) and self.few_outputs:
            return few_output_conv2d(x, self.weight, self.bias, self.pad, self.dilation)
        return _CONV[self.num_spatial](x, self.weight, self.bias, self.stride, self.pad, self.dilation, self.group)
