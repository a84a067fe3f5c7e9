"""Caffe's Deconvolution layer (BVLC ``deconv_layer.cpp``; the shared parameter reading and shapes are
:class:`~msfnet_caffe.layers.base_conv.BaseConvolutionLayer`). The arithmetic is
``torch.nn.functional.conv_transpose{1,2,3}d``, except on the CPU for a 2-D deconvolution with one group and at
most ``GEMM_COLUMNS_MAX`` input pixels in the batch (the deep, many-channel levels): Caffe's own GEMM + col2im
(``im2col_conv_transpose2d``), the same sums in another order."""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F

from msfnet_caffe.ops import GEMM_COLUMNS_MAX, im2col_conv_transpose2d

from .base import Shape, count
from .base_conv import BaseConvolutionLayer
from .registry import register_layer

__all__ = ["DeconvolutionLayer"]

_CONV_TRANSPOSE = {1: F.conv_transpose1d, 2: F.conv_transpose2d, 3: F.conv_transpose3d}


@register_layer
class DeconvolutionLayer(BaseConvolutionLayer):
    """Caffe's Deconvolution: the transpose (gradient) of Convolution, plus a bias.

    Blobs, in Caffe's order: weight ``(C, num_output/group, *kernel)`` — the layout of
    ``torch.nn.functional.conv_transpose2d`` — filled by ``weight_filler`` (for a fixed upsampling,
    ``bilinear`` with ``group = C = num_output``), and (when ``bias_term``) bias ``(num_output,)``.

    Shape (per spatial axis)::

        input:  (N, C, H_in, W_in)
        output: (N, num_output, H_out, W_out)
        H_out = stride_h * (H_in - 1) + dilation_h * (kernel_h - 1) + 1 - 2 * pad_h

    Parameters as for :class:`~msfnet_caffe.layers.convolution.ConvolutionLayer` (same ConvolutionParameter, same rules). Caffe has no
    ``output_padding``: the output size is exactly the formula above, which must be positive.
    """

    type_name = "Deconvolution"
    reverse_dimensions = True
    draw_colour = "#ff9966"

    def _output_dims(self, spatial: Sequence[int]) -> tuple[int, ...]:
        dims = []
        for size, k, s, p, d in zip(spatial, self.kernel, self.stride, self.pad, self.dilation):
            out = s * (size - 1) + d * (k - 1) + 1 - 2 * p
            if out <= 0:
                raise self.error(f"the output size {s}*({size}-1) + {d}*({k}-1) + 1 - 2*{p} = {out} is not "
                                 f"positive (bottom spatial shape {list(spatial)})")
            dims.append(out)
        return tuple(dims)

    def takes_im2col_gemm(self, shape: Shape) -> bool:
        """Whether the CPU forward of an input of ``shape`` (N, C, H, W) takes Caffe's GEMM + col2im:
        2-D, one group, and N x H_in x W_in <= GEMM_COLUMNS_MAX."""
        return (self.num_spatial == 2 and self.group == 1
                and shape[0] * math.prod(shape[2:]) <= GEMM_COLUMNS_MAX)

    def workspace_bytes(self, bottom_shapes: Sequence[Shape], top_shapes: Sequence[Shape], itemsize: int) -> int:
        """As Convolution's: oneDNN's copy of the input or the output in its layout, the larger; Caffe's im2col
        path its columns."""
        bottom, top = bottom_shapes[0], top_shapes[0]
        if self.takes_im2col_gemm(bottom):
            return count(bottom[2:]) * bottom[0] * self.weight[0].numel() * itemsize
        return max(count(bottom), count(top)) * itemsize

    def _convolve(self, x: torch.Tensor) -> torch.Tensor:
        if x.device.type == "cpu" and x.dtype in (torch.float32, torch.float64) and self.takes_im2col_gemm(x.shape):
            return im2col_conv_transpose2d(x, self.weight, self.bias, self.stride, self.pad, self.dilation)
        return _CONV_TRANSPOSE[self.num_spatial](x, self.weight, self.bias, self.stride, self.pad, 0, self.group,
                                                 self.dilation)
