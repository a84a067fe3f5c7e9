"""CRL's ``Remap`` layer (Pang et al., ICCVW 2017; its Caffe's ``remap_layer.cpp``, which has a CPU forward and
backward only): bilinear sampling of a value image at absolute pixel coordinates, each corner outside the image
read as 0. CRL's second stage uses it to warp the right image into the left view (``coord_map`` = the canonical
pixel grid minus the first stage's disparity along x).

It reads no parameter message. Neither of the project's other warps computes it: the disparity warp and the
fork's FlowWarp take an offset from the pixel's own position and treat a sample as a whole (valid when it lies in
the image, its right or bottom corner clamped into it), where Remap takes the position itself and zeroes each of
the four corners on its own, so a sample half a pixel outside still gets half of the border pixel. The computation
is pure PyTorch (a gather per corner) in CRL's operation order, with CRL's backward.
"""
from __future__ import annotations

import torch

from .base import Layer, Shape, shape_str
from .registry import register_layer

__all__ = ["RemapLayer", "remap"]


def _corners(values: torch.Tensor, coords: torch.Tensor):
    """Per top pixel: the four corners' flat indices into an (H0 · W0) plane and validity, and wx, wy."""
    n, _, h0, w0 = values.shape
    x, y = coords[:, 0].to(values.dtype), coords[:, 1].to(values.dtype)  # (N, H1, W1)
    x0, y0 = torch.floor(x), torch.floor(y)
    wx, wy = x - x0, y - y0
    corners = []
    zero = torch.zeros((), dtype=values.dtype, device=values.device)
    for dx, dy in ((0, 0), (0, 1), (1, 0), (1, 1)):  # CRL's order: 00, 01, 10, 11 (first digit x)
        cx, cy = x0 + dx, y0 + dy
        inside = (cx >= 0) & (cx <= w0 - 1) & (cy >= 0) & (cy <= h0 - 1)  # NaN: outside
        index = (torch.where(inside, cy, zero) * w0 + torch.where(inside, cx, zero)).to(torch.int64)
        corners.append((index.view(n, 1, -1), inside.unsqueeze(1)))
    return corners, wx.unsqueeze(1), wy.unsqueeze(1)


def _read(planes: torch.Tensor, index: torch.Tensor, inside: torch.Tensor, shape) -> torch.Tensor:
    n, c = planes.shape[:2]
    read = torch.gather(planes, 2, index.expand(n, c, index.shape[2])).view(shape)
    return torch.where(inside, read, torch.zeros((), dtype=planes.dtype, device=planes.device))


class _Remap(torch.autograd.Function):

    @staticmethod
    def forward(ctx, values, coords):
        n, c, h0, w0 = values.shape
        shape = (n, c, *coords.shape[2:])
        corners, wx, wy = _corners(values, coords)
        planes = values.reshape(n, c, h0 * w0)
        v00, v01, v10, v11 = (_read(planes, index, inside, shape) for index, inside in corners)
        out = (1 - wx) * (1 - wy) * v00 + (1 - wx) * wy * v01 + wx * (1 - wy) * v10 + wx * wy * v11
        ctx.save_for_backward(values, coords)
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        values, coords = ctx.saved_tensors
        n, c, h0, w0 = values.shape
        corners, wx, wy = _corners(values, coords)
        grad_values = grad_coords = None
        if ctx.needs_input_grad[0]:
            # Each top gradient times its corner weight, added into the corners inside the image.
            grad_values = torch.zeros(n, c, h0 * w0, dtype=values.dtype, device=values.device)
            weights = ((1 - wx) * (1 - wy), (1 - wx) * wy, wx * (1 - wy), wx * wy)
            for (index, inside), weight in zip(corners, weights):
                contribution = torch.where(inside, weight * grad, torch.zeros((), dtype=grad.dtype,
                                                                              device=grad.device))
                grad_values.scatter_add_(2, index.expand(n, c, index.shape[2]), contribution.reshape(n, c, -1))
            grad_values = grad_values.view(values.shape)
        if ctx.needs_input_grad[1]:
            planes = values.reshape(n, c, h0 * w0)
            v00, v01, v10, v11 = (_read(planes, index, inside, grad.shape) for index, inside in corners)
            # CRL's derivatives of the bilinear sum in wx and wy, summed over the channels.
            dx = (wy - 1) * v00 - wy * v01 + (1 - wy) * v10 + wy * v11
            dy = (wx - 1) * v00 - wx * v10 + (1 - wx) * v01 + wx * v11
            grad_coords = torch.stack([(dx * grad).sum(1), (dy * grad).sum(1)], 1).to(coords.dtype)
        return grad_values, grad_coords


def remap(values: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """CRL's Remap of ``values`` (N, C, H0, W0) at ``coords`` (N, 2, H1, W1); see :class:`RemapLayer`."""
    return _Remap.apply(values, coords)


@register_layer
class RemapLayer(Layer):
    """``Remap``: bottoms ``values`` (N, C, H0, W0) and ``coords`` (N, 2, H1, W1) (channel 0 the x, 1 the y
    position, in pixels of the values); one top.

    Top shape: ``(N, C, H1, W1)``.

    ``top[n, c, h, w]`` samples ``values[n, c]`` bilinearly at ``(x, y) = coords[n, :, h, w]``: with
    ``x0 = floor(x)``, ``y0 = floor(y)``, ``wx = x - x0``, ``wy = y - y0`` and ``V(x, y)`` the value at an
    integer position, 0 outside ``[0, W0 - 1] x [0, H0 - 1]`` (each corner on its own)::

        (1-wx)(1-wy) V(x0, y0) + (1-wx) wy V(x0, y0+1) + wx (1-wy) V(x0+1, y0) + wx wy V(x0+1, y0+1)

    in that order, in the inputs' dtype (CRL computes in float32 whatever the blob type: the same for a float
    net). Gradients (CRL's backward): the values get each top gradient scattered with the four corner weights
    into the corners inside the image; the coordinates get ``sum_c g · d/dwx`` and ``sum_c g · d/dwy`` of the
    sum above, which is the derivative except at integer coordinates (where floor jumps: the right-hand one).
    Set-up checks CRL's: two bottoms and one top, the same num, coords with 2 channels.
    """

    type_name = "Remap"
    draw_colour = "#66cccc"
    exact_bottoms = 2
    exact_tops = 1

    def top_shapes(self, bottom_shapes: list[Shape]) -> list[Shape]:
        names = self.spec.bottoms
        values, coords = (tuple(s) for s in bottom_shapes)
        self.require_4d_bottoms((values, coords))
        where = f" (bottoms '{names[0]}' {shape_str(values)}, '{names[1]}' {shape_str(coords)})"
        if values[0] != coords[0]:
            raise self.error("Remap requires num to be the same for both bottom blobs" + where)
        if coords[1] != 2:
            raise self.error("Remap requires coords blob (bottom[1]) to have only 2 channels" + where)
        return [(values[0], values[1], coords[2], coords[3])]

    def forward(self, values: torch.Tensor, coords: torch.Tensor) -> tuple[torch.Tensor]:
        self.top_shapes([tuple(values.shape), tuple(coords.shape)])
        return (remap(values, coords),)

    def describe(self) -> list[str]:
        return ["bilinear, each corner outside the image 0"]
