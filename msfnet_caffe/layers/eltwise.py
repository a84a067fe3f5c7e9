"""Caffe's Eltwise layer: element-wise PROD, SUM (with coefficients) or MAX of bottoms of one shape."""
from __future__ import annotations

import torch

from msfnet_caffe.proto.caffe_layers import ELTWISE_PARAMETER, EltwiseOp

from .base import ElementwiseLayer, Shape, shape_str
from .registry import register_layer

__all__ = ["ELTWISE_PARAMETER", "EltwiseLayer", "EltwiseOp"]


class _UnstableProd(torch.autograd.Function):
    """PROD with ``stable_prod_grad: false``: Caffe's gradient ``top_diff * top / bottom_i`` (inf/NaN where a
    bottom is 0, as in Caffe)."""

    @staticmethod
    def forward(ctx, *bottoms):
        top = bottoms[0] * bottoms[1]
        for bottom in bottoms[2:]:
            top = top * bottom
        ctx.save_for_backward(top, *bottoms)
        return top

    @staticmethod
    def backward(ctx, top_diff):
        top, *bottoms = ctx.saved_tensors
        return tuple(top / bottom * top_diff if ctx.needs_input_grad[i] else None
                     for i, bottom in enumerate(bottoms))


@register_layer
class EltwiseLayer(ElementwiseLayer):
    """``Eltwise``: every bottom has the same shape; top shape = that shape.

    - ``SUM`` (the default): ``y = sum_i coeff_i * x_i``; ``coeff`` is either absent (all 1) or one per bottom.
    - ``PROD``: ``y = x_0 * x_1 * ...``; no ``coeff``. The gradient of ``x_i`` is ``top_diff`` times the product
      of the other bottoms (``stable_prod_grad: true``, the default: zeros are fine) or ``top_diff * y / x_i``
      (``stable_prod_grad: false``, Caffe's division, inf/NaN at zeros).
    - ``MAX``: ``y = max_i x_i``. Only the arg max gets the gradient, chosen as Caffe's loop does: between
      bottoms 0 and 1 the test is ``x_0 > x_1`` (a tie goes to bottom 1); each later bottom k wins only with
      ``x_k > current max`` (a tie keeps the earlier winner). ``coeff`` is ignored.

    A single bottom is allowed (as in the DispNet Caffe fork): ``y = coeff_0 * x_0`` for SUM, ``y = x_0``
    otherwise (a view).
    """

    type_name = "Eltwise"
    param_field = "eltwise_param"
    param_schema = ELTWISE_PARAMETER
    min_bottoms = 1
    exact_tops = 1
    draw_colour = "#cccccc"

    def layer_setup(self, bottom_shapes: list[Shape], generator: torch.Generator | None) -> None:
        p = self.params
        if p.coeff and len(p.coeff) != len(self.spec.bottoms):
            raise self.error(f"Eltwise takes one coefficient per bottom blob: {len(p.coeff)} coeff for "
                             f"{len(self.spec.bottoms)} bottoms", p.location_of("coeff"))
        if p.operation == EltwiseOp.PROD and p.coeff:
            raise self.error("Eltwise only takes coefficients for summation (operation SUM), not PROD",
                             p.location_of("coeff"))

    def describe(self) -> list[str]:
        p = self.params
        coeff = f" {', '.join(f'{c:g}' for c in p.coeff)}" if p.coeff else ""
        return [f"{p.operation.name}{coeff}"]

    def top_shapes(self, bottom_shapes: list[Shape]) -> list[Shape]:
        first = tuple(bottom_shapes[0])
        for name, shape in zip(self.spec.bottoms[1:], bottom_shapes[1:]):
            if tuple(shape) != first:
                raise self.error(f"bottoms must all have the same shape: '{name}' is {shape_str(shape)}, "
                                 f"'{self.spec.bottoms[0]}' is {shape_str(first)}")
        return [first]

    def may_overwrite_top(self, index: int, autograd: bool) -> bool:
        # A new tensor except for one bottom passed through as a view (see forward); of the backward formulas
        # only the unstable PROD's reads the top.
        p = self.params
        if len(self.spec.bottoms) == 1:
            return p.operation == EltwiseOp.SUM and bool(p.coeff) and p.coeff[0] != 1.0
        return not (autograd and p.operation == EltwiseOp.PROD and not p.stable_prod_grad)

    def forward(self, *bottoms: torch.Tensor) -> tuple[torch.Tensor]:
        p = self.params
        op = p.operation
        if op == EltwiseOp.SUM:
            coeffs = p.coeff or (1.0,) * len(bottoms)
            top = None
            for coeff, bottom in zip(coeffs, bottoms):
                term = bottom if coeff == 1.0 else bottom * coeff
                top = term if top is None else top + term
            return (top.view_as(top) if top is bottoms[0] else top,)
        if len(bottoms) == 1:
            return (bottoms[0].view_as(bottoms[0]),)
        if op == EltwiseOp.PROD:
            if not p.stable_prod_grad:
                return (_UnstableProd.apply(*bottoms),)
            top = bottoms[0] * bottoms[1]
            for bottom in bottoms[2:]:
                top = top * bottom
            return (top,)
        # MAX, with Caffe's tie rules: torch.where routes the gradient to the branch it picked.
        top = torch.where(bottoms[0] > bottoms[1], bottoms[0], bottoms[1])
        for bottom in bottoms[2:]:
            top = torch.where(bottom > top, bottom, top)
        return (top,)
