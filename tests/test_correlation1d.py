"""Correlation1D: the C++ operator against the pure-PyTorch reference and a
literal per-pixel transcription of Caffe's formula, numerical gradients,
PyTorch's operator checks and argument errors."""
from __future__ import annotations

import itertools
import math
import re

import pytest
import torch
from torch.autograd.gradcheck import GradcheckError

import msfnet_caffe.ops as ops
from msfnet_caffe.ops import Correlation1dGeometry, CorrelationType
from msfnet_caffe.testing import GradientChecker

OP = torch.ops.msfnet_caffe.correlation1d
BACKWARD_OP = torch.ops.msfnet_caffe.correlation1d_backward


def params(kernel_size=1, max_displacement=0, pad=0, stride_1=1, stride_2=1, single_direction=0,
           correlation_type=0, do_abs=False):
    """The operator's non-tensor arguments, in schema order."""
    return (kernel_size, max_displacement, pad, stride_1, stride_2, single_direction, int(correlation_type), do_abs)


def caffe_loops(f1, f2, kernel_size, max_displacement, pad, stride_1, stride_2, single_direction,
                correlation_type, do_abs):
    """Caffe's Correlation1D written out pixel by pixel, straight from the
    formula (slow; tiny inputs only): an independent check of the reference."""
    n_, c_, h, w = f1.shape
    k, d_max = kernel_size, max_displacement
    kr = (k - 1) // 2
    border = d_max + kr
    r = d_max // stride_2
    out_c = r + 1 if single_direction != 0 else 2 * r + 1
    shift = -r if single_direction == 0 else (0 if single_direction > 0 else -(r + 1))
    wp = w + 2 * pad
    out_w = math.ceil((wp - 2 * border) / stride_1)
    out_h = math.ceil((h - 2 * kr) / stride_1)

    def padded(f, n, ch, y, x):
        if not 0 <= x < wp:
            return None  # outside the padded buffer
        x -= pad
        return float(f[n, ch, y, x]) if 0 <= x < w else 0.0

    out = torch.zeros(n_, out_c, out_h, out_w, dtype=torch.float64)
    for n, c, y, x in itertools.product(range(n_), range(out_c), range(out_h), range(out_w)):
        x1, y1 = x * stride_1 + d_max, y * stride_1
        s2o = (c + shift) * stride_2
        total = 0.0
        for j, i, ch in itertools.product(range(k), range(k), range(c_)):
            a = padded(f1, n, ch, y1 + j, x1 + i)
            b = padded(f2, n, ch, y1 + j, x1 + i + s2o)
            if b is None:
                continue
            total += abs(a - b) if correlation_type == CorrelationType.SUBTRACT else a * b
        value = total / (k * k * c_)
        out[n, c, y, x] = abs(value) if do_abs else value
    return out


# (input shape, params) covering every parameter: kernel sizes 1/3/5, both
# strides, pad != D, all three single_direction values, both types, do_abs.
CONFIGS = [
    ((2, 3, 5, 11), params(1, 3, 3)),
    ((2, 4, 6, 13), params(1, 4, 2, 1, 1, 0)),
    ((1, 5, 7, 17), params(3, 3, 4, 1, 1, 0)),
    ((2, 3, 9, 19), params(5, 2, 3, 2, 1, 0)),
    ((2, 2, 6, 15), params(1, 4, 4, 1, 2, 0)),
    ((2, 3, 7, 16), params(3, 4, 1, 2, 2, 1)),
    ((1, 4, 5, 14), params(1, 5, 5, 1, 2, -1)),
    ((2, 3, 5, 12), params(1, 3, 0, 1, 1, -1)),
    ((2, 3, 8, 21), params(3, 6, 6, 1, 3, -1, 0, True)),
    ((2, 4, 5, 13), params(1, 3, 3, 1, 1, 0, 1)),
    ((1, 3, 7, 18), params(3, 4, 2, 2, 2, 1, 1)),
    ((2, 2, 6, 15), params(1, 4, 2, 1, 3, -1, 1, True)),
    ((2, 5, 9, 23), params(5, 2, 4, 1, 1, -1, 1)),
    ((2, 17, 4, 40), params(1, 9, 9, 1, 1, 0)),  # C not a multiple of the tiles
]


def ids(config):
    shape, p = config
    return "x".join(map(str, shape)) + "-k{}D{}P{}s{}s{}sd{}t{}abs{}".format(*p)


def random_inputs(shape, dtype, generator):
    f1 = torch.randn(shape, dtype=dtype, generator=generator)
    f2 = torch.randn(shape, dtype=dtype, generator=generator)
    return f1, f2


@pytest.mark.parametrize("config", CONFIGS[:-1], ids=ids)
def test_reference_matches_caffe_formula(config, generator):
    shape, p = config
    shape = (1, 2) + shape[2:]
    f1, f2 = random_inputs(shape, torch.float64, generator)
    expected = caffe_loops(f1, f2, *p)
    torch.testing.assert_close(ops.correlation1d_reference(f1, f2, *p), expected, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("config", CONFIGS, ids=ids)
def test_forward_backward_match_reference(config, dtype, isa, generator):
    shape, p = config
    f1, f2 = random_inputs(shape, dtype, generator)
    tol = dict(rtol=1e-4, atol=1e-5) if dtype == torch.float32 else dict(rtol=1e-10, atol=1e-12)
    out = OP(f1, f2, *p)
    expected = ops.correlation1d_reference(f1, f2, *p)
    assert out.shape == expected.shape == Correlation1dGeometry.of(f1, f2, *p).output_shape
    torch.testing.assert_close(out, expected, **tol)

    grad = torch.randn(out.shape, dtype=dtype, generator=generator)
    a, b = f1.clone().requires_grad_(), f2.clone().requires_grad_()
    expected_grads = torch.autograd.grad(ops.correlation1d_reference(a, b, *p), (a, b), grad)
    for got, want in zip(BACKWARD_OP(grad, f1, f2, *p), expected_grads):
        torch.testing.assert_close(got, want, **tol)
    for got, want in zip(ops.correlation1d_backward_reference(grad, f1, f2, *p), expected_grads):
        torch.testing.assert_close(got, want, **tol)


def test_hand_computed_values():
    # N = C = H = 1, W = 3, D = 1, pad 1: out[c, 0, x] = f1[x] * f2[x + c - 1].
    f1 = torch.tensor([1.0, 2.0, 3.0]).view(1, 1, 1, 3)
    f2 = torch.tensor([4.0, 5.0, 6.0]).view(1, 1, 1, 3)
    out = ops.correlation1d(f1, f2, max_displacement=1, pad=1)
    expected = torch.tensor([[0.0, 8.0, 15.0],    # d = -1: f2 at x - 1
                             [4.0, 10.0, 18.0],   # d =  0
                             [5.0, 12.0, 0.0]])   # d = +1: f2 at x + 1
    torch.testing.assert_close(out.view(3, 3), expected)
    # SUBTRACT reads the zero padding like any value: |1 - 0| at d = -1, x = 0.
    out = ops.correlation1d(f1, f2, max_displacement=1, pad=1, correlation_type="SUBTRACT")
    expected = torch.tensor([[1.0, 2.0, 2.0], [3.0, 3.0, 3.0], [4.0, 4.0, 3.0]])
    torch.testing.assert_close(out.view(3, 3), expected)
    # Two channels are averaged: (1*4 + 2*(-1)) / 2 at d = 0.
    f1 = torch.tensor([1.0, 2.0]).view(1, 2, 1, 1)
    f2 = torch.tensor([4.0, -1.0]).view(1, 2, 1, 1)
    torch.testing.assert_close(ops.correlation1d(f1, f2, max_displacement=0).view(()), torch.tensor(1.0))
    # do_abs: |(1*(-4) + 2*1) / 2| = 1.
    torch.testing.assert_close(ops.correlation1d(f1, -f2, max_displacement=0, do_abs=True).view(()),
                               torch.tensor(1.0))


def test_kernel_size_three_hand_sum():
    # 3 x 3 patch, D = 0, C = 1: the mean over the patch of f1 * f2.
    f1 = torch.arange(9.0).view(1, 1, 3, 3)
    f2 = torch.full((1, 1, 3, 3), 2.0)
    out = ops.correlation1d(f1, f2, max_displacement=0, kernel_size=3)
    assert out.shape == (1, 1, 1, 1)
    assert out.item() == pytest.approx(2.0 * 36.0 / 9.0)


def test_single_direction_channels():
    # D = 2, s2 = 1: single_direction +1 gives displacements 0, 1, 2; -1 gives
    # Caffe's literal -3, -2, -1 (it skips 0 and reaches past D).
    f1 = torch.zeros(1, 1, 1, 9)
    f1[..., 4] = 1.0
    f2 = torch.arange(1.0, 10.0).view(1, 1, 1, 9)
    common = dict(max_displacement=2, pad=2)
    plus = ops.correlation1d(f1, f2, single_direction=1, **common)
    minus = ops.correlation1d(f1, f2, single_direction=-1, **common)
    both = ops.correlation1d(f1, f2, **common)
    assert plus.shape[1] == minus.shape[1] == 3 and both.shape[1] == 5
    # Output x of input x = 4 is x = 4 (pad = D); f2[4 + d] = 5 + d.
    assert plus[0, :, 0, 4].tolist() == [5.0, 6.0, 7.0]
    assert minus[0, :, 0, 4].tolist() == [2.0, 3.0, 4.0]
    assert both[0, :, 0, 4].tolist() == [3.0, 4.0, 5.0, 6.0, 7.0]


def test_reads_outside_padded_row_contribute_nothing():
    # single_direction -1 with D = 2, pad = 0: displacement -3 at output x = 0
    # reads f2 at padded x = 2 - 3 = -1, outside the buffer: the term is 0 for
    # SUBTRACT too (not |f1 - 0|).
    f1 = torch.full((1, 1, 1, 6), 2.0)
    f2 = torch.full((1, 1, 1, 6), 5.0)
    for kind, inside in ((CorrelationType.MULTIPLY, 10.0), (CorrelationType.SUBTRACT, 3.0)):
        out = ops.correlation1d(f1, f2, max_displacement=2, single_direction=-1, correlation_type=kind)
        ref = ops.correlation1d_reference(f1, f2, 1, 2, 0, 1, 1, -1, kind, False)
        assert out[0, 0, 0].tolist() == [0.0, inside]  # d = -3 at x = 0 (outside), 1
        torch.testing.assert_close(out, ref)


def test_dispnetc_and_msfnet_shapes():
    # DispNetC: pad 40, D 40 on 1/8-resolution features -> 81 channels.
    f = torch.randn(1, 4, 6, 96)
    assert ops.correlation1d(f, f, max_displacement=40, pad=40).shape == (1, 81, 6, 96)
    f = torch.randn(1, 16, 3, 50)
    assert ops.correlation1d(f, f, max_displacement=20, pad=20).shape == (1, 41, 3, 50)


CHECK_CONFIGS = [
    ((2, 3, 4, 9), params(1, 2, 2)),
    ((1, 2, 5, 10), params(3, 2, 1, 2, 1, 0)),
    ((1, 2, 4, 11), params(1, 3, 2, 1, 2, -1)),
    ((2, 2, 3, 9), params(1, 2, 3, 1, 1, 1, 1)),
    ((1, 2, 5, 10), params(3, 1, 2, 1, 1, 0, 1, True)),
]


@pytest.mark.parametrize("config", CHECK_CONFIGS, ids=ids)
def test_gradcheck_cpp_and_reference(config, generator):
    shape, p = config
    f1, f2 = random_inputs(shape, torch.float64, generator)
    f1.requires_grad_()
    f2.requires_grad_()
    assert torch.autograd.gradcheck(lambda a, b: OP(a, b, *p), (f1, f2))
    assert torch.autograd.gradcheck(lambda a, b: ops.correlation1d_reference(a, b, *p), (f1, f2))


@pytest.mark.parametrize("config", CHECK_CONFIGS[:3], ids=ids)
def test_caffe_gradient_checker(config, generator):
    # Caffe's own check (float32, stepsize 1e-2, threshold 1e-3) as the
    # DispNet fork's layer tests would run it.
    shape, p = config
    f1, f2 = random_inputs(shape, torch.float32, generator)
    result = GradientChecker(stepsize=1e-2, threshold=1e-3).check_gradient(lambda b: OP(b[0], b[1], *p), [f1, f2])
    assert result.num_checked == 2 * f1.numel()


class _SwappedGradients(torch.autograd.Function):
    """The C++ forward with a backward that swaps the two gradients: a bug the
    gradient checks must catch."""

    @staticmethod
    def forward(ctx, f1, f2):
        ctx.save_for_backward(f1, f2)
        return OP(f1, f2, *params(1, 2, 2))

    @staticmethod
    def backward(ctx, grad):
        grad_f1, grad_f2 = BACKWARD_OP(grad, *ctx.saved_tensors, *params(1, 2, 2))
        return grad_f2, grad_f1


def test_gradient_checks_catch_a_wrong_backward(generator):
    f1, f2 = random_inputs((1, 2, 3, 7), torch.float64, generator)
    with pytest.raises(AssertionError, match="bottom"):
        GradientChecker().check_gradient(lambda b: _SwappedGradients.apply(b[0], b[1]), [f1.float(), f2.float()])
    with pytest.raises(GradcheckError):
        torch.autograd.gradcheck(_SwappedGradients.apply, (f1.requires_grad_(), f2.requires_grad_()))


def test_opcheck(generator):
    for shape, p in CHECK_CONFIGS:
        f1, f2 = random_inputs(shape, torch.float32, generator)
        torch.library.opcheck(OP, (f1.requires_grad_(), f2.requires_grad_()) + p)
        grad = torch.randn(Correlation1dGeometry.of(f1, f2, *p).output_shape, generator=generator)
        torch.library.opcheck(BACKWARD_OP, (grad, f1.detach(), f2.detach()) + p)


def test_cuda_kernel_is_the_reference():
    for name in ("msfnet_caffe::correlation1d", "msfnet_caffe::correlation1d_backward"):
        assert torch._C._dispatch_has_kernel_for_dispatch_key(name, "CUDA")
        assert torch._C._dispatch_has_kernel_for_dispatch_key(name, "CPU")


def test_torch_compile(generator):
    f1, f2 = random_inputs((2, 3, 4, 12), torch.float32, generator)

    def cost(a, b):
        return ops.correlation1d(a, b, max_displacement=3, pad=3).relu().sum()

    compiled = torch.compile(cost, backend="aot_eager", fullgraph=True)
    a, b = f1.clone().requires_grad_(), f2.clone().requires_grad_()
    loss = compiled(a, b)
    loss.backward()
    a2, b2 = f1.clone().requires_grad_(), f2.clone().requires_grad_()
    cost(a2, b2).backward()
    torch.testing.assert_close(loss, cost(f1, f2))
    torch.testing.assert_close(a.grad, a2.grad)
    torch.testing.assert_close(b.grad, b2.grad)


def test_same_bits_with_one_and_two_threads(threads, generator):
    f1, f2 = random_inputs((2, 24, 9, 50), torch.float32, generator)
    p = params(3, 8, 6, 1, 1, 0)
    grad = torch.randn(Correlation1dGeometry.of(f1, f2, *p).output_shape, generator=generator)
    results = []
    for n in (1, 2):
        torch.set_num_threads(n)
        results.append((OP(f1, f2, *p),) + tuple(BACKWARD_OP(grad, f1, f2, *p)))
    for one, two in zip(*results):
        assert torch.equal(one, two)


def test_non_contiguous_and_channels_last(generator):
    f1, f2 = random_inputs((2, 5, 6, 14), torch.float64, generator)
    p = params(3, 3, 2, 1, 1, 0)
    expected = OP(f1, f2, *p)
    grad = torch.randn(expected.shape, dtype=torch.float64, generator=generator)
    expected_grads = BACKWARD_OP(grad, f1, f2, *p)
    variants = [
        (f1.contiguous(memory_format=torch.channels_last), f2.contiguous(memory_format=torch.channels_last)),
        (f1.transpose(2, 3).contiguous().transpose(2, 3), f2.transpose(0, 1).contiguous().transpose(0, 1)),
    ]
    wide = torch.zeros(2, 5, 6, 28, dtype=torch.float64)
    wide[..., ::2] = f1
    variants.append((wide[..., ::2], f2))
    for a, b in variants:
        torch.testing.assert_close(OP(a, b, *p), expected, rtol=0, atol=1e-14)
        g_nc = grad.transpose(2, 3).contiguous().transpose(2, 3)
        for got, want in zip(BACKWARD_OP(g_nc, a, b, *p), expected_grads):
            torch.testing.assert_close(got, want, rtol=0, atol=1e-14)


def test_empty_batch():
    f = torch.randn(0, 3, 4, 10)
    out = ops.correlation1d(f, f, max_displacement=2, pad=2)
    assert out.shape == (0, 5, 4, 10)
    grads = BACKWARD_OP(out, f, f, *params(1, 2, 2))
    assert all(g.shape == f.shape for g in grads)


def test_correlation_type_names():
    assert CorrelationType.parse("subtract") is CorrelationType.SUBTRACT
    assert CorrelationType.parse(0) is CorrelationType.MULTIPLY
    with pytest.raises(ValueError, match="correlation_type"):
        CorrelationType.parse("DIVIDE")
    with pytest.raises(TypeError, match="correlation_type"):
        CorrelationType.parse(1.0)


BAD_INPUTS = [
    # (description, f1 shape, f2 shape, f1 dtype, f2 dtype, params, exception, message pattern)
    ("rank", (2, 3, 8), (2, 3, 8), torch.float32, torch.float32, params(1, 1, 1), ValueError,
     r"f1 must be a 4-D \(N, C, H, W\) tensor, got shape \[2, 3, 8\]"),
    ("f2 rank", (1, 2, 3, 8), (2, 3, 8), torch.float32, torch.float32, params(1, 1, 1), ValueError,
     r"f2 must be a 4-D"),
    ("mismatch", (1, 2, 3, 8), (1, 2, 3, 9), torch.float32, torch.float32, params(1, 1, 1), ValueError,
     r"f1 and f2 must have the same shape, got f1 \[1, 2, 3, 8\] and f2 \[1, 2, 3, 9\]"),
    ("even kernel", (1, 2, 5, 8), (1, 2, 5, 8), torch.float32, torch.float32, params(2, 1, 1), ValueError,
     r"kernel_size must be odd and >= 1, got 2"),
    ("negative displacement", (1, 2, 3, 8), (1, 2, 3, 8), torch.float32, torch.float32, params(1, -1, 1),
     ValueError, r"max_displacement must be >= 0, got -1"),
    ("negative pad", (1, 2, 3, 8), (1, 2, 3, 8), torch.float32, torch.float32, params(1, 1, -2), ValueError,
     r"pad must be >= 0, got -2"),
    ("stride_1", (1, 2, 3, 8), (1, 2, 3, 8), torch.float32, torch.float32, params(1, 1, 1, 0), ValueError,
     r"stride_1 must be >= 1, got 0"),
    ("stride_2", (1, 2, 3, 8), (1, 2, 3, 8), torch.float32, torch.float32, params(1, 1, 1, 1, 0), ValueError,
     r"stride_2 must be >= 1, got 0"),
    ("direction", (1, 2, 3, 8), (1, 2, 3, 8), torch.float32, torch.float32, params(1, 1, 1, 1, 1, 2), ValueError,
     r"single_direction must be -1, 0 or 1, got 2"),
    ("type", (1, 2, 3, 8), (1, 2, 3, 8), torch.float32, torch.float32, params(1, 1, 1, 1, 1, 0, 2), ValueError,
     r"correlation_type must be 0 \(MULTIPLY\) or 1 \(SUBTRACT\), got 2"),
    ("mixed dtypes", (1, 2, 3, 8), (1, 2, 3, 8), torch.float32, torch.float64, params(1, 1, 1), TypeError,
     r"f2 has dtype torch.float64 but f1 has dtype torch.float32|f2 has dtype Double but f1 has dtype Float"),
    ("integer", (1, 2, 3, 8), (1, 2, 3, 8), torch.int32, torch.int32, params(1, 1, 1), TypeError,
     r"f1 must be float32 or float64, got (torch.int32|Int) \(shape \[1, 2, 3, 8\]\)"),
    ("empty width", (1, 2, 3, 8), (1, 2, 3, 8), torch.float32, torch.float32, params(1, 5, 1), ValueError,
     r"empty output: f1 of shape \[1, 2, 3, 8\] has padded width W \+ 2\*pad = 10, which must exceed "
     r"2\*\(max_displacement \+ \(kernel_size - 1\)/2\) = 10"),
    ("empty height", (1, 2, 2, 8), (1, 2, 2, 8), torch.float32, torch.float32, params(3, 1, 1), ValueError,
     r"empty output: f1 of shape \[1, 2, 2, 8\] has height 2, which must exceed kernel_size - 1 = 2"),
    ("no channels", (1, 0, 3, 8), (1, 0, 3, 8), torch.float32, torch.float32, params(1, 1, 1), ValueError,
     r"at least one channel"),
]


def make_bad(case, device):
    _, s1, s2, t1, t2, p, _, _ = case
    return torch.zeros(s1, dtype=t1, device=device), torch.zeros(s2, dtype=t2, device=device), p


@pytest.mark.parametrize("case", BAD_INPUTS, ids=[c[0] for c in BAD_INPUTS])
@pytest.mark.parametrize("path", ["cpu", "meta", "reference"])
def test_bad_inputs_raise_clear_errors(case, path):
    f1, f2, p = make_bad(case, "meta" if path == "meta" else "cpu")
    exception, pattern = case[6], case[7]
    call = ops.correlation1d_reference if path == "reference" else OP
    with pytest.raises(exception, match=pattern) as info:
        call(f1, f2, *p)
    assert str(info.value).startswith("correlation1d: ") or "correlation1d: " in str(info.value)


@pytest.mark.parametrize("path", ["cpu", "meta"])
def test_backward_rejects_wrong_grad_shape(path):
    f = torch.zeros(1, 2, 3, 8, device=path)
    grad = torch.zeros(1, 3, 3, 8, device=path)
    with pytest.raises(ValueError, match=re.escape("grad_output must have the output's shape [1, 5, 3, 8], "
                                                   "got [1, 3, 3, 8]")):
        BACKWARD_OP(grad, f, f, *params(1, 2, 2))


def test_mixed_devices_raise():
    with pytest.raises(ValueError, match="correlation1d: f2 is on device meta but f1 is on device cpu"):
        OP(torch.zeros(1, 1, 1, 4), torch.zeros(1, 1, 1, 4, device="meta"), *params(1, 1, 1))


def test_wrapper_checks_argument_types():
    f = torch.zeros(1, 1, 2, 6)
    with pytest.raises(TypeError, match="correlation1d: max_displacement must be an int, got 1.5"):
        ops.correlation1d(f, f, max_displacement=1.5)
    with pytest.raises(TypeError, match="correlation1d: stride_2 must be an int, got True"):
        ops.correlation1d(f, f, max_displacement=1, stride_2=True)
    with pytest.raises(TypeError, match="correlation_type"):
        ops.correlation1d(f, f, max_displacement=1, correlation_type=None)



@pytest.mark.parametrize("field, value, exception, pattern", [
    ("kernel_size", 2, ValueError, "kernel_size must be odd and >= 1, got 2"),
    ("max_displacement", 1.5, TypeError, "max_displacement must be an int, got 1.5"),
    ("pad", -1, ValueError, "pad must be >= 0, got -1"),
    ("stride_1", 0, ValueError, "stride_1 must be >= 1, got 0"),
    ("stride_2", True, TypeError, "stride_2 must be an int, got True"),
    ("single_direction", 2, ValueError, "single_direction must be -1, 0 or 1, got 2"),
    ("correlation_type", "DIVIDE", ValueError, "correlation_type must be one of"),
    ("correlation_type", None, TypeError, "correlation_type must be a CorrelationType, int or str"),
    ("do_abs", 1, TypeError, "do_abs must be a bool, got 1"),
])
def test_params_record_checks_once_and_names_the_field(field, value, exception, pattern):
    with pytest.raises(exception, match="^correlation1d: " + re.escape(pattern)) as info:
        ops.Correlation1DParams(**{field: value})
    assert info.value.field == field
    # The operator's Python paths raise the record's error.
    f = torch.zeros(1, 1, 3, 9)
    with pytest.raises(ops.Correlation1DParamError, match=re.escape(pattern)):
        ops.correlation1d(f, f, **{"max_displacement": 1, field: value})


def test_params_record_is_the_schema_arguments():
    p = ops.Correlation1DParams(3, 4, 4, 1, 2, -1, "subtract", True)
    assert p.correlation_type is CorrelationType.SUBTRACT
    assert p.schema_args() == (3, 4, 4, 1, 2, -1, 1, True)
    assert ops.Correlation1DParams(*p.schema_args()) == p and ops.Correlation1DParams.of(p) is p
    with pytest.raises(AttributeError):
        p.pad = 0  # frozen
    f = torch.randn(1, 2, 5, 16, dtype=torch.float64)
    torch.testing.assert_close(ops.correlation1d_with(f, f, p), ops.correlation1d_reference(f, f, p))
    assert Correlation1dGeometry.of(f, f, p).params is p


def test_single_direction_minus_one_counts_zero_where_the_fork_reads_the_row_before():
    # A documented difference: at the outermost displacement -(R + 1) s2 the window leaves the padded row when
    # pad < (R + 1) s2 - D. The fork's flat index then reads the previous row's last padded column (before the
    # buffer for row 0 of item 0: undefined); the operator counts 0. k 1, D 1, W 4, MULTIPLY, pad 0.
    g = torch.Generator().manual_seed(4)
    f1, f2 = torch.randn(1, 1, 2, 4, generator=g), torch.randn(1, 1, 2, 4, generator=g)
    out = ops.correlation1d(f1, f2, max_displacement=1, single_direction=-1)
    assert out.shape == (1, 2, 2, 2)  # channels: displacements -2 and -1
    assert out[0, 0, 1, 0].item() == 0.0  # the fork: f1[1, 1] * f2[0, 3]
    assert out[0, 0, 1, 1].item() == pytest.approx((f1[0, 0, 1, 2] * f2[0, 0, 1, 0]).item())  # inside: as the fork
    assert out[0, 1, 1, 0].item() == pytest.approx((f1[0, 0, 1, 1] * f2[0, 0, 1, 0]).item())
