"""Correlation1D (DispNet's Caffe fork) as the operator
``torch.ops.msfnet_caffe.correlation1d``: the C++ CPU kernel, its fake kernel,
its autograd formula and the reference as the CUDA kernel."""
from __future__ import annotations

import torch

from . import reference
from .shapes import Correlation1dGeometry, CorrelationType, check_correlation1d_backward_args, check_integer_params

_OP = "msfnet_caffe::correlation1d"
_BACKWARD_OP = "msfnet_caffe::correlation1d_backward"


def correlation1d(
    f1: torch.Tensor,
    f2: torch.Tensor,
    *,
    max_displacement: int,
    kernel_size: int = 1,
    pad: int = 0,
    stride_1: int = 1,
    stride_2: int = 1,
    single_direction: int = 0,
    correlation_type: "CorrelationType | int | str" = CorrelationType.MULTIPLY,
    do_abs: bool = False,
) -> torch.Tensor:
    """Caffe's Correlation1D cost volume of f1 and f2, both (N, C, H, W).

    Output shape (N, C_out, H_out, W_out) with kr = (k - 1) // 2,
    border = D + kr, R = D // s2::

        W_out = ceil((W + 2 pad - 2 border) / stride_1)
        H_out = ceil((H - 2 kr) / stride_1)
        C_out = R + 1 if single_direction != 0 else 2R + 1

    MULTIPLY: out[c, y, x] = sum over the k x k patch at (y s1, x s1 + D) of
    the zero-padded f1 and channels of f1 * f2(x + (c + shift) s2), divided
    by k^2 C; SUBTRACT sums |f1 - f2| instead; ``do_abs`` takes |out|. With
    pad = D and k = s1 = s2 = 1: out[c, y, x] = mean_ch f1[ch, y, x] f2[ch, y, x + c - D].
    Differentiable in f1 and f2.
    """
    check_integer_params(kernel_size=kernel_size, max_displacement=max_displacement, pad=pad,
                         stride_1=stride_1, stride_2=stride_2, single_direction=single_direction)
    kind = CorrelationType.parse(correlation_type)
    return torch.ops.msfnet_caffe.correlation1d(f1, f2, kernel_size, max_displacement, pad, stride_1, stride_2,
                                                single_direction, int(kind), do_abs)


def _fake(f1, f2, kernel_size, max_displacement, pad, stride_1, stride_2, single_direction, correlation_type, do_abs):
    g = Correlation1dGeometry.of(f1, f2, kernel_size, max_displacement, pad, stride_1, stride_2,
                                 single_direction, correlation_type, do_abs)
    return f1.new_empty(g.output_shape)


def _fake_backward(grad_output, f1, f2, kernel_size, max_displacement, pad, stride_1, stride_2, single_direction,
                   correlation_type, do_abs):
    check_correlation1d_backward_args(grad_output, f1, f2, kernel_size, max_displacement, pad, stride_1, stride_2,
                                      single_direction, correlation_type, do_abs)
    return (torch.empty_like(f1, memory_format=torch.contiguous_format),
            torch.empty_like(f2, memory_format=torch.contiguous_format))


def _setup_context(ctx, inputs, output):
    f1, f2, *params = inputs
    ctx.save_for_backward(f1, f2)
    ctx.params = params


def _backward(ctx, grad_output):
    f1, f2 = ctx.saved_tensors
    grad_f1, grad_f2 = torch.ops.msfnet_caffe.correlation1d_backward(grad_output, f1, f2, *ctx.params)
    return (grad_f1, grad_f2) + (None,) * len(ctx.params)


def register() -> None:
    """Registers the fake kernels, the autograd formula and the CUDA (reference)
    kernels of the operators defined by the C++ library."""
    torch.library.register_fake(_OP)(_fake)
    torch.library.register_fake(_BACKWARD_OP)(_fake_backward)
    torch.library.register_autograd(_OP, _backward, setup_context=_setup_context)
    # The references take the operators' arguments in schema order.
    torch.library.register_kernel(_OP, "cuda")(reference.correlation1d_reference)
    torch.library.register_kernel(_BACKWARD_OP, "cuda")(reference.correlation1d_backward_reference)
