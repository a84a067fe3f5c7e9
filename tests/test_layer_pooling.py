"""Pooling against real Caffe's golden cases and against a loop-by-loop port of Caffe's CPU code
(``PoolingLayer::Forward_cpu`` / ``Backward_cpu``), plus its shape rule, tie rule, AVE divisor, errors and
gradients."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from golden import check_single_layer_case, layer_cases_of

import msfnet_caffe.layers.pooling  # noqa: F401  (registers Pooling)
from msfnet_caffe.layers.base import LayerError
from msfnet_caffe.layers.pooling import POOLING_PARAMETER, PoolMethod, RoundMode, pooled_size
from msfnet_caffe.layers.registry import build_layer
from msfnet_caffe.proto import SchemaError, parse
from msfnet_caffe.testing import GradientChecker

CASES = layer_cases_of("Pooling")
FLT_MAX = float(np.finfo(np.float32).max)


def make_layer(body: str, tops=("pool",), bottoms=("data",)):
    """One Pooling layer whose pooling_param starts on line 2 of net.prototxt (its body on line 3)."""
    text = ('layer { name: "pool" type: "Pooling" ' + " ".join(f'bottom: "{b}"' for b in bottoms) + " "
            + " ".join(f'top: "{t}"' for t in tops) + "\n  pooling_param {\n" + body + "\n  }\n}\n")
    return build_layer(parse(text, "net.prototxt").get_all("layer")[0])


def caffe_pooling(x: np.ndarray, top_diff: np.ndarray | None, method: str, kernel, stride, pad, round_mode="CEIL"):
    """Caffe's PoolingLayer CPU code, loop by loop (MAX or AVE): returns top, mask, bottom_diff."""
    n, c, height, width = x.shape
    (kh, kw), (sh, sw), (ph, pw) = kernel, stride, pad
    rnd = math.ceil if round_mode == "CEIL" else math.floor
    out_h = int(rnd(np.float32(height + 2 * ph - kh) / np.float32(sh))) + 1
    out_w = int(rnd(np.float32(width + 2 * pw - kw) / np.float32(sw))) + 1
    if ph or pw:
        if (out_h - 1) * sh >= height + ph:
            out_h -= 1
        if (out_w - 1) * sw >= width + pw:
            out_w -= 1
    top = np.zeros((n, c, out_h, out_w), np.float64)
    mask = np.full((n, c, out_h, out_w), -1, np.int64)
    diff = np.zeros(x.shape, np.float64)
    for b in range(n):
        for ch in range(c):
            for i in range(out_h):
                for j in range(out_w):
                    hstart, wstart = i * sh - ph, j * sw - pw
                    if method == "MAX":
                        hend, wend = min(hstart + kh, height), min(wstart + kw, width)
                        hstart, wstart = max(hstart, 0), max(wstart, 0)
                        best = -FLT_MAX
                        for h in range(hstart, hend):
                            for w in range(wstart, wend):
                                if x[b, ch, h, w] > best:
                                    best, mask[b, ch, i, j] = x[b, ch, h, w], h * width + w
                        top[b, ch, i, j] = best
                        if top_diff is not None and mask[b, ch, i, j] >= 0:
                            h, w = divmod(int(mask[b, ch, i, j]), width)
                            diff[b, ch, h, w] += top_diff[b, ch, i, j]
                    else:
                        hend, wend = min(hstart + kh, height + ph), min(wstart + kw, width + pw)
                        pool_size = (hend - hstart) * (wend - wstart)
                        hstart, wstart = max(hstart, 0), max(wstart, 0)
                        hend, wend = min(hend, height), min(wend, width)
                        top[b, ch, i, j] = x[b, ch, hstart:hend, wstart:wend].sum() / pool_size
                        if top_diff is not None:
                            diff[b, ch, hstart:hend, wstart:wend] += top_diff[b, ch, i, j] / pool_size
    return top, mask, diff


def params_text(method, kernel, stride, pad, round_mode="CEIL"):
    return (f"pool: {method} kernel_h: {kernel[0]} kernel_w: {kernel[1]} stride_h: {stride[0]} "
            f"stride_w: {stride[1]} pad_h: {pad[0]} pad_w: {pad[1]} round_mode: {round_mode}")


def test_golden_cases_exist():
    assert {"pool_max_ceil", "pool_ave_ceil", "pool_max_pad1", "pool_ave_pad1", "pool_ave_k2s2p1_clip"} <= {
        c.name for c in CASES}


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_golden_case(case):
    check_single_layer_case(case)


def test_defaults():
    d = POOLING_PARAMETER.defaults()
    assert (d.pool, d.pad, d.stride, d.global_pooling, d.round_mode) == (PoolMethod.MAX, 0, 1, False, RoundMode.CEIL)


# --- shapes ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("size, kernel, stride, pad, round_mode, expected", [
    (5, 2, 2, 1, "CEIL", 3),    # ceil(5/2)+1 = 4, but (4-1)*2 = 6 >= 5+1: the last window starts in the padding
    (5, 2, 2, 1, "FLOOR", 3),   # floor(5/2)+1 = 3, (3-1)*2 = 4 < 6
    (7, 2, 2, 1, "CEIL", 4),    # pool_ave_k2s2p1_clip's rows
    (9, 2, 2, 1, "CEIL", 5),
    (8, 3, 2, 0, "CEIL", 4),    # no padding: the last window runs past the input, no clipping
    (8, 3, 2, 0, "FLOOR", 3),
    (7, 3, 2, 1, "CEIL", 4),    # ceil(6/2)+1 = 4, (4-1)*2 = 6 < 8
    (6, 3, 3, 2, "CEIL", 3),    # ceil(7/3)+1 = 4, (4-1)*3 = 9 >= 6+2: clipped
    (5, 1, 3, 0, "CEIL", 3),    # stride > kernel, no padding: the last window lies entirely past the input
    (2, 3, 1, 0, "CEIL", 0),    # kernel past the input: ceil(-1/1)+1 = 0, refused
    (2, 3, 2, 0, "CEIL", 1),    # ceil(-1/2) = 0 (float ceil of -0.5), + 1
    (1, 1, 1, 0, "FLOOR", 1),
])
def test_output_size(size, kernel, stride, pad, round_mode, expected):
    layer = make_layer(f"kernel_size: {kernel} stride: {stride} pad: {pad} round_mode: {round_mode}")
    if pooled_size(size, kernel, stride, pad, RoundMode[round_mode]) <= 0:
        with pytest.raises(LayerError, match="no output"):
            layer.setup([(1, 1, size, size)])
        return
    (top,) = layer.setup([(1, 1, size, size)])
    assert top == (1, 1, expected, expected)
    for method in ("MAX", "AVE"):
        layer = make_layer(f"pool: {method} kernel_size: {kernel} stride: {stride} pad: {pad} round_mode: {round_mode}")
        layer.setup([(1, 1, size, size)])
        assert tuple(layer(torch.randn(1, 1, size, size))[0].shape) == top


def test_clipping_only_with_padding():
    # in = 5, k = 2, s = 2, p = 1: ceil(5/2) + 1 = 4 windows starting at -1, 1, 3, 5; the last starts in the
    # padding (5 >= in + p - ... (4-1)*2 = 6 >= 5 + 1), so Caffe drops it: 3.
    assert pooled_size(5, 2, 2, 1, RoundMode.CEIL) == 4
    assert make_layer("kernel_size: 2 stride: 2 pad: 1").setup([(1, 1, 5, 5)]) == [(1, 1, 3, 3)]
    # pad_h only: the clipping test applies to both axes (Caffe: "if (pad_h_ || pad_w_)").
    layer = make_layer("kernel_size: 1 stride: 3 pad_h: 0 pad_w: 0")
    assert layer.setup([(1, 1, 5, 5)]) == [(1, 1, 3, 3)]
    layer = make_layer("kernel_size: 2 stride: 3 pad_h: 1 pad_w: 0")
    # H: ceil((5+2-2)/3)+1 = 3, (3-1)*3 = 6 >= 5+1: 2.  W: ceil((5-2)/3)+1 = 2, (2-1)*3 = 3 < 5: 2.
    assert layer.setup([(1, 1, 5, 5)]) == [(1, 1, 2, 2)]
    # Without padding no clipping: 8 rows, k3 s2 -> 4 (floor would give 3).
    assert make_layer("kernel_size: 3 stride: 2").setup([(1, 1, 8, 8)]) == [(1, 1, 4, 4)]
    assert make_layer("kernel_size: 3 stride: 2 round_mode: FLOOR").setup([(1, 1, 8, 8)]) == [(1, 1, 3, 3)]


# --- against the port of Caffe's loops ------------------------------------------------------------------------

CONFIGS = [
    ((3, 3), (2, 2), (0, 0), "CEIL"), ((3, 3), (2, 2), (1, 1), "CEIL"), ((2, 2), (2, 2), (1, 1), "CEIL"),
    ((3, 2), (1, 2), (1, 0), "CEIL"), ((3, 3), (2, 2), (1, 1), "FLOOR"), ((4, 3), (3, 2), (2, 1), "CEIL"),
    ((3, 3), (2, 2), (2, 2), "CEIL"), ((1, 1), (3, 3), (0, 0), "CEIL"), ((2, 3), (3, 1), (0, 2), "FLOOR"),
    ((5, 5), (1, 1), (0, 0), "CEIL"),
]


@pytest.mark.parametrize("method", ["MAX", "AVE"])
@pytest.mark.parametrize("kernel, stride, pad, round_mode", CONFIGS)
def test_matches_caffe_loops(method, kernel, stride, pad, round_mode):
    rng = np.random.RandomState(sum(kernel) * 7 + sum(stride) * 3 + sum(pad))
    # Values on a coarse grid, so that windows hold ties.
    x = (rng.randint(-4, 5, size=(2, 2, 7, 8)) * 0.5).astype(np.float32)
    tops = ("pool", "mask") if method == "MAX" else ("pool",)
    layer = make_layer(params_text(method, kernel, stride, pad, round_mode), tops=tops)
    shapes = layer.setup([x.shape])
    top_diff = rng.standard_normal(shapes[0]).astype(np.float32)
    top, mask, diff = caffe_pooling(x.astype(np.float64), top_diff.astype(np.float64), method, kernel, stride, pad,
                                    round_mode)
    assert shapes[0] == top.shape
    xt = torch.tensor(x, requires_grad=True)
    outputs = layer(xt)
    torch.testing.assert_close(outputs[0].double(), torch.from_numpy(top), rtol=1e-6, atol=1e-6)
    if method == "MAX":
        assert torch.equal(outputs[1], torch.from_numpy(mask).float())
        assert not outputs[1].requires_grad
    (grad,) = torch.autograd.grad((outputs[0] * torch.from_numpy(top_diff)).sum(), xt)
    torch.testing.assert_close(grad.double(), torch.from_numpy(diff), rtol=1e-6, atol=1e-6)


def test_max_ties_go_to_the_first_in_window_order():
    layer = make_layer("kernel_size: 2 stride: 1", tops=("pool", "mask"))
    layer.setup([(1, 1, 3, 3)])
    x = torch.tensor([[[[1.0, 3.0, 3.0],
                        [3.0, 3.0, 0.0],
                        [2.0, 2.0, 2.0]]]], requires_grad=True)
    top, mask = layer(x)
    assert top.tolist() == [[[[3.0, 3.0], [3.0, 3.0]]]]
    # Window (0,0) holds 3 at (0,1), (1,0), (1,1): the first in row-major order, (0,1), wins; window (0,1):
    # (0,1) again; window (1,0): (1,0); window (1,1): (1,1).
    assert mask.tolist() == [[[[1.0, 1.0], [3.0, 4.0]]]]
    (grad,) = torch.autograd.grad(top.sum(), x)
    assert grad.tolist() == [[[[0.0, 2.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 0.0]]]]


def test_max_padding_never_wins():
    layer = make_layer("kernel_size: 3 stride: 2 pad: 1")
    layer.setup([(1, 1, 3, 3)])
    x = -torch.arange(1.0, 10.0).reshape(1, 1, 3, 3)   # all negative: a zero padding would win
    (top,) = layer(x)
    assert top.tolist() == [[[[-1.0, -2.0], [-4.0, -5.0]]]]


def test_max_window_past_the_input_is_minus_flt_max():
    # 5 columns, k1 s3, no padding: windows at 0, 3, 6; the last one holds no input cell.
    layer = make_layer("kernel_size: 1 stride: 3", tops=("pool", "mask"))
    assert layer.setup([(1, 1, 1, 5)]) == [(1, 1, 1, 3)] * 2
    x = torch.arange(5.0).reshape(1, 1, 1, 5).requires_grad_()
    top, mask = layer(x)
    assert top.tolist() == [[[[0.0, 3.0, -FLT_MAX]]]] and mask.tolist() == [[[[0.0, 3.0, -1.0]]]]
    (grad,) = torch.autograd.grad(top.sum(), x)
    assert grad.tolist() == [[[[1.0, 0.0, 0.0, 1.0, 0.0]]]]


def test_ave_divisor_hand_computed():
    # 4x4 ones, k3 s2 p1: ceil((4+2-3)/2)+1 = 3 windows per axis starting at -1, 1, 3 (no clipping: 4 < 5).
    # Divisors per axis: min(-1+3, 5)+1 = 3, min(1+3, 5)-1 = 3, min(3+3, 5)-3 = 2 (the row at 4 is padding and
    # counts, the row at 5 lies beyond the padding and does not). Real cells per axis: 2, 3, 1.
    layer = make_layer("pool: AVE kernel_size: 3 stride: 2 pad: 1")
    assert layer.setup([(1, 1, 4, 4)]) == [(1, 1, 3, 3)]
    (top,) = layer(torch.ones(1, 1, 4, 4))
    expected = torch.tensor([[2 * 2 / 9, 2 * 3 / 9, 2 * 1 / 6],
                             [3 * 2 / 9, 3 * 3 / 9, 3 * 1 / 6],
                             [1 * 2 / 6, 1 * 3 / 6, 1 * 1 / 4]])
    torch.testing.assert_close(top[0, 0], expected)
    # The gradient: each top's diff / its divisor, spread over the real cells of its window.
    x = torch.ones(1, 1, 4, 4, requires_grad=True)
    (grad,) = torch.autograd.grad(layer(x)[0][0, 0, 2, 2], x)
    assert grad[0, 0, 3, 3] == 0.25 and grad.sum() == 0.25


def test_global_pooling():
    x = torch.randn(2, 3, 5, 7)
    layer = make_layer("pool: AVE global_pooling: true")
    assert layer.setup([x.shape]) == [(2, 3, 1, 1)]
    torch.testing.assert_close(layer(x)[0], x.mean(dim=(2, 3), keepdim=True))
    layer = make_layer("global_pooling: true")
    layer.setup([x.shape])
    torch.testing.assert_close(layer(x)[0], x.amax(dim=(2, 3), keepdim=True))
    assert layer.top_shapes([(1, 3, 9, 2)]) == [(1, 3, 1, 1)]
    torch.testing.assert_close(layer(x[:1, :, :3])[0], x[:1, :, :3].amax(dim=(2, 3), keepdim=True))


def test_hw_forms():
    layer = make_layer("kernel_h: 3 kernel_w: 2 stride_h: 2 stride_w: 1 pad_h: 1 pad_w: 0")
    assert layer.setup([(1, 1, 7, 6)]) == [(1, 1, 4, 5)]
    assert (layer.kernel, layer.stride, layer.pad) == ((3, 2), (2, 1), (1, 0))


# --- located errors -------------------------------------------------------------------------------------------


def setup_error(body: str, shape=(1, 2, 6, 6), tops=("pool",), bottoms=("data",)) -> LayerError:
    layer = make_layer(body, tops=tops, bottoms=bottoms)
    with pytest.raises(LayerError) as info:
        layer.setup([shape] * len(bottoms))
    return info.value


@pytest.mark.parametrize("body, line, words", [
    ("kernel_size: 2\n    pad: 2", 4, "pad 2 must be smaller than the kernel 2"),
    ("kernel_size: 3 pad_w: 1\n    pad_h: 3", 4, "pad 3 must be smaller"),
    ("pool: AVE\n    pad: 1", 2, "no filter size"),
    ("stride: 2\n    kernel_h: 2", 4, "both kernel_h and kernel_w"),
    ("kernel_size: 2\n    kernel_h: 2 kernel_w: 3", 4, "not both"),
    ("kernel_size: 3\n    pad_h: 1", 4, "pad is pad OR pad_h and pad_w"),
    ("kernel_size: 3 pad: 1\n    pad_h: 1 pad_w: 1", 4, "pad is pad OR"),
    ("kernel_size: 3\n    stride_w: 1", 4, "stride is stride OR"),
    ("kernel_size: 3\n    stride: 0", 4, "stride must be nonzero"),
    ("\n    kernel_size: 0", 4, "cannot be zero"),
    ("global_pooling: true\n    kernel_size: 3", 4, "cannot be specified"),
    ("global_pooling: true\n    stride: 2", 4, "only pad = 0 and stride = 1"),
    ("kernel_size: 2\n    pool: STOCHASTIC", 4, "STOCHASTIC is not supported"),
])
def test_parameter_rules(body, line, words):
    error = setup_error(body)
    assert str(error).startswith(f"net.prototxt:{line}:") and "layer 'pool' (Pooling)" in str(error)
    assert error.location.line == line, str(error)
    assert words in error.reason


def test_unknown_field():
    with pytest.raises(SchemaError) as info:
        make_layer("kernel_size: 2\n    kernel_sise: 3")
    assert str(info.value).startswith("net.prototxt:4:5: PoolingParameter has no field 'kernel_sise'")


def test_wrong_numbers_of_bottoms_tops_and_axes():
    assert "exactly 1 bottom" in setup_error("kernel_size: 2", bottoms=("a", "b")).reason
    assert "at most 2 top" in setup_error("kernel_size: 2", tops=("a", "b", "c")).reason
    assert "at most 1 top blob with pool: AVE" in setup_error("pool: AVE kernel_size: 2", tops=("a", "b")).reason
    assert "4 axes" in setup_error("kernel_size: 2", shape=(2, 6, 6)).reason
    assert "no output" in setup_error("kernel_size: 4 stride: 1", shape=(1, 1, 2, 2)).reason


# --- gradients ------------------------------------------------------------------------------------------------


def distinct(shape, seed=3):
    """Distinct values 0.1 apart, shuffled: no ties and no kinks within the finite-difference steps."""
    count = math.prod(shape)
    return (torch.randperm(count, generator=torch.Generator().manual_seed(seed)).double() * 0.1).reshape(shape)


@pytest.mark.parametrize("method", ["MAX", "AVE"])
@pytest.mark.parametrize("kernel, stride, pad, round_mode", [CONFIGS[1], CONFIGS[5], CONFIGS[8]])
def test_gradcheck_float64(method, kernel, stride, pad, round_mode):
    layer = make_layer(params_text(method, kernel, stride, pad, round_mode))
    layer.setup([(2, 2, 6, 5)])
    x = distinct((2, 2, 6, 5)).requires_grad_()
    assert torch.autograd.gradcheck(lambda x: layer(x)[0], (x,), eps=1e-4)
    # Caffe's test_pooling_layer.cpp uses GradientChecker(1e-4, 1e-2).
    result = GradientChecker(1e-4, 1e-2).check_gradient(lambda b: layer(*b), [x.detach()])
    assert result.num_checked == x.numel()


@pytest.mark.parametrize("method", ["MAX", "AVE"])
def test_caffe_gradient_checker_exhaustive(method):
    # As Caffe's TestGradientMax / TestGradientAve: every top element's objective, padded and ceil-rounded.
    layer = make_layer(params_text(method, (3, 2), (2, 2), (1, 1)), tops=("pool", "mask") if method == "MAX"
                       else ("pool",))
    layer.setup([(1, 2, 4, 5)])
    x = distinct((1, 2, 4, 5), seed=11)
    result = GradientChecker(1e-4, 1e-2).check_gradient_exhaustive(lambda b: layer(*b)[:1], [x])
    assert result.num_objectives == 2 * 3 * 3 and result.num_checked == x.numel() * result.num_objectives


def test_tie_rule_agrees_with_the_caffe_loops():
    """A tie between (0,1) and (1,0): Caffe's loops give the gradient to (0,1), the first in row-major order,
    and so does the layer."""
    x = np.array([[[[1.0, 2.0], [2.0, 0.0]]]])
    _, _, diff = caffe_pooling(x, np.ones((1, 1, 1, 1)), "MAX", (2, 2), (1, 1), (0, 0))
    assert diff.tolist() == [[[[0.0, 1.0], [0.0, 0.0]]]]
    layer = make_layer("kernel_size: 2")
    layer.setup([(1, 1, 2, 2)])
    xt = torch.tensor(x, requires_grad=True)
    (grad,) = torch.autograd.grad(layer(xt)[0].sum(), xt)
    assert grad.tolist() == diff.tolist()
