"""Caffe's own convolution algorithm, im2col + GEMM, for the layers where it beats oneDNN on the CPU: those
with few output pixels and many channels (MSFNet's 2 x 4 and 4 x 8 levels at the demo's size, 2 x 128 x 256).

Caffe (``base_conv_layer.cpp``) unfolds each image's receptive fields into a column matrix (``im2col``) and
multiplies it by the weight matrix. Here the columns of the whole batch go into one matrix, so one GEMM reads
the weight once per pass, where oneDNN's blocked kernels parallelise over pixels that these layers do not have
(conv6_1 at 128 x 256: 2 x 4 pixels, 1024 x 1024 x 3 x 3 weights, and a large workspace in its backward).
The Deconvolution is the transpose, as in Caffe's ``deconv_layer.cpp``: one GEMM gives the columns, ``col2im``
(``F.fold``) sums them into the output.

Both compute what ``F.conv2d`` / ``F.conv_transpose2d`` compute (one group, zero padding), with another
summation order (float rounding differences only), and are differentiable in input, weight and bias (not
twice). Which layers take them: ``GEMM_COLUMNS_MAX`` and ``layers/convolution.py``, ``layers/deconvolution.py``.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch.autograd.function import once_differentiable

from ._checks import check_floating, check_nchw, check_same_kind, shape_str

# The most GEMM columns (batch x output pixels of a Convolution, batch x input pixels of a Deconvolution) for
# which the layers take im2col + GEMM. Measured on the AMD EPYC, AVX2 (docs/architecture.md): alone, MSFNet's
# layers with 16 and 64 columns at 2 x 128 x 256 ran 1.0-1.7x oneDNN's speed, those with 256 0.76-1.05x; on the
# whole training iteration 64 and 256 tied, and 128 was 1.04x the tree without this path.
GEMM_COLUMNS_MAX = 128


def _pairs(op: str, **values: Sequence[int]) -> list[tuple[int, int]]:
    pairs = []
    for name, value in values.items():
        if len(value) != 2:
            raise ValueError(f"{op}: {name} must have 2 values (h, w), got {list(value)}")
        pairs.append((int(value[0]), int(value[1])))
    stride, padding, dilation = pairs
    if min(stride) < 1 or min(dilation) < 1 or min(padding) < 0:
        raise ValueError(f"{op}: stride and dilation must be >= 1 and padding >= 0, got stride {list(stride)}, "
                         f"padding {list(padding)}, dilation {list(dilation)}")
    return pairs


def _check(op: str, input: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None,
           transposed: bool) -> None:
    """The tensors' checks; ``transposed``: weight is (C_in, C_out, kH, kW), else (C_out, C_in, kH, kW)."""
    check_nchw(op, "input", input)
    check_floating(op, "input", input)
    if not isinstance(weight, torch.Tensor) or weight.dim() != 4:
        got = shape_str(weight) if isinstance(weight, torch.Tensor) else type(weight).__name__
        layout = "(C_in, C_out, kH, kW)" if transposed else "(C_out, C_in, kH, kW)"
        raise ValueError(f"{op}: weight must be a 4-D {layout} tensor, got shape {got}")
    check_same_kind(op, "input", input, "weight", weight)
    if min(weight.shape) < 1:
        raise ValueError(f"{op}: weight must have at least one channel each way and a kernel of at least 1 x 1, "
                         f"got shape {shape_str(weight)}")
    in_channels, out_channels = weight.shape[:2] if transposed else weight.shape[1::-1]
    if in_channels != input.shape[1]:
        raise ValueError(f"{op}: weight of shape {shape_str(weight)} takes {in_channels} input channels but "
                         f"input of shape {shape_str(input)} has {input.shape[1]} (one group only)")
    if bias is not None:
        check_same_kind(op, "input", input, "bias", bias)
        if bias.dim() != 1 or bias.shape[0] != out_channels:
            raise ValueError(f"{op}: bias must have shape [{out_channels}], got {shape_str(bias)}")


def conv2d_output_size(size: Sequence[int], kernel: Sequence[int], stride: Sequence[int],
                       padding: Sequence[int], dilation: Sequence[int]) -> tuple[int, int]:
    """Per axis ``floor((size + 2 pad - dil (k - 1) - 1) / stride) + 1``."""
    return tuple((n + 2 * p - d * (k - 1) - 1) // s + 1
                 for n, k, s, p, d in zip(size, kernel, stride, padding, dilation))


def conv_transpose2d_output_size(size: Sequence[int], kernel: Sequence[int], stride: Sequence[int],
                                 padding: Sequence[int], dilation: Sequence[int]) -> tuple[int, int]:
    """Per axis ``stride (size - 1) + dil (k - 1) + 1 - 2 pad`` (Caffe's; no output padding)."""
    return tuple(s * (n - 1) + d * (k - 1) + 1 - 2 * p
                 for n, k, s, p, d in zip(size, kernel, stride, padding, dilation))


def _rows(t: torch.Tensor) -> torch.Tensor:
    """(N, R, L) -> (R, N * L): the batch's columns side by side, so that one GEMM serves the whole batch."""
    return t.transpose(0, 1).reshape(t.shape[1], t.shape[0] * t.shape[2])


def _batched(t: torch.Tensor, n: int, spatial: Sequence[int]) -> torch.Tensor:
    """(R, N * L) -> (N, R, *spatial), contiguous: the inverse of ``_rows``."""
    return t.view(t.shape[0], n, *spatial).transpose(0, 1).contiguous()


class _Im2colConv2d(torch.autograd.Function):
    @staticmethod
    def forward(ctx, input, weight, bias, stride, padding, dilation):
        n, out_channels = input.shape[0], weight.shape[0]
        kernel = tuple(weight.shape[2:])
        out_size = conv2d_output_size(input.shape[2:], kernel, stride, padding, dilation)
        columns = _rows(F.unfold(input, kernel, dilation=dilation, padding=padding, stride=stride))
        weight_rows = weight.reshape(out_channels, -1)
        # The output is a tensor of its own: a Function may not return a view of the product.
        output = input.new_empty((n, out_channels) + out_size)
        if n == 1:
            torch.mm(weight_rows, columns, out=output.view(out_channels, -1))
        else:
            output.copy_(torch.mm(weight_rows, columns).view(out_channels, n, *out_size).transpose(0, 1))
        if bias is not None:
            output += bias.reshape(1, -1, 1, 1)
        ctx.save_for_backward(columns, weight)
        ctx.geometry = (tuple(input.shape), stride, padding, dilation, bias is not None)
        return output

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_output):
        columns, weight = ctx.saved_tensors
        input_shape, stride, padding, dilation, has_bias = ctx.geometry
        n, out_channels, out_h, out_w = grad_output.shape
        grad_rows = _rows(grad_output.reshape(n, out_channels, out_h * out_w))
        grad_input = grad_weight = grad_bias = None
        if ctx.needs_input_grad[0]:
            grad_columns = torch.mm(weight.reshape(weight.shape[0], -1).t(), grad_rows)
            grad_input = F.fold(_batched(grad_columns, n, (out_h * out_w,)), input_shape[2:],
                                tuple(weight.shape[2:]), dilation=dilation, padding=padding, stride=stride)
        if ctx.needs_input_grad[1]:
            grad_weight = torch.mm(grad_rows, columns.t()).view(weight.shape)
        if has_bias and ctx.needs_input_grad[2]:
            grad_bias = grad_rows.sum(dim=1)
        return grad_input, grad_weight, grad_bias, None, None, None


class _Im2colConvTranspose2d(torch.autograd.Function):
    @staticmethod
    def forward(ctx, input, weight, bias, stride, padding, dilation):
        n, in_channels = input.shape[:2]
        kernel = tuple(weight.shape[2:])
        out_size = conv_transpose2d_output_size(input.shape[2:], kernel, stride, padding, dilation)
        pixels = input.shape[2] * input.shape[3]
        rows = _rows(input.reshape(n, in_channels, pixels))
        columns = torch.mm(weight.reshape(in_channels, -1).t(), rows)
        output = F.fold(_batched(columns, n, (pixels,)), out_size, kernel, dilation=dilation, padding=padding,
                        stride=stride)
        if bias is not None:
            output += bias.reshape(1, -1, 1, 1)
        ctx.save_for_backward(rows, weight)
        ctx.geometry = (tuple(input.shape), stride, padding, dilation, bias is not None)
        return output

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_output):
        rows, weight = ctx.saved_tensors
        input_shape, stride, padding, dilation, has_bias = ctx.geometry
        grad_columns = _rows(F.unfold(grad_output, tuple(weight.shape[2:]), dilation=dilation, padding=padding,
                                      stride=stride))
        grad_input = grad_weight = grad_bias = None
        if ctx.needs_input_grad[0]:
            grad_input = _batched(torch.mm(weight.reshape(weight.shape[0], -1), grad_columns), input_shape[0],
                                  input_shape[2:])
        if ctx.needs_input_grad[1]:
            grad_weight = torch.mm(rows, grad_columns.t()).view(weight.shape)
        if has_bias and ctx.needs_input_grad[2]:
            grad_bias = grad_output.sum(dim=(0, 2, 3))
        return grad_input, grad_weight, grad_bias, None, None, None


def im2col_conv2d(input: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None,
                  stride: Sequence[int] = (1, 1), padding: Sequence[int] = (0, 0),
                  dilation: Sequence[int] = (1, 1)) -> torch.Tensor:
    """``F.conv2d(input, weight, bias, stride, padding, dilation)`` (one group) as im2col + one GEMM.

    input (N, C, H, W), weight (C_out, C, kH, kW), bias (C_out) or None. Output shape::

        (N, C_out, H_out, W_out),  H_out = floor((H + 2 pad_h - dil_h (kH - 1) - 1) / stride_h) + 1

    The columns, (C kH kW) x (N H_out W_out) floats, are kept for the backward: meant for few output pixels.
    """
    op = "im2col_conv2d"
    stride, padding, dilation = _pairs(op, stride=stride, padding=padding, dilation=dilation)
    _check(op, input, weight, bias, transposed=False)
    out_size = conv2d_output_size(input.shape[2:], weight.shape[2:], stride, padding, dilation)
    if min(out_size) < 1:
        raise ValueError(f"{op}: the kernel of shape {shape_str(weight)} with dilation {list(dilation)} is larger "
                         f"than the padded input of shape {shape_str(input)} with padding {list(padding)}")
    return _Im2colConv2d.apply(input, weight, bias, stride, padding, dilation)


def im2col_conv_transpose2d(input: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None,
                            stride: Sequence[int] = (1, 1), padding: Sequence[int] = (0, 0),
                            dilation: Sequence[int] = (1, 1)) -> torch.Tensor:
    """``F.conv_transpose2d(input, weight, bias, stride, padding, 0, 1, dilation)`` as one GEMM + col2im.

    input (N, C, H, W), weight (C, C_out, kH, kW), bias (C_out) or None. Output shape (Caffe's: no output
    padding)::

        (N, C_out, H_out, W_out),  H_out = stride_h (H - 1) + dil_h (kH - 1) + 1 - 2 pad_h

    The input's rows, C x (N H W) floats, are kept for the backward: meant for few input pixels.
    """
    op = "im2col_conv_transpose2d"
    stride, padding, dilation = _pairs(op, stride=stride, padding=padding, dilation=dilation)
    _check(op, input, weight, bias, transposed=True)
    out_size = conv_transpose2d_output_size(input.shape[2:], weight.shape[2:], stride, padding, dilation)
    if min(out_size) < 1:
        raise ValueError(f"{op}: output size {list(out_size)} of input {shape_str(input)}, weight "
                         f"{shape_str(weight)}, stride {list(stride)}, padding {list(padding)} is not positive")
    return _Im2colConvTranspose2d.apply(input, weight, bias, stride, padding, dilation)
