"""DispNet's Caffe-fork ``L1Loss`` layer (``l1loss_layer.cu``), with its NaN masking and plateau.

L1LossParameter as read here (the fork's caffe.proto)::

    optional bool l2_per_location = 1 [default = false];
    optional bool normalize_by_num_entries = 3 [default = false];
    optional float epsilon = 4 [default = 1e-2];   // smoothing of the per-location L2 norm near 0
    optional float plateau = 3001 [default = 0];   // errors below it give no loss and no gradient

The fork also declares ``l2_prescale_by_channels`` (old style: with ``l2_per_location`` the channel sum of
squares is divided by the channel count); it reads, and is refused at set-up when true (not implemented here).
LayerParameter's ``loss_param`` is not read.
"""
from __future__ import annotations

import torch

from msfnet_caffe.proto.caffe_layers import L1_LOSS_PARAMETER

from .base import Layer, Shape, count, shape_str
from .registry import register_layer

__all__ = ["L1_LOSS_PARAMETER", "L1LossLayer"]


class _L1LossFunction(torch.autograd.Function):
    """The fork's forward and backward on ``diff = bottom0 - bottom1`` (see :class:`L1LossLayer`)."""

    @staticmethod
    def forward(ctx, diff, l2_per_location, normalize, epsilon, plateau):
        x = diff if diff.dim() >= 2 else diff.reshape(diff.shape[0] if diff.dim() else 1, 1)
        mask = x == x  # FindNotNaNs
        zero = torch.zeros((), dtype=x.dtype, device=x.device)
        if normalize:
            norm = mask.sum().to(x.dtype) / x.shape[1]
        else:
            norm = torch.tensor(float(x.shape[0]), dtype=x.dtype, device=x.device)
        if l2_per_location:
            d = torch.where(mask, x, zero)  # KillMasked
            s = (d * d).sum(dim=1, keepdim=True)  # square layer, then the channel-sum convolution
            root = torch.sqrt(s + epsilon)  # Power layer: (epsilon + s) ^ 0.5
            factor = d / root
            if plateau > 0:
                # Locations whose error sqrt(s) is below the plateau give no loss and no gradient.
                below = s < plateau * plateau
                root = torch.where(below, zero, root)
                factor = torch.where(below, zero, factor)
            loss = root.sum() / norm
        else:
            keep = mask
            if plateau > 0:
                keep = keep & ~(x.abs() < plateau)  # MaskPlateauValues
            d = torch.where(keep, x, zero)  # KillMasked
            sign = torch.where(d > 0, torch.ones_like(d), -torch.ones_like(d))  # ComputeSign: 0 -> -1
            loss = (d * sign).sum() / norm
            factor = torch.where(keep, sign, zero)
        ctx.save_for_backward(factor.reshape(diff.shape), norm)
        return loss

    @staticmethod
    def backward(ctx, grad):
        factor, norm = ctx.saved_tensors
        return factor * (grad / norm), None, None, None, None


@register_layer
class L1LossLayer(Layer):
    """``L1Loss``: one or two bottoms, one top; the top is 0-d (shape ``()``, Caffe's loss blob).

    With ``diff = bottom0 - bottom1`` (or ``diff = bottom0`` with one bottom: the loss of bottom 0 against 0),
    entries where ``diff`` is NaN (a NaN in either bottom, typically the ground truth) are masked: no loss, no
    gradient. ``norm`` is ``N = shape[0]`` or, with ``normalize_by_num_entries``, the number of non-NaN entries
    divided by the channels ``shape[1]`` (counted before the plateau masking).

    - L1 (default): ``loss = sum |diff| / norm`` over the unmasked entries; gradient
      ``top_diff * sign(diff) / norm`` with the fork's ``sign(x) = x > 0 ? 1 : -1`` (so -1 at exactly 0).
      ``plateau > 0``: entries with ``|diff| < plateau`` are masked too (no loss, no gradient).
    - ``l2_per_location``: masked entries are set to 0, ``s = sum_c diff^2`` per location and
      ``loss = sum_locations sqrt(s + epsilon) / norm``, gradient ``top_diff * diff / sqrt(s + epsilon) / norm``.
      A fully masked location still adds ``sqrt(epsilon)``. ``plateau > 0``: locations whose error is below
      it (``s < plateau^2``) give no loss and no gradient, as the project's issue specifies ("plateau zeroes
      errors below it").

    Gradients reach bottom 0 and, negated, bottom 1 (the fork's Eltwise difference), where they require grad.
    The bottoms must agree on ``shape[0]`` and on the count; bottom 1 is read in bottom 0's layout; at most 4 axes
    (the fork uses the legacy num() and channels()).

    With one bottom the fork kills the NaNs of bottom 0 in place (its data blob is the difference blob); here
    the bottom is not modified.
    """

    type_name = "L1Loss"
    param_field = "l1_loss_param"
    param_schema = L1_LOSS_PARAMETER
    min_bottoms = 1
    max_bottoms = 2
    exact_tops = 1
    is_loss = True

    def layer_setup(self, bottom_shapes: list[Shape], generator: torch.Generator | None) -> None:
        if self.params.l2_prescale_by_channels:
            raise self.error("l1_loss_param.l2_prescale_by_channels: true is not implemented here",
                             self.param_location("l2_prescale_by_channels"))

    def top_shapes(self, bottom_shapes: list[Shape]) -> list[Shape]:
        shapes = [tuple(s) for s in bottom_shapes]
        names = self.spec.bottoms
        for name, shape in zip(names, shapes):
            if not 1 <= len(shape) <= 4:
                raise self.error(f"bottom '{name}' of shape {shape_str(shape)} must have 1 to 4 axes (the fork uses "
                                 f"the legacy num() and channels())")
        if len(shapes) == 2:
            a, b = shapes
            if a[0] != b[0] or count(a) != count(b):
                raise self.error(f"bottoms must have the same num and count: '{names[0]}' is {shape_str(a)}, "
                                 f"'{names[1]}' is {shape_str(b)}")
        return [()]

    def forward(self, *bottoms: torch.Tensor) -> tuple[torch.Tensor]:
        self.top_shapes([tuple(b.shape) for b in bottoms])
        x0 = bottoms[0]
        diff = x0 - bottoms[1].reshape(x0.shape) if len(bottoms) == 2 else x0
        p = self.params
        loss = _L1LossFunction.apply(diff, bool(p.l2_per_location), bool(p.normalize_by_num_entries),
                                     float(p.epsilon), float(p.plateau))
        return (loss,)
