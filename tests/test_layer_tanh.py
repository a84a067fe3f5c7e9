"""TanH: Caffe golden case, values, errors, gradient checks."""
from __future__ import annotations

import pytest
import torch
from golden import check_single_layer_case, layer_cases_of

import msfnet_caffe.layers.activations  # noqa: F401  (registers TanH)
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


CASES = layer_cases_of("TanH")


def test_golden_cases_exist():
    assert "tanh" in {c.name for c in CASES}


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_golden(case):
    check_single_layer_case(case)


def test_values_and_gradient():
    layer, tops = make(layer_text("TanH", bottoms=("x",), tops=("x",)), (3,))  # in place is allowed
    assert tops == [(3,)]
    x = torch.tensor([-1.0, 0.0, 0.5], requires_grad=True)
    (y,) = layer(x)
    torch.testing.assert_close(y.detach(), torch.tanh(x.detach()))
    (grad,) = torch.autograd.grad(y.sum(), x)
    torch.testing.assert_close(grad, 1 - torch.tanh(x.detach()) ** 2)


def test_errors():
    with pytest.raises(LayerError, match="exactly 1 bottom") as info:
        build(layer_text("TanH", bottoms=())).setup([])
    assert str(info.value).startswith(LAYER_AT)
    text = layer_text("TanH", body="  tanh_param { engine: FAST }\n")
    with pytest.raises(SchemaError, match="DEFAULT, CAFFE, CUDNN") as info:
        build(text)
    assert str(info.value).startswith(where(text, "engine"))


def test_gradcheck_float64():
    layer, _ = make(layer_text("TanH"), (3, 4))
    x = torch.randn(3, 4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: layer(t)[0], (x,))


def test_caffe_gradient_checker():
    layer, _ = make(layer_text("TanH"), (2, 3, 4, 5))
    x = torch.randn(2, 3, 4, 5, generator=torch.Generator().manual_seed(1701))
    GradientChecker(1e-2, 1e-3).check_gradient_eltwise(lambda b: layer(*b), [x])
