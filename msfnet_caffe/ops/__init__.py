"""msfnet-caffe's custom operators: Correlation1D, the disparity warp, the few-output convolution and the
solver's fused update; and Caffe's im2col + GEMM convolutions (``im2col_gemm``, composed of torch operations).

Importing this package loads the C++ operator library (``_library``) and then
registers, from Python, what PyTorch expects there: fake kernels, autograd
formulas and the pure-PyTorch references as CUDA kernels.
"""
from . import _library, correlation, few_output_conv, solver_update, warp
from .correlation import correlation1d, correlation1d_with
from .few_output_conv import FEW_OUTPUTS_MAX, few_output_conv2d
from .im2col_gemm import GEMM_COLUMNS_MAX, im2col_conv2d, im2col_conv_transpose2d
from .reference import (
    correlation1d_backward_reference,
    correlation1d_reference,
    disparity_warp_backward_reference,
    disparity_warp_reference,
)
from .shapes import (
    Correlation1dGeometry,
    Correlation1DParamError,
    Correlation1DParams,
    Correlation1DParamTypeError,
    Correlation1DParamValueError,
    CorrelationType,
)
from .solver_update import fused_update_applies, solver_update_
from .warp import disparity_warp

_library.load_library()
correlation.register()
warp.register()
few_output_conv.register()
solver_update.register()


def cpu_isa() -> str:
    """Instruction set of the CPU kernels in use: avx512, avx2 or generic."""
    import torch

    return torch.ops.msfnet_caffe.cpu_isa()


__all__ = [
    "Correlation1DParamError",
    "Correlation1DParamTypeError",
    "Correlation1DParamValueError",
    "Correlation1DParams",
    "Correlation1dGeometry",
    "CorrelationType",
    "FEW_OUTPUTS_MAX",
    "GEMM_COLUMNS_MAX",
    "correlation1d",
    "correlation1d_with",
    "correlation1d_backward_reference",
    "correlation1d_reference",
    "cpu_isa",
    "disparity_warp",
    "disparity_warp_backward_reference",
    "disparity_warp_reference",
    "few_output_conv2d",
    "fused_update_applies",
    "im2col_conv2d",
    "im2col_conv_transpose2d",
    "solver_update_",
]
