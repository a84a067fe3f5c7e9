"""Testing utilities: a port of Caffe's GradientChecker."""

from msfnet_caffe.testing.gradient_checker import (
    MAX_REPORTED_FAILURES,
    SINGLE_ELEMENT_LOSS_WEIGHT,
    GradientChecker,
    GradientCheckError,
    GradientCheckResult,
    GradientMismatch,
    check_gradient,
    check_gradient_eltwise,
    check_gradient_exhaustive,
    check_gradient_single,
)

__all__ = [
    "MAX_REPORTED_FAILURES",
    "SINGLE_ELEMENT_LOSS_WEIGHT",
    "GradientChecker",
    "GradientCheckError",
    "GradientCheckResult",
    "GradientMismatch",
    "check_gradient",
    "check_gradient_eltwise",
    "check_gradient_exhaustive",
    "check_gradient_single",
]
