"""AbsVal: Caffe golden case, sign(0) = 0, no in-place, errors, gradient checks."""
from __future__ import annotations

import pytest
import torch
from golden import check_single_layer_case, layer_cases_of

import msfnet_caffe.layers.activations  # noqa: F401  (registers AbsVal)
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


CASES = layer_cases_of("AbsVal")


def test_golden_cases_exist():
    assert "absval" in {c.name for c in CASES}


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_golden(case):
    check_single_layer_case(case)


def test_values_and_gradient_at_zero():
    layer, tops = make(layer_text("AbsVal"), (4,))
    assert tops == [(4,)]
    x = torch.tensor([-2.0, -0.0, 0.0, 3.0], requires_grad=True)
    (y,) = layer(x)
    torch.testing.assert_close(y.detach(), torch.tensor([2.0, 0.0, 0.0, 3.0]))
    (grad,) = torch.autograd.grad(y, x, torch.tensor([1.0, 5.0, 5.0, 2.0]))
    assert torch.equal(grad, torch.tensor([-1.0, 0.0, 0.0, 2.0]))  # caffe_cpu_sign(0) == 0


def test_no_in_place():
    with pytest.raises(LayerError, match="does not allow in-place") as info:
        make(layer_text("AbsVal", bottoms=("x",), tops=("x",)), (2,))
    assert str(info.value).startswith(LAYER_AT)


def test_has_no_parameters():
    text = layer_text("AbsVal", body="  relu_param { negative_slope: 1 }\n")
    with pytest.raises((LayerError, SchemaError)) as info:
        build(text)
    assert str(info.value).startswith(where(text, "relu_param"))


def test_gradcheck_float64():
    layer, _ = make(layer_text("AbsVal"), (3, 4))
    x = torch.randn(3, 4, dtype=torch.float64)
    x = torch.where(x.abs() < 1e-3, torch.full_like(x, 0.5), x).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda t: layer(t)[0], (x,))


def test_caffe_gradient_checker():
    layer, _ = make(layer_text("AbsVal"), (2, 3, 4, 5))
    x = torch.randn(2, 3, 4, 5, generator=torch.Generator().manual_seed(1701))
    # Caffe's TestAbsGradient: GradientChecker(1e-2, 1e-3, 1701, 0., 0.01).
    GradientChecker(1e-2, 1e-3, 1701, 0.0, 0.01).check_gradient_eltwise(lambda b: layer(*b), [x])
