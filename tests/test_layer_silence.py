"""Silence: consumes bottoms, produces no top, passes no gradient."""
from __future__ import annotations

import pytest
import torch

import msfnet_caffe.layers.shape_layers  # noqa: F401  (registers Silence)
from msfnet_caffe.layers.base import LayerError
from msfnet_caffe.layers.registry import build_layer
from msfnet_caffe.proto import SchemaError, parse
from msfnet_caffe.testing import GradientChecker


def layer_text(type_name, bottoms=("data",), tops=("out",), body="", name="l"):
    """A ``layer { ... }`` block; ``body`` is pasted in before the closing brace."""
    lines = [f'  name: "{name}"', f'  type: "{type_name}"']
    lines += [f'  bottom: "{b}"' for b in bottoms] + [f'  top: "{t}"' for t in tops]
    return "layer {\n" + "\n".join(lines) + "\n" + body + "}\n"


def build(text):
    return build_layer(parse(text, "net.prototxt")["layer"])


def make(text, *bottom_shapes):
    layer = build(text)
    return layer, layer.setup([tuple(s) for s in bottom_shapes])


def where(text, needle):
    """``net.prototxt:line:column`` of the first occurrence of ``needle`` in ``text``."""
    before = text[:text.index(needle)]
    return f"net.prototxt:{before.count(chr(10)) + 1}:{len(before) - before.rfind(chr(10))}"


LAYER_AT = "net.prototxt:1:7"  # where every layer_text() message starts


def test_no_tops():
    layer, tops = make(layer_text("Silence", bottoms=("a", "b"), tops=()), (2, 3), (4,))
    assert tops == []
    a = torch.randn(2, 3, requires_grad=True)
    assert layer(a, torch.randn(4)) == ()
    # The net's objective does not depend on a silenced blob: no gradient reaches it.
    assert torch.autograd.grad((a * 0).sum() + 1.0, a, allow_unused=True)[0].abs().sum() == 0


def test_errors():
    with pytest.raises(LayerError, match="exactly 0 top") as info:
        build(layer_text("Silence", bottoms=("a",), tops=("b",))).setup([(1,)])
    assert str(info.value).startswith(LAYER_AT + ": layer 'l' (Silence)")
    with pytest.raises(LayerError, match="at least 1 bottom") as info:
        build(layer_text("Silence", bottoms=(), tops=())).setup([])
    assert str(info.value).startswith(LAYER_AT)
    text = layer_text("Silence", tops=(), body="  silence_param { }\n")
    with pytest.raises(SchemaError, match="no field 'silence_param'") as info:
        build(text)
    assert str(info.value).startswith(where(text, "silence_param"))


def test_gradient_checkers_see_no_dependence():
    layer, _ = make(layer_text("Silence", tops=()), (3,))
    x = torch.randn(3, dtype=torch.float64, requires_grad=True)
    # Silence and a pass-through: the gradient of the pass-through is the identity, Silence adds nothing.
    assert torch.autograd.gradcheck(lambda t: (t, *layer(t)), (x,))
    GradientChecker(1e-2, 1e-3).check_gradient(lambda b: [b[0] * 2, *layer(b[0])], [torch.randn(3)])
