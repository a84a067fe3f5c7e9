"""The base of Caffe's Convolution and Deconvolution layers (BVLC ``base_conv_layer.cpp``, ``conv_layer.cpp``,
``deconv_layer.cpp``), one family: both read ``convolution_param`` (:data:`CONVOLUTION_PARAMETER`) and share
Caffe's ``BaseConvolutionLayer::LayerSetUp`` / ``Reshape`` logic, here :class:`BaseConvolutionLayer`; the
layers themselves are in ``convolution.py`` and ``deconvolution.py``.

The arithmetic is ``torch.nn.functional.conv{1,2,3}d`` / ``conv_transpose{1,2,3}d``; Caffe's im2col + GEMM gives
the same sums in another order (float32 rounding differences only).
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from msfnet_caffe.proto.caffe_layers import CONVOLUTION_PARAMETER, ConvolutionEngine

from .base import Layer, Shape, count, shape_str

__all__ = ["CONVOLUTION_PARAMETER", "BaseConvolutionLayer", "ConvolutionEngine"]


class BaseConvolutionLayer(Layer):
    """Caffe's BaseConvolutionLayer: parameter reading, blob creation and shape checks.

    Supported: 1, 2 or 3 spatial axes (all those after ``axis``; torch has no other convolutions), any
    ``axis`` (the axes before it are batch axes, as Caffe's ``num_``). Every bottom is convolved with the same
    weights into the top of the same index; all bottoms must have the same shape (Caffe's
    ``EqualNumBottomTopBlobs`` and "All inputs must have the same shape").

    Deviations, where Caffe would compute something odd instead of stopping: a zero ``stride_h``/``stride_w``
    (Caffe checks only ``stride`` for > 0) and a zero ``dilation`` are refused; a kernel extent larger than the
    padded input is refused (Caffe's C integer division would truncate towards zero and give an output of 1
    that im2col fills from the implicit zero padding).
    """

    param_field = "convolution_param"
    param_schema = CONVOLUTION_PARAMETER
    min_bottoms = 1
    min_tops = 1
    reverse_dimensions = False  # Caffe's reverse_dimensions(): True for Deconvolution

    # --- parameter reading ------------------------------------------------------------------------------------


    def _spatial(self, repeated: str, h: str, w: str, default: int | None,
                 num_spatial: int) -> tuple[int, ...]:
        """Caffe's reading of kernel_size/stride/pad/dilation: ``h``/``w`` (2-D only, not with the repeated
        field), else the repeated field given once for all spatial axes or once per axis (``default`` when
        not given; None: required)."""
        p = self.params
        if h and (p.is_set(h) or p.is_set(w)):
            if num_spatial != 2:
                raise self.error(f"{h} & {w} can only be used for 2D convolution (the input has {num_spatial} "
                                 f"spatial axes)", self.param_location(h if p.is_set(h) else w))
            if p[repeated]:
                raise self.error(f"either {repeated} or {h}/{w} should be specified; not both",
                                 self.param_location(repeated))
            if default is None or repeated == "stride":
                for one, other in ((h, w), (w, h)):
                    if not p.is_set(one) and p[one] == 0:
                        raise self.error(f"{one} is not set: {h} and {w} go together", self.param_location(other))
            return (p[h], p[w])
        values = p[repeated]
        if not values and default is not None:
            return (default,) * num_spatial
        if not values:
            raise self.error(f"no {repeated} given (set {repeated}, or {h} and {w} for 2D)",
                             self.param_location(repeated))
        if len(values) not in (1, num_spatial):
            raise self.error(f"{repeated} must be specified once, or once per spatial dimension "
                             f"({repeated} specified {len(values)} times; {num_spatial} spatial dims)",
                             self.param_location(repeated))
        return tuple(values[0 if len(values) == 1 else i] for i in range(num_spatial))

    def layer_setup(self, bottom_shapes: list[Shape], generator: torch.Generator | None) -> None:
        p = self.params
        if len(self.spec.tops) != len(bottom_shapes):
            raise self.error(f"needs as many tops as bottoms (Caffe's EqualNumBottomTopBlobs), got "
                             f"{len(bottom_shapes)} bottoms and {len(self.spec.tops)} tops")
        first = bottom_shapes[0]
        num_axes = len(first)
        if not -num_axes <= p.axis < num_axes:
            raise self.error(f"axis {p.axis} out of range for the {num_axes}-D bottom {shape_str(first)}",
                             self.param_location("axis"))
        self.channel_axis = p.axis % num_axes
        self.num_spatial = num_axes - self.channel_axis - 1
        if self.num_spatial not in (1, 2, 3):
            raise self.error(f"supports 1, 2 or 3 spatial axes after axis {self.channel_axis}, the bottom "
                             f"{shape_str(first)} has {self.num_spatial}")
        n = self.num_spatial
        kernel = self._spatial("kernel_size", "kernel_h", "kernel_w", None, n)
        names = ("kernel_h", "kernel_w") if p.is_set("kernel_h") or p.is_set("kernel_w") else ("kernel_size",) * n
        for name, value in zip(names, kernel):
            if value <= 0:
                raise self.error(f"filter dimensions must be nonzero (kernel {list(kernel)})",
                                 self.param_location(name))
        stride = self._spatial("stride", "stride_h", "stride_w", 1, n)
        if any(s <= 0 for s in stride):
            where = "stride" if p.stride else "stride_h" if stride[0] <= 0 else "stride_w"
            raise self.error(f"stride dimensions must be nonzero (stride {list(stride)})", self.param_location(where))
        pad = self._spatial("pad", "pad_h", "pad_w", 0, n)
        dilation = self._spatial("dilation", None, None, 1, n)
        if any(d <= 0 for d in dilation):
            raise self.error(f"dilation must be nonzero (dilation {list(dilation)})", self.param_location("dilation"))
        self.kernel, self.stride, self.pad, self.dilation = kernel, stride, pad, dilation

        self.channels = first[self.channel_axis]
        self.num_output = p.num_output
        if self.num_output <= 0:
            raise self.error("num_output must be > 0" + ("" if p.is_set("num_output") else
                                                         " (ConvolutionParameter.num_output is not set)"),
                             self.param_location("num_output"))
        self.group = p.group
        if self.group <= 0:
            raise self.error("group must be > 0", self.param_location("group"))
        if self.channels % self.group:
            raise self.error(f"the {self.channels} input channels are not a multiple of group {self.group}",
                             self.param_location("group"))
        if self.num_output % self.group:
            raise self.error(f"num_output {self.num_output} is not a multiple of group {self.group}",
                             self.param_location("group"))
        if self.reverse_dimensions:
            out_channels, in_channels = self.channels, self.num_output
        else:
            out_channels, in_channels = self.num_output, self.channels
        self.bias_term = p.bias_term
        self.add_blob((out_channels, in_channels // self.group) + kernel, p.weight_filler, generator)
        if self.bias_term:
            self.add_blob((self.num_output,), p.bias_filler, generator)

    @property
    def weight(self) -> torch.Tensor:
        """Blob 0, the filters."""
        return self.blobs[0]

    @property
    def bias(self) -> torch.Tensor | None:
        """Blob 1 when ``bias_term``, else None."""
        return self.blobs[1] if self.bias_term else None

    # --- shapes -----------------------------------------------------------------------------------------------

    def _output_dims(self, spatial: Sequence[int]) -> tuple[int, ...]:
        raise NotImplementedError

    def top_shapes(self, bottom_shapes: list[Shape]) -> list[Shape]:
        first = bottom_shapes[0]
        if len(first) != self.channel_axis + 1 + self.num_spatial:
            raise self.error(f"bottom num_axes may not change (set up for "
                             f"{self.channel_axis + 1 + self.num_spatial}, got {shape_str(first)})")
        if first[self.channel_axis] != self.channels:
            raise self.error(f"input size incompatible with convolution kernel: {first[self.channel_axis]} "
                             f"channels, set up for {self.channels}")
        for i, shape in enumerate(bottom_shapes[1:], 1):
            if tuple(shape) != tuple(first):
                raise self.error(f"all inputs must have the same shape: bottom 0 is {shape_str(first)}, bottom "
                                 f"{i} is {shape_str(shape)}")
        out = first[:self.channel_axis] + (self.num_output,) + self._output_dims(first[self.channel_axis + 1:])
        return [out] * len(bottom_shapes)

    # --- forward ----------------------------------------------------------------------------------------------

    def _convolve(self, x: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def forward(self, *bottoms: torch.Tensor) -> tuple[torch.Tensor, ...]:
        if self.channel_axis == 1:
            # One batch axis, torch's own layout: no reshape, so each top is the convolution's own tensor rather
            # than a view of it (an in-place ReLU on a view would make autograd copy its gradient through
            # CopySlices).
            return tuple(self._convolve(x) for x in bottoms)
        tops = []
        for x in bottoms:
            batch = x.shape[:self.channel_axis]
            channels_and_spatial = x.shape[self.channel_axis:]
            y = self._convolve(x.reshape((math.prod(batch),) + channels_and_spatial))
            tops.append(y.reshape(batch + y.shape[1:]))
        return tuple(tops)

    def may_overwrite_top(self, index: int, autograd: bool) -> bool:
        # Each top is a new tensor; the backward reads the bottom and the weights, never the top.
        return True

    def flops(self, bottom_shapes: Sequence[Shape], top_shapes: Sequence[Shape]) -> int:
        """2 · (weight's dim 1) · prod(kernel) per element of the convolution's output, which is the tops of a
        Convolution (``2 · top_count · (C / group) · prod(kernel)``) and the bottoms of a Deconvolution, its
        transpose (``2 · bottom_count · (num_output / group) · prod(kernel)``)."""
        per = self.weight.shape[1] * math.prod(self.kernel)
        outputs = bottom_shapes if self.reverse_dimensions else top_shapes
        return sum(2 * count(shape) * per for shape in outputs)

    def describe(self) -> list[str]:
        kernel = "x".join(str(k) for k in self.kernel)
        line = f"{self.num_output} out, kernel {kernel}, stride {self.stride[0]}, pad {self.pad[0]}"
        if self.group != 1:
            line += f", group {self.group}"
        return [line]

    def extra_repr(self) -> str:
        return (f"{super().extra_repr()}, num_output={getattr(self, 'num_output', '?')}, "
                f"kernel={getattr(self, 'kernel', '?')}, stride={getattr(self, 'stride', '?')}, "
                f"pad={getattr(self, 'pad', '?')}, dilation={getattr(self, 'dilation', '?')}, "
                f"group={getattr(self, 'group', '?')}")
