"""The few-output 2-D convolution as the operator ``torch.ops.msfnet_caffe.few_output_conv2d``: the C++ CPU
kernel (``csrc/few_output_conv.cpp``), its argument checks and fake kernel, its autograd formula, and
``torch.nn.functional.conv2d`` as the reference and the CUDA kernel.

It computes exactly what ``F.conv2d(input, weight, bias, stride=1, padding, dilation, groups=1)`` computes,
with another summation order (float rounding differences only). oneDNN's kernels are slow for a handful of
output channels (MSFNet's disparity predictions: one output over 32 to 1025 channels at up to full
resolution): they ran 3 to 7 times slower than this one's single pass over the input. The Convolution layer
takes it for ``num_output <= FEW_OUTPUTS_MAX`` (see ``layers/convolution.py``).
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

from ._checks import check_floating, check_nchw, check_same_kind, shape_str
from ._library import register_python_side
from .shapes import check_grad_output

OP_NAME = "few_output_conv2d"
_OP = "msfnet_caffe::few_output_conv2d"
_BACKWARD_OP = "msfnet_caffe::few_output_conv2d_backward"

# The most output channels for which the kernel beats oneDNN's on the CPU (measured by
# benchmarks/bench_ops.py: about 1.4-1.9x at 4 outputs over 97 channels, 0.7-1.2x at 8).
FEW_OUTPUTS_MAX = 4


def output_shape(input: torch.Tensor, weight: torch.Tensor, padding: Sequence[int],
                 dilation: Sequence[int]) -> tuple[int, int, int, int]:
    """Checks the arguments as the C++ kernel does (same exception types and wording) and returns the
    output's shape ``(N, C_out, H + 2 pad_h - dil_h (kH - 1), W + 2 pad_w - dil_w (kW - 1))``."""
    op = OP_NAME
    check_nchw(op, "input", input)
    if not isinstance(weight, torch.Tensor) or weight.dim() != 4:
        got = shape_str(weight) if isinstance(weight, torch.Tensor) else type(weight).__name__
        raise ValueError(f"{op}: weight must be a 4-D (C_out, C_in, kH, kW) tensor, got shape {got}")
    check_floating(op, "input", input)
    check_same_kind(op, "input", input, "weight", weight)
    if len(padding) != 2 or len(dilation) != 2:
        raise ValueError(f"{op}: padding and dilation must have 2 values (h, w), got {list(padding)} and "
                         f"{list(dilation)}")
    if min(padding) < 0:
        raise ValueError(f"{op}: padding must be >= 0, got {list(padding)}")
    if min(dilation) < 1:
        raise ValueError(f"{op}: dilation must be >= 1, got {list(dilation)}")
    n, c, h, w = input.shape
    c_out, c_in, kh, kw = weight.shape
    if c_in != c:
        raise ValueError(f"{op}: weight of shape {shape_str(weight)} takes {c_in} input channels but input of "
                         f"shape {shape_str(input)} has {c} (one group only)")
    if min(c_out, kh, kw) < 1:
        raise ValueError(f"{op}: weight must have at least one output channel and a kernel of at least 1 x 1, "
                         f"got shape {shape_str(weight)}")
    out_h = h + 2 * padding[0] - dilation[0] * (kh - 1)
    out_w = w + 2 * padding[1] - dilation[1] * (kw - 1)
    if out_h < 1 or out_w < 1:
        raise ValueError(f"{op}: the kernel of shape {shape_str(weight)} with dilation {list(dilation)} is larger "
                         f"than the padded input of shape {shape_str(input)} with padding {list(padding)} "
                         f"(output {out_h} x {out_w})")
    return n, c_out, out_h, out_w


def _check_bias(input: torch.Tensor, bias: torch.Tensor | None, c_out: int) -> None:
    if bias is None:
        return
    check_same_kind(OP_NAME, "input", input, "bias", bias)
    if bias.dim() != 1 or bias.shape[0] != c_out:
        raise ValueError(f"{OP_NAME}: bias must have shape [{c_out}] (weight's C_out), got {shape_str(bias)}")


def _check_grad_output(grad_output: torch.Tensor, input: torch.Tensor, expected: tuple[int, ...]) -> None:
    check_grad_output(OP_NAME, grad_output, input, "input", expected, "the output's shape")


def few_output_conv2d(input: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None,
                      padding: Sequence[int] = (0, 0), dilation: Sequence[int] = (1, 1)) -> torch.Tensor:
    """``F.conv2d(input, weight, bias, 1, padding, dilation)`` for a weight with few output channels.

    input (N, C, H, W), weight (C_out, C, kH, kW), bias (C_out) or None, zero padding (pad_h, pad_w),
    dilation (dil_h, dil_w); stride 1, one group. Output shape::

        (N, C_out, H + 2 pad_h - dil_h (kH - 1), W + 2 pad_w - dil_w (kW - 1))

    Differentiable in input, weight and bias. Costs about C_out x C x kH x kW multiply-adds per output pixel
    in one pass over the input, so it is the faster path for a few output channels only (FEW_OUTPUTS_MAX).
    """
    return torch.ops.msfnet_caffe.few_output_conv2d(input, weight, bias, list(padding), list(dilation))


def few_output_conv2d_reference(input, weight, bias, padding, dilation):
    """The specification: ``torch.nn.functional.conv2d`` after the operator's own checks."""
    shape = output_shape(input, weight, padding, dilation)
    _check_bias(input, bias, shape[1])
    return F.conv2d(input, weight, bias, 1, list(padding), list(dilation))


def few_output_conv2d_backward_reference(grad_output, input, weight, padding, dilation):
    """The gradients of the reference with respect to input and weight (``torch.nn.grad``)."""
    _check_grad_output(grad_output, input, output_shape(input, weight, padding, dilation))
    grad_input = torch.nn.grad.conv2d_input(input.shape, weight, grad_output, 1, list(padding), list(dilation))
    grad_weight = torch.nn.grad.conv2d_weight(input, weight.shape, grad_output, 1, list(padding), list(dilation))
    return grad_input.contiguous(), grad_weight.contiguous()


def _fake(input, weight, bias, padding, dilation):
    shape = output_shape(input, weight, padding, dilation)
    _check_bias(input, bias, shape[1])
    return input.new_empty(shape)


def _fake_backward(grad_output, input, weight, padding, dilation):
    _check_grad_output(grad_output, input, output_shape(input, weight, padding, dilation))
    return input.new_empty(input.shape), weight.new_empty(weight.shape)


def _setup_context(ctx, inputs, output):
    input, weight, bias, padding, dilation = inputs
    ctx.save_for_backward(input, weight)
    ctx.padding, ctx.dilation, ctx.has_bias = list(padding), list(dilation), bias is not None


def _backward(ctx, grad_output):
    input, weight = ctx.saved_tensors
    grad_input = grad_weight = grad_bias = None
    if ctx.needs_input_grad[0] or ctx.needs_input_grad[1]:
        grad_input, grad_weight = torch.ops.msfnet_caffe.few_output_conv2d_backward(
            grad_output, input, weight, ctx.padding, ctx.dilation)
    if ctx.has_bias and ctx.needs_input_grad[2]:
        grad_bias = grad_output.sum(dim=(0, 2, 3))
    return (grad_input if ctx.needs_input_grad[0] else None, grad_weight if ctx.needs_input_grad[1] else None,
            grad_bias, None, None)


def register() -> None:
    """Registers the fake kernels, the autograd formula and the CUDA (reference) kernels of the operators
    defined by the C++ library."""
    register_python_side(_OP, _BACKWARD_OP, fake=_fake, fake_backward=_fake_backward, backward=_backward,
                         setup_context=_setup_context, reference=few_output_conv2d_reference,
                         backward_reference=few_output_conv2d_backward_reference)
