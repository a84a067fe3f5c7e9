"""Crop against real Caffe's golden case, plus its shape and offset rules, gradient and located errors."""
from __future__ import annotations

import pytest
import torch
from golden import check_single_layer_case, layer_cases_of

import msfnet_caffe.layers.crop  # noqa: F401  (registers Crop)
from msfnet_caffe.layers.base import LayerError
from msfnet_caffe.layers.crop import CROP_PARAMETER
from msfnet_caffe.layers.registry import build_layer
from msfnet_caffe.proto import SchemaError, parse
from msfnet_caffe.testing import GradientChecker

CASES = layer_cases_of("Crop")


def make_layer(body: str | None, bottoms=("data", "ref"), tops=("crop",)):
    """One Crop layer; its crop_param (when ``body`` is not None) starts on line 2 of net.prototxt and its body
    is on line 3."""
    text = ('layer { name: "crop" type: "Crop" ' + " ".join(f'bottom: "{b}"' for b in bottoms) + " "
            + " ".join(f'top: "{t}"' for t in tops) + ("" if body is None else "\n  crop_param {\n" + body + "\n  }")
            + "\n}\n")
    return build_layer(parse(text, "net.prototxt").get_all("layer")[0])


def test_golden_case_exists():
    assert [c.name for c in CASES] == ["crop_axis2"]


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_golden_case(case):
    check_single_layer_case(case)


def test_defaults():
    d = CROP_PARAMETER.defaults()
    assert (d.axis, d.offset) == (2, ())


@pytest.mark.parametrize("body, data, ref, top, index", [
    (None, (2, 3, 9, 10), (2, 3, 5, 6), (2, 3, 5, 6), (slice(None), slice(None), slice(0, 5), slice(0, 6))),
    ("offset: 2", (2, 3, 9, 10), (7, 7, 5, 6), (2, 3, 5, 6), (slice(None), slice(None), slice(2, 7), slice(2, 8))),
    ("offset: 1 offset: 4", (2, 3, 9, 10), (1, 1, 5, 6), (2, 3, 5, 6),
     (slice(None), slice(None), slice(1, 6), slice(4, 10))),
    ("axis: 1 offset: 1 offset: 0 offset: 3", (2, 3, 9, 10), (1, 2, 9, 6), (2, 2, 9, 6),
     (slice(None), slice(1, 3), slice(0, 9), slice(3, 9))),
    ("axis: -1 offset: 3", (2, 3, 9, 10), (1, 1, 1, 7), (2, 3, 9, 7), (Ellipsis, slice(3, 10))),
    ("axis: 0 offset: 1", (3, 4, 5), (2, 2, 2), (2, 2, 2), (slice(1, 3), slice(1, 3), slice(1, 3))),
    ("offset: 0", (2, 3, 4, 5), (2, 3, 4, 5, 6), (2, 3, 4, 5), (Ellipsis,)),  # extra reference axes unread
])
def test_shapes_and_offsets(body, data, ref, top, index):
    layer = make_layer(body)
    assert layer.setup([data, ref]) == [top]
    x = torch.randn(data, requires_grad=True)
    (y,) = layer(x, torch.zeros(ref))
    assert tuple(y.shape) == top
    torch.testing.assert_close(y, x[index])


def test_gradient_goes_to_bottom_0_only():
    layer = make_layer("axis: 2 offset: 1 offset: 2")
    layer.setup([(2, 3, 9, 10), (2, 3, 5, 6)])
    x = torch.randn(2, 3, 9, 10, requires_grad=True)
    ref = torch.randn(2, 3, 5, 6, requires_grad=True)
    (y,) = layer(x, ref)
    g = torch.randn_like(y)
    grad_x, grad_ref = torch.autograd.grad((y * g).sum(), [x, ref], allow_unused=True)
    assert grad_ref is None  # Caffe leaves the reference's diff at 0
    expected = torch.zeros_like(x)
    expected[:, :, 1:6, 2:8] = g
    assert torch.equal(grad_x, expected)


def test_gradient_checkers():
    layer = make_layer("offset: 1")
    layer.setup([(1, 2, 4, 5), (1, 2, 2, 3)])
    x = torch.randn(1, 2, 4, 5, dtype=torch.float64, requires_grad=True)
    ref = torch.zeros(1, 2, 2, 3, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda x: layer(x, ref)[0], (x,))
    result = GradientChecker(1e-2, 1e-3).check_gradient_exhaustive(lambda b: layer(*b), [x.detach(), ref],
                                                                   check_bottom=0)
    assert result.num_checked == x.numel() * 12


# --- located errors -------------------------------------------------------------------------------------------


def setup_error(body, shapes, bottoms=("data", "ref")) -> LayerError:
    layer = make_layer(body, bottoms=bottoms)
    with pytest.raises(LayerError) as info:
        layer.setup(shapes)
    return info.value


def test_offset_too_large():
    error = setup_error("axis: 2\n    offset: 5 offset: 1", [(2, 3, 9, 10), (2, 3, 5, 6)])
    assert str(error).startswith("net.prototxt:4:5: layer 'crop' (Crop): the crop for dimension 2 is out-of-bounds")
    assert "size 5 and offset 5" in error.reason
    # A reference larger than the data, no offsets: the location is the layer's crop_param.
    error = setup_error("axis: 3", [(2, 3, 9, 10), (2, 3, 9, 11)])
    assert error.location.line == 2 and "dimension 3" in error.reason
    layer = make_layer("offset: 1")
    layer.setup([(1, 1, 4, 4), (1, 1, 3, 3)])
    with pytest.raises(LayerError, match="out-of-bounds"):
        layer(torch.zeros(1, 1, 4, 4), torch.zeros(1, 1, 4, 3))


def test_offset_count_must_match_the_cropped_axes():
    error = setup_error("axis: 1\n    offset: 1 offset: 1", [(2, 3, 9, 10), (2, 3, 5, 6)])
    assert error.location.line == 4 and "(2) must be equal to the number of dimensions following axis 1 (3)" in \
        error.reason


def test_axis_out_of_range_and_short_reference():
    error = setup_error("\n    axis: 4", [(2, 3, 9, 10), (2, 3, 5, 6)])
    assert error.location.line == 4 and "axis 4" in error.reason
    assert "axis -5" in setup_error("axis: -5", [(2, 3, 9, 10), (2, 3, 5, 6)]).reason
    assert "fewer axes" in setup_error(None, [(2, 3, 9, 10), (2, 3, 5)]).reason


def test_wrong_number_of_bottoms():
    error = setup_error(None, [(2, 3, 9, 10)], bottoms=("data",))
    assert "exactly 2 bottom blobs, got 1" in error.reason and error.location.line == 1
    assert "got 3" in setup_error(None, [(1, 1, 2, 2)] * 3, bottoms=("a", "b", "c")).reason


def test_unknown_field():
    with pytest.raises(SchemaError) as info:
        make_layer("axis: 2\n    offsets: 1")
    assert str(info.value).startswith("net.prototxt:4:5: CropParameter has no field 'offsets'")
    with pytest.raises(SchemaError, match="uint32"):
        make_layer("offset: -1")
