"""Correlation1D (DispNet's Caffe fork) as the operator
``torch.ops.msfnet_caffe.correlation1d``: the C++ CPU kernel, its fake kernel,
its autograd formula and the reference as the CUDA kernel."""
from __future__ import annotations

import torch

from . import reference
from ._library import register_python_side
from .shapes import (
    Correlation1dGeometry,
    Correlation1DParams,
    CorrelationType,
    check_correlation1d_backward_args,
)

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
    by k^2 C; SUBTRACT sums |f1 - f2| instead; ``do_abs`` takes |out| (an option of this operator: the fork's
    Correlation1D layer reads do_abs but its kernels never apply it, so the layer does not pass it). With
    pad = D and k = s1 = s2 = 1: out[c, y, x] = mean_ch f1[ch, y, x] f2[ch, y, x + c - D].
    Differentiable in f1 and f2. The parameters are checked as :class:`Correlation1DParams` checks them.
    """
    params = Correlation1DParams(kernel_size, max_displacement, pad, stride_1, stride_2, single_direction,
                                 correlation_type, do_abs)
    return correlation1d_with(f1, f2, params)


def correlation1d_with(f1: torch.Tensor, f2: torch.Tensor, params: Correlation1DParams) -> torch.Tensor:
    """:func:`correlation1d` with its parameters as one record."""
    return torch.ops.msfnet_caffe.correlation1d(f1, f2, *params.schema_args())


# The fake kernels, the autograd functions and the references receive the parameters in schema order.

def _fake(f1, f2, *params):
    return f1.new_empty(Correlation1dGeometry.of(f1, f2, *params).output_shape)


def _fake_backward(grad_output, f1, f2, *params):
    check_correlation1d_backward_args(grad_output, f1, f2, *params)
    return (torch.empty_like(f1, memory_format=torch.contiguous_format),
            torch.empty_like(f2, memory_format=torch.contiguous_format))


def _setup_context(ctx, inputs, output):
    f1, f2, *params = inputs
    ctx.save_for_backward(f1, f2)
    ctx.params = Correlation1DParams(*params)


def _backward(ctx, grad_output):
    f1, f2 = ctx.saved_tensors
    params = ctx.params.schema_args()
    grad_f1, grad_f2 = torch.ops.msfnet_caffe.correlation1d_backward(grad_output, f1, f2, *params)
    return (grad_f1, grad_f2) + (None,) * len(params)


def register() -> None:
    """Registers the fake kernels, the autograd formula and the CUDA (reference)
    kernels of the operators defined by the C++ library."""
    register_python_side(_OP, _BACKWARD_OP, fake=_fake, fake_backward=_fake_backward, backward=_backward,
                         setup_context=_setup_context, reference=reference.correlation1d_reference,
                         backward_reference=reference.correlation1d_backward_reference)
