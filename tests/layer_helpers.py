"""Small helpers of the per-layer tests: write a ``layer { ... }`` block, build and set up its layer, locate
text in it, the two gradient checks of one-bottom layers, a convolution layer against its functional call, and
a counter of calls to a module's function (which arithmetic path a layer took)."""
from __future__ import annotations

import torch

from msfnet_caffe.layers.registry import build_layer
from msfnet_caffe.proto import parse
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


def gradcheck_float64(text, shape, avoid_zero=False):
    """torch's gradcheck of a one-bottom layer in float64, on a seeded normal bottom of ``shape``;
    ``avoid_zero`` moves values within 1e-3 of 0 (a kink) to 0.5."""
    layer, _ = make(text, shape)
    x = torch.randn(shape, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    if avoid_zero:
        x = torch.where(x.abs() < 1e-3, torch.full_like(x, 0.5), x)
    assert torch.autograd.gradcheck(lambda t: layer(t)[0], (x.requires_grad_(True),))


def check_gradient_eltwise(text, *checker_args, **checker_options):
    """Caffe's ``GradientChecker(*checker_args).CheckGradientEltwise`` of a one-bottom layer, on the
    (2, 3, 4, 5) normal bottom Caffe's tests fill (seed 1701); returns the checker's result."""
    layer, _ = make(text, (2, 3, 4, 5))
    x = torch.randn(2, 3, 4, 5, generator=torch.Generator().manual_seed(1701))
    return GradientChecker(*checker_args, **checker_options).check_gradient_eltwise(lambda b: layer(*b), [x])


def assert_matches_functional(layer, x, functional, generator, tolerance=1e-12):
    """The layer's top, and its gradients in ``x`` and the weight, equal ``functional(x, weight)``'s: a
    convolution layer against the ``torch.nn.functional`` call it stands for."""
    (top,) = layer(x)
    weight = layer.weight.detach().clone().requires_grad_()
    expected = functional(x, weight)
    torch.testing.assert_close(top, expected, rtol=tolerance, atol=tolerance)
    grad = torch.randn(top.shape, dtype=top.dtype, generator=generator)
    for one, other in zip(torch.autograd.grad(top, (x, layer.weight), grad),
                          torch.autograd.grad(expected, (x, weight), grad)):
        torch.testing.assert_close(one, other, rtol=tolerance, atol=tolerance)


def count_calls(monkeypatch, module, name):
    """Wraps ``module.name`` (for the test's duration) so that each call appends to the returned list: which
    of a layer's arithmetic paths a forward took."""
    calls = []
    function = getattr(module, name)
    monkeypatch.setattr(module, name, lambda *args: calls.append(args) or function(*args))
    return calls
