"""Argument checks and output shapes of the two operators, shared by the fake
kernels, the reference implementations and the wrappers. The C++ kernels
implement the same rules in ``csrc/correlation1d_geometry.h`` and
``csrc/checks.h``; the tests hold the two to the same behaviour."""
from __future__ import annotations

import enum
from dataclasses import dataclass

import torch

from ._checks import check_floating, check_nchw, check_same_kind, shape_str

CORRELATION_OP = "correlation1d"
WARP_OP = "disparity_warp"


class CorrelationType(enum.IntEnum):
    """Caffe's ``CorrelationParameter.CorrelationType`` (same values)."""

    MULTIPLY = 0
    SUBTRACT = 1

    @classmethod
    def parse(cls, value: "CorrelationType | int | str") -> "CorrelationType":
        """Accepts the enum, its integer value or its Caffe name (any case)."""
        if isinstance(value, str):
            try:
                return cls[value.upper()]
            except KeyError:
                raise ValueError(
                    f"{CORRELATION_OP}: correlation_type must be one of {[m.name for m in cls]}, got {value!r}"
                ) from None
        if isinstance(value, bool) or not isinstance(value, int):
            raise TypeError(f"{CORRELATION_OP}: correlation_type must be a CorrelationType, int or str, got {value!r}")
        try:
            return cls(value)
        except ValueError:
            raise ValueError(
                f"{CORRELATION_OP}: correlation_type must be 0 (MULTIPLY) or 1 (SUBTRACT), got {value}"
            ) from None


def check_integer_params(**params: object) -> None:
    """Each of Correlation1D's integer parameters must be an int (not a bool or float)."""
    for name, value in params.items():
        if isinstance(value, bool) or not isinstance(value, int):
            raise TypeError(f"{CORRELATION_OP}: {name} must be an int, got {value!r}")


@dataclass(frozen=True)
class Correlation1dGeometry:
    """Caffe's Correlation1D geometry for inputs of shape (N, C, H, W).

    kr = (k - 1) // 2, border = D + kr, R = D // s2::

        out_width    = ceil((W + 2P - 2 border) / s1)
        out_height   = ceil((H - 2 kr) / s1)
        out_channels = R + 1 if single_direction != 0 else 2R + 1

    Output (c, y, x) reads the k x k patch at (y s1, x s1 + D) of f1 in the
    zero-padded width W + 2P, and the same patch moved by
    ``displacement(c) = (c + shift) s2`` in f2, with shift = -R, 0 or -(R + 1)
    for single_direction 0, +1 or -1.
    """

    batch: int
    channels: int
    height: int
    width: int
    kernel_size: int
    max_displacement: int
    pad: int
    stride_1: int
    stride_2: int
    single_direction: int
    correlation_type: CorrelationType
    do_abs: bool

    @classmethod
    def of(
        cls,
        f1: torch.Tensor,
        f2: torch.Tensor,
        kernel_size: int,
        max_displacement: int,
        pad: int,
        stride_1: int,
        stride_2: int,
        single_direction: int,
        correlation_type: "CorrelationType | int | str",
        do_abs: bool,
    ) -> "Correlation1dGeometry":
        """Checks the arguments as the C++ kernel does and returns the geometry."""
        op = CORRELATION_OP
        check_nchw(op, "f1", f1)
        check_nchw(op, "f2", f2)
        check_floating(op, "f1", f1)
        check_same_kind(op, "f1", f1, "f2", f2)
        if f1.shape != f2.shape:
            raise ValueError(f"{op}: f1 and f2 must have the same shape, got f1 {shape_str(f1)} and f2 {shape_str(f2)}")
        check_integer_params(kernel_size=kernel_size, max_displacement=max_displacement, pad=pad,
                             stride_1=stride_1, stride_2=stride_2, single_direction=single_direction)
        if kernel_size < 1 or kernel_size % 2 != 1:
            raise ValueError(f"{op}: kernel_size must be odd and >= 1, got {kernel_size}")
        if max_displacement < 0:
            raise ValueError(f"{op}: max_displacement must be >= 0, got {max_displacement}")
        if pad < 0:
            raise ValueError(f"{op}: pad must be >= 0, got {pad}")
        if stride_1 < 1:
            raise ValueError(f"{op}: stride_1 must be >= 1, got {stride_1}")
        if stride_2 < 1:
            raise ValueError(f"{op}: stride_2 must be >= 1, got {stride_2}")
        if single_direction not in (-1, 0, 1):
            raise ValueError(f"{op}: single_direction must be -1, 0 or 1, got {single_direction}")
        kind = CorrelationType.parse(correlation_type)
        if not isinstance(do_abs, bool):
            raise TypeError(f"{op}: do_abs must be a bool, got {do_abs!r}")
        if f1.shape[1] < 1:
            raise ValueError(f"{op}: f1 must have at least one channel, got shape {shape_str(f1)}")
        n, c, h, w = f1.shape
        g = cls(n, c, h, w, kernel_size, max_displacement, pad, stride_1, stride_2, single_direction, kind, do_abs)
        if g.out_width < 1:
            raise ValueError(
                f"{op}: empty output: f1 of shape {shape_str(f1)} has padded width W + 2*pad = {g.padded_width}, "
                f"which must exceed 2*(max_displacement + (kernel_size - 1)/2) = {2 * g.border}"
            )
        if g.out_height < 1:
            raise ValueError(
                f"{op}: empty output: f1 of shape {shape_str(f1)} has height {h}, "
                f"which must exceed kernel_size - 1 = {kernel_size - 1}"
            )
        return g

    @property
    def kernel_radius(self) -> int:
        return (self.kernel_size - 1) // 2

    @property
    def border(self) -> int:
        return self.max_displacement + self.kernel_radius

    @property
    def grid_radius(self) -> int:
        return self.max_displacement // self.stride_2

    @property
    def shift(self) -> int:
        r = self.grid_radius
        return -r if self.single_direction == 0 else (0 if self.single_direction > 0 else -(r + 1))

    @property
    def padded_width(self) -> int:
        return self.width + 2 * self.pad

    @property
    def out_channels(self) -> int:
        r = self.grid_radius
        return r + 1 if self.single_direction != 0 else 2 * r + 1

    @property
    def out_width(self) -> int:
        free = self.padded_width - 2 * self.border
        return -(-free // self.stride_1) if free > 0 else 0

    @property
    def out_height(self) -> int:
        free = self.height - 2 * self.kernel_radius
        return -(-free // self.stride_1) if free > 0 else 0

    @property
    def span(self) -> int:
        """Padded-x extent that one output row reads from f1, from x = D."""
        return (self.out_width - 1) * self.stride_1 + self.kernel_size

    @property
    def output_shape(self) -> tuple[int, int, int, int]:
        return (self.batch, self.out_channels, self.out_height, self.out_width)

    def displacement(self, c: int) -> int:
        """x offset in f2 of output channel c."""
        return (c + self.shift) * self.stride_2

    def params(self) -> tuple[int, int, int, int, int, int, int, bool]:
        """The operator's non-tensor arguments, in schema order."""
        return (self.kernel_size, self.max_displacement, self.pad, self.stride_1, self.stride_2,
                self.single_direction, int(self.correlation_type), self.do_abs)


def check_disparity_warp_inputs(feature: torch.Tensor, disparity: torch.Tensor) -> None:
    """feature (N, C, H, W) float32/float64; disparity (N, 1, H, W), same dtype and device."""
    op = WARP_OP
    check_nchw(op, "feature", feature)
    check_nchw(op, "disparity", disparity)
    check_floating(op, "feature", feature)
    check_same_kind(op, "feature", feature, "disparity", disparity)
    n, _, h, w = feature.shape
    if tuple(disparity.shape) != (n, 1, h, w):
        raise ValueError(
            f"{op}: disparity must have shape (N, 1, H, W) = [{n}, 1, {h}, {w}] to match feature of shape "
            f"{shape_str(feature)}, got {shape_str(disparity)}"
        )
    if w >= 2**31 - 1:
        raise ValueError(f"{op}: feature width must be below 2^31 - 1, got shape {shape_str(feature)}")


def check_grad_output(op: str, grad_output: torch.Tensor, ref: torch.Tensor, ref_name: str,
                      expected: tuple[int, ...], what: str) -> None:
    check_nchw(op, "grad_output", grad_output)
    check_same_kind(op, ref_name, ref, "grad_output", grad_output)
    if tuple(grad_output.shape) != tuple(expected):
        raise ValueError(
            f"{op}: grad_output must have {what} [{', '.join(str(s) for s in expected)}], got {shape_str(grad_output)}"
        )


def check_correlation1d_backward_args(grad_output, f1, f2, *params) -> Correlation1dGeometry:
    """The backward operator's checks: the forward's, and grad_output of the output's shape."""
    g = Correlation1dGeometry.of(f1, f2, *params)
    check_grad_output("correlation1d", grad_output, f1, "f1", g.output_shape, "the output's shape")
    return g
