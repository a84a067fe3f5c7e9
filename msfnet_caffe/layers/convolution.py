"""Caffe's Convolution layer (BVLC ``conv_layer.cpp``; the shared parameter reading and shapes are
:class:`~msfnet_caffe.layers.base_conv.BaseConvolutionLayer`). The arithmetic is
``torch.nn.functional.conv{1,2,3}d``, except on the CPU for a 2-D convolution with one group: with stride 1
and at most ``FEW_OUTPUTS_MAX`` outputs (MSFNet's disparity predictions), the ``few_output_conv2d`` operator,
which computes the same and is 3 to 7 times faster there than oneDNN's kernels; else, with at most
``GEMM_COLUMNS_MAX`` output pixels in the batch (the deep, many-channel levels), Caffe's own im2col + GEMM
(``im2col_conv2d``). All give the same sums in other orders (float32 rounding differences only)."""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F

from msfnet_caffe.ops import FEW_OUTPUTS_MAX, GEMM_COLUMNS_MAX, few_output_conv2d, im2col_conv2d

from .base import Shape, count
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

    def takes_im2col_gemm(self, shape: Shape) -> bool:
        """Whether the CPU forward of an input of ``shape`` (N, C, H, W) takes Caffe's im2col + GEMM:
        2-D, one group, not few outputs, and N x H_out x W_out <= GEMM_COLUMNS_MAX."""
        return (self.num_spatial == 2 and self.group == 1 and not self.few_outputs
                and shape[0] * math.prod(self._output_dims(shape[2:])) <= GEMM_COLUMNS_MAX)

    def workspace_bytes(self, bottom_shapes: Sequence[Shape], top_shapes: Sequence[Shape], itemsize: int) -> int:
        """oneDNN's convolution (torch's CPU path) copies its input or its output into its blocked layout: the
        larger of the two, as measured with the caching allocator on MSFNet's and DispNetC's layers; Caffe's
        im2col + GEMM its columns (few output pixels); the few-output kernel nothing."""
        bottom, top = bottom_shapes[0], top_shapes[0]
        if self.few_outputs:
            return 0
        if self.takes_im2col_gemm(bottom):
            return count(top[2:]) * bottom[0] * self.weight[0].numel() * itemsize
        return max(count(bottom), count(top)) * itemsize

    def _convolve(self, x: torch.Tensor) -> torch.Tensor:
        if x.device.type == "cpu" and x.dtype in (torch.float32, torch.float64):
            if self.few_outputs:
                return few_output_conv2d(x, self.weight, self.bias, self.pad, self.dilation)
            if self.takes_im2col_gemm(x.shape):
                return im2col_conv2d(x, self.weight, self.bias, self.stride, self.pad, self.dilation)
        return _CONV[self.num_spatial](x, self.weight, self.bias, self.stride, self.pad, self.dilation, self.group)
