"""The FlowNet 2.0 Caffe fork's ``FlowWarp`` layer (``flow_warp_layer.cpp`` / ``flow_warp_layer.cu``): warps an
image by a two-channel optical flow with bilinear interpolation.

It reads ``flow_warp_param`` (FlowWarpParameter: ``fill_value`` ZERO (default) or NOT_A_NUMBER), declared with
the rest of caffe.proto in :mod:`msfnet_caffe.proto.caffe_layers`.

iResNet uses it on stereo pairs with the flow ``Concat(disparity, zeros)``. The computation is pure PyTorch (a
gather per corner, in the fork's float32 operation order) with a custom backward that is the fork's GPU
backward; see :class:`FlowWarpLayer` and docs/architecture.md for why the project's 1-D disparity-warp kernel
is not used for the zero-vertical-flow case.
"""
from __future__ import annotations

import torch

from msfnet_caffe.proto.caffe_layers import FLOW_WARP_PARAMETER
from msfnet_caffe.proto.caffe_layers import FillParameter as FlowWarpFill

from .base import Layer, Shape, shape_str
from .registry import register_layer

__all__ = ["FLOW_WARP_PARAMETER", "FlowWarpFill", "FlowWarpLayer", "flow_warp"]


# The GPU forward's NaN: the bit pattern 0xFFE00000 (a negative quiet NaN; the CPU forward's NAN is positive).
_GPU_NAN = torch.tensor([0xFFE00000 - (1 << 32)], dtype=torch.int32).view(torch.float32)[0]


def _samples(image: torch.Tensor, flow: torch.Tensor):
    """Per pixel: valid, the four corner indices into a (H * W) plane, alpha, beta, x2, y2, and R, B."""
    n, _, h, w = image.shape
    dtype = image.dtype
    xs = torch.arange(w, dtype=dtype, device=image.device).view(1, 1, w)
    ys = torch.arange(h, dtype=dtype, device=image.device).view(1, h, 1)
    x2 = xs + flow[:, 0].to(dtype)
    y2 = ys + flow[:, 1].to(dtype)
    valid = (x2 >= 0) & (y2 >= 0) & (x2 < w) & (y2 < h)  # NaN fails every comparison
    zero = torch.zeros((), dtype=dtype, device=image.device)
    left = torch.where(valid, x2, zero).to(torch.int64)  # int(x2): truncation, = floor for x2 >= 0
    top = torch.where(valid, y2, zero).to(torch.int64)
    right = torch.clamp(left + 1, max=w - 1)
    bottom = torch.clamp(top + 1, max=h - 1)
    alpha = torch.where(valid, x2 - left.to(dtype), zero)
    beta = torch.where(valid, y2 - top.to(dtype), zero)
    corners = [(t * w + l).view(n, 1, h * w) for t, l in ((top, left), (top, right), (bottom, left), (bottom, right))]
    return valid, corners, alpha, beta, x2, y2, right, bottom


def _gather(plane: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    n, c = plane.shape[:2]
    return torch.gather(plane, 2, index.expand(n, c, index.shape[2]))


class _FlowWarp(torch.autograd.Function):

    @staticmethod
    def forward(ctx, image, flow, fill_nan):
        n, c, h, w = image.shape
        valid, corners, alpha, beta, *_ = _samples(image, flow)
        planes = image.reshape(n, c, h * w)
        tl, tr, bl, br = (_gather(planes, index).view(n, c, h, w) for index in corners)
        a, b = alpha.unsqueeze(1), beta.unsqueeze(1)
        # The fork's expression, left to right: (1-a)*(1-b)*TL + a*(1-b)*TR + (1-a)*b*BL + a*b*BR.
        out = (1 - a) * (1 - b) * tl + a * (1 - b) * tr + (1 - a) * b * bl + a * b * br
        fill = _GPU_NAN.to(image.dtype) if fill_nan else torch.zeros((), dtype=image.dtype)
        out = torch.where(valid.unsqueeze(1), out, fill.to(image.device))
        ctx.save_for_backward(image, flow)
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        image, flow = ctx.saved_tensors
        n, c, h, w = image.shape
        valid, corners, alpha, beta, x2, y2, right, bottom = _samples(image, flow)
        v = valid.unsqueeze(1)
        a, b = alpha.unsqueeze(1), beta.unsqueeze(1)
        g = torch.where(v, grad, torch.zeros((), dtype=grad.dtype, device=grad.device))
        grad_image = grad_flow = None
        if ctx.needs_input_grad[0]:
            # Scatter of g * corner weight, as the kernel's (g * (1-a)) * (1-b) ... (invalid pixels add nothing).
            grad_image = torch.zeros(n, c, h * w, dtype=image.dtype, device=image.device)
            for index, weight in zip(corners, (g * (1 - a) * (1 - b), g * a * (1 - b), g * (1 - a) * b, g * a * b)):
                grad_image.scatter_add_(2, index.expand(n, c, h * w), weight.reshape(n, c, h * w))
            grad_image = grad_image.view(n, c, h, w)
        if ctx.needs_input_grad[1]:
            planes = image.reshape(n, c, h * w)
            tl, tr, bl, br = (_gather(planes, index).view(n, c, h, w) for index in corners)
            # gamma = B - y2 for the x flow and R - x2 for the y flow (the fork's formulas; with a clamped B
            # or R the two rows or columns are equal and the result is still the forward's derivative).
            gamma = (bottom.to(image.dtype) - y2).unsqueeze(1)
            gx = (g * (gamma * (tr - tl) + (1 - gamma) * (br - bl))).sum(1)
            gamma = (right.to(image.dtype) - x2).unsqueeze(1)
            gy = (g * (gamma * (bl - tl) + (1 - gamma) * (br - tr))).sum(1)
            zero = torch.zeros((), dtype=image.dtype, device=image.device)
            grad_flow = torch.stack([torch.where(valid, gx, zero), torch.where(valid, gy, zero)], 1).to(flow.dtype)
        return grad_image, grad_flow, None


def flow_warp(image: torch.Tensor, flow: torch.Tensor, fill: FlowWarpFill = FlowWarpFill.ZERO) -> torch.Tensor:
    """The fork's FlowWarp of ``image`` (N, C, H, W) by ``flow`` (N, 2, H, W); see :class:`FlowWarpLayer`."""
    return _FlowWarp.apply(image, flow, fill == FlowWarpFill.NOT_A_NUMBER)


@register_layer
class FlowWarpLayer(Layer):
    """``FlowWarp``: bottoms ``image`` (N, C, H, W) and ``flow`` (N, 2, H, W) (channel 0 the x flow, 1 the y
    flow); one top of the image's shape.

    ``top[n, c, y, x] = image[n, c, y2, x2]`` sampled bilinearly at ``x2 = x + flow_x``, ``y2 = y + flow_y``
    (float32 in the fork). Validity: ``0 <= x2 < W`` and ``0 <= y2 < H`` (NaN flow is invalid); invalid pixels
    get ``fill_value``: 0 (ZERO, the default) or NaN (NOT_A_NUMBER; the GPU's NaN, bit pattern 0xFFE00000).
    With ``L = int(x2)``, ``T = int(y2)``, ``R = min(L + 1, W - 1)``, ``B = min(T + 1, H - 1)``,
    ``a = x2 - L``, ``b = y2 - T``: ``(1-a)(1-b) TL + a(1-b) TR + (1-a) b BL + a b BR``.

    Gradients (the fork's GPU backward): the image gets each valid pixel's top gradient scattered with the four
    corner weights; the flow gets ``sum_c g * (gamma (TR - TL) + (1 - gamma)(BR - BL))`` with
    ``gamma = B - y2`` (x) and ``sum_c g * (gamma (BL - TL) + (1 - gamma)(BR - TR))`` with ``gamma = R - x2``
    (y), and 0 at invalid pixels. The fork's CPU backward leaves the flow gradient of invalid pixels unwritten
    (whatever the diff held before); that is not copied.
    """

    type_name = "FlowWarp"
    draw_colour = "#66cccc"
    param_field = "flow_warp_param"
    param_schema = FLOW_WARP_PARAMETER
    exact_bottoms = 2
    exact_tops = 1

    def top_shapes(self, bottom_shapes: list[Shape]) -> list[Shape]:
        names = self.spec.bottoms
        image, flow = (tuple(s) for s in bottom_shapes)
        self.require_4d_bottoms((image, flow))
        where = f" (bottoms '{names[0]}' {shape_str(image)}, '{names[1]}' {shape_str(flow)})"
        if image[0] != flow[0]:
            raise self.error("num of the inputs should be the same" + where)
        if flow[1] != 2:
            raise self.error("flow should have 2 channels: x-flow and y-flow" + where)
        if image[2:] != flow[2:]:
            raise self.error("height and width of the inputs should be the same" + where)
        return [image]

    def forward(self, image: torch.Tensor, flow: torch.Tensor) -> tuple[torch.Tensor]:
        self.top_shapes([tuple(image.shape), tuple(flow.shape)])
        return (flow_warp(image, flow, self.params.fill_value),)

    def describe(self) -> list[str]:
        return [f"fill {self.params.fill_value.name}"]
