"""Disparity warp: the C++ operator against the reference and hand-computed
values, numerical gradients away from the interpolation kinks, PyTorch's
operator checks and argument errors."""
from __future__ import annotations

import re

import pytest
import torch
from torch.autograd.gradcheck import GradcheckError

import msfnet_caffe.ops as ops
from msfnet_caffe.testing import GradientChecker

OP = torch.ops.msfnet_caffe.disparity_warp
BACKWARD_OP = torch.ops.msfnet_caffe.disparity_warp_backward


def away_from_kinks(shape, dtype, generator, low=-2.0, high=8.0, margin=0.05):
    """Disparities whose x - d avoids integers (where the interpolation's
    slope jumps) and the image borders 0 and W by `margin`, so that finite
    differences see one linear piece."""
    d = torch.rand(shape, dtype=dtype, generator=generator) * (high - low) + low
    frac = d - torch.floor(d)
    d = torch.floor(d) + margin + frac * (1 - 2 * margin)
    return d


def test_hand_computed_values():
    f = torch.tensor([10.0, 20.0, 30.0, 40.0]).view(1, 1, 1, 4)
    d = torch.tensor([0.0, 1.0, 0.25, 3.5]).view(1, 1, 1, 4)
    out, valid = ops.disparity_warp(f, d)
    # x2 = x - d = 0, 0, 1.75, -0.5 -> F[0], F[0], 0.25 F[1] + 0.75 F[2], invalid.
    assert out.view(4).tolist() == [10.0, 10.0, 27.5, 0.0]
    assert valid.view(4).tolist() == [1.0, 1.0, 1.0, 0.0]
    # x2 in [W - 1, W) is valid and uses R = min(L + 1, W - 1) = L: x = 3 with
    # d = -0.5 samples F[3]; d = -1 puts x2 = W outside; NaN is invalid.
    d = torch.tensor([-0.5, -2.0, float("nan"), -0.5]).view(1, 1, 1, 4)
    out, valid = ops.disparity_warp(f, d)
    assert out.view(4).tolist() == [15.0, 40.0, 0.0, 40.0]
    assert valid.view(4).tolist() == [1.0, 1.0, 0.0, 1.0]
    d = torch.tensor([0.0, 0.0, 0.0, -1.0]).view(1, 1, 1, 4)
    out, valid = ops.disparity_warp(f, d)
    assert out.view(4).tolist() == [10.0, 20.0, 30.0, 0.0]
    assert valid.view(4).tolist() == [1.0, 1.0, 1.0, 0.0]


def test_gradient_formula_by_hand():
    f = torch.tensor([10.0, 20.0, 30.0, 40.0], requires_grad=True)
    d = torch.tensor([0.0, 0.0, 0.25, 9.0], requires_grad=True)
    out, _ = ops.disparity_warp(f.view(1, 1, 1, 4), d.view(1, 1, 1, 4))
    out.sum().backward()
    # x = 2 samples x2 = 1.75: 0.25 to F[1], 0.75 to F[2]; x = 3 is invalid.
    assert f.grad.tolist() == [1.0, 1.25, 0.75, 0.0]
    # d gets -(F[R] - F[L]): -(20 - 10), -(30 - 20), -(30 - 20), 0.
    assert d.grad.tolist() == [-10.0, -10.0, -10.0, 0.0]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("shape", [(1, 1, 1, 5), (2, 3, 5, 17), (3, 8, 4, 33)])
def test_forward_backward_match_reference(shape, dtype, isa, generator):
    n, c, h, w = shape
    f = torch.randn(shape, dtype=dtype, generator=generator)
    d = torch.rand((n, 1, h, w), dtype=dtype, generator=generator) * (w + 4) - 2  # some invalid on both sides
    d[..., 0] = 0.0  # integer positions too
    out, valid = OP(f, d)
    ref_out, ref_valid = ops.disparity_warp_reference(f, d)
    tol = dict(rtol=1e-6, atol=1e-6) if dtype == torch.float32 else dict(rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(out, ref_out, **tol)
    assert torch.equal(valid, ref_valid)
    assert valid.dtype == dtype and valid.shape == (n, 1, h, w)

    grad = torch.randn(shape, dtype=dtype, generator=generator)
    a, b = f.clone().requires_grad_(), d.clone().requires_grad_()
    expected = torch.autograd.grad(ops.disparity_warp_reference(a, b)[0], (a, b), grad)
    for got, want in zip(BACKWARD_OP(grad, f, d), expected):
        torch.testing.assert_close(got, want, **tol)
    for got, want in zip(ops.disparity_warp_backward_reference(grad, f, d), expected):
        torch.testing.assert_close(got, want, **tol)


def test_gradcheck_cpp_and_reference(generator):
    f = torch.randn(2, 3, 4, 9, dtype=torch.float64, generator=generator, requires_grad=True)
    d = away_from_kinks((2, 1, 4, 9), torch.float64, generator).requires_grad_()
    assert torch.autograd.gradcheck(lambda a, b: OP(a, b)[0], (f, d))
    assert torch.autograd.gradcheck(lambda a, b: ops.disparity_warp_reference(a, b)[0], (f, d))


def test_caffe_gradient_checker(generator):
    # Caffe's stepsize 1e-2 stays inside one linear piece with the 0.05 margin.
    f = torch.randn(2, 2, 3, 7, generator=generator)
    d = away_from_kinks((2, 1, 3, 7), torch.float32, generator, low=-1.0, high=5.0)
    result = GradientChecker(stepsize=1e-2, threshold=1e-3).check_gradient(lambda b: OP(b[0], b[1])[0], [f, d])
    assert result.num_checked == f.numel() + d.numel()


class _NoDisparityGradient(torch.autograd.Function):
    """The C++ warp with the disparity gradient dropped: must be caught."""

    @staticmethod
    def forward(ctx, f, d):
        ctx.save_for_backward(f, d)
        return OP(f, d)[0]

    @staticmethod
    def backward(ctx, grad):
        grad_f, grad_d = BACKWARD_OP(grad, *ctx.saved_tensors)
        return grad_f, torch.zeros_like(grad_d)


def test_gradient_checks_catch_a_wrong_backward(generator):
    f = torch.randn(1, 2, 2, 6, dtype=torch.float64, generator=generator)
    d = away_from_kinks((1, 1, 2, 6), torch.float64, generator, low=0.0, high=3.0)
    with pytest.raises(AssertionError, match="bottom 1"):
        GradientChecker().check_gradient(lambda b: _NoDisparityGradient.apply(b[0], b[1]), [f.float(), d.float()])
    with pytest.raises(GradcheckError):
        torch.autograd.gradcheck(_NoDisparityGradient.apply, (f.requires_grad_(), d.requires_grad_()))


def test_valid_mask_is_not_differentiable(generator):
    f = torch.randn(1, 2, 2, 6, requires_grad=True, generator=generator)
    d = torch.rand(1, 1, 2, 6, requires_grad=True, generator=generator)
    out, valid = ops.disparity_warp(f, d)
    assert out.requires_grad and not valid.requires_grad


def test_opcheck(generator):
    f = torch.randn(2, 3, 4, 9, generator=generator)
    d = away_from_kinks((2, 1, 4, 9), torch.float32, generator)
    torch.library.opcheck(OP, (f.requires_grad_(), d.requires_grad_()))
    grad = torch.randn(2, 3, 4, 9, generator=generator)
    torch.library.opcheck(BACKWARD_OP, (grad, f.detach(), d.detach()))


def test_mixed_devices_raise():
    with pytest.raises(ValueError, match="disparity_warp: disparity is on device meta but feature is on device cpu"):
        OP(torch.zeros(1, 1, 1, 4), torch.zeros(1, 1, 1, 4, device="meta"))


def test_cuda_kernel_is_the_reference():
    for name in ("msfnet_caffe::disparity_warp", "msfnet_caffe::disparity_warp_backward"):
        assert torch._C._dispatch_has_kernel_for_dispatch_key(name, "CUDA")


def test_torch_compile(generator):
    f = torch.randn(2, 3, 4, 12, generator=generator)
    d = away_from_kinks((2, 1, 4, 12), torch.float32, generator)

    def error_map(feature_left, feature_right, disparity):
        warped, valid = ops.disparity_warp(feature_right, disparity)
        return ((feature_left - warped).abs() * valid).sum()

    compiled = torch.compile(error_map, backend="aot_eager", fullgraph=True)
    left = torch.randn(2, 3, 4, 12, generator=generator)
    args = [left, f.clone().requires_grad_(), d.clone().requires_grad_()]
    args_eager = [left, f.clone().requires_grad_(), d.clone().requires_grad_()]
    compiled(*args).backward()
    error_map(*args_eager).backward()
    torch.testing.assert_close(args[1].grad, args_eager[1].grad)
    torch.testing.assert_close(args[2].grad, args_eager[2].grad)


def test_same_bits_with_one_and_two_threads(threads, generator):
    f = torch.randn(2, 16, 24, 64, generator=generator)
    d = torch.rand(2, 1, 24, 64, generator=generator) * 30
    grad = torch.randn(2, 16, 24, 64, generator=generator)
    results = []
    for n in (1, 2):
        torch.set_num_threads(n)
        results.append(OP(f, d) + BACKWARD_OP(grad, f, d))
    for one, two in zip(*results):
        assert torch.equal(one, two)


def test_non_contiguous_and_channels_last(generator):
    f = torch.randn(2, 5, 6, 14, dtype=torch.float64, generator=generator)
    d = torch.rand(2, 1, 6, 14, dtype=torch.float64, generator=generator) * 8
    grad = torch.randn(2, 5, 6, 14, dtype=torch.float64, generator=generator)
    expected = OP(f, d) + BACKWARD_OP(grad, f, d)
    wide = torch.zeros(2, 1, 6, 28, dtype=torch.float64)
    wide[..., ::2] = d
    variants = [
        (f.contiguous(memory_format=torch.channels_last), d, grad.contiguous(memory_format=torch.channels_last)),
        (f.transpose(2, 3).contiguous().transpose(2, 3), wide[..., ::2],
         grad.transpose(0, 1).contiguous().transpose(0, 1)),
    ]
    for a, b, g in variants:
        for got, want in zip(OP(a, b) + BACKWARD_OP(g, a, b), expected):
            assert torch.equal(got, want)


def test_empty_batch():
    out, valid = ops.disparity_warp(torch.zeros(0, 2, 3, 4), torch.zeros(0, 1, 3, 4))
    assert out.shape == (0, 2, 3, 4) and valid.shape == (0, 1, 3, 4)


BAD_INPUTS = [
    ("rank", (2, 3, 8), (2, 1, 8), torch.float32, torch.float32, ValueError,
     r"feature must be a 4-D \(N, C, H, W\) tensor, got shape \[2, 3, 8\]"),
    ("disparity rank", (1, 2, 3, 8), (1, 3, 8), torch.float32, torch.float32, ValueError,
     r"disparity must be a 4-D \(N, C, H, W\) tensor, got shape \[1, 3, 8\]"),
    ("disparity channels", (1, 2, 3, 8), (1, 2, 3, 8), torch.float32, torch.float32, ValueError,
     r"disparity must have shape \(N, 1, H, W\) = \[1, 1, 3, 8\] to match feature of shape \[1, 2, 3, 8\], "
     r"got \[1, 2, 3, 8\]"),
    ("disparity batch", (2, 2, 3, 8), (1, 1, 3, 8), torch.float32, torch.float32, ValueError,
     r"disparity must have shape \(N, 1, H, W\) = \[2, 1, 3, 8\]"),
    ("disparity width", (1, 2, 3, 8), (1, 1, 3, 7), torch.float32, torch.float32, ValueError,
     r"got \[1, 1, 3, 7\]"),
    ("mixed dtypes", (1, 2, 3, 8), (1, 1, 3, 8), torch.float64, torch.float32, TypeError,
     r"disparity has dtype (torch.float32|Float) but feature has dtype (torch.float64|Double)"),
    ("integer", (1, 2, 3, 8), (1, 1, 3, 8), torch.int64, torch.int64, TypeError,
     r"feature must be float32 or float64, got (torch.int64|Long)"),
]


@pytest.mark.parametrize("case", BAD_INPUTS, ids=[c[0] for c in BAD_INPUTS])
@pytest.mark.parametrize("path", ["cpu", "meta", "reference"])
def test_bad_inputs_raise_clear_errors(case, path):
    _, fs, ds, ft, dt, exception, pattern = case
    device = "meta" if path == "meta" else "cpu"
    f, d = torch.zeros(fs, dtype=ft, device=device), torch.zeros(ds, dtype=dt, device=device)
    call = ops.disparity_warp_reference if path == "reference" else OP
    with pytest.raises(exception, match="disparity_warp: .*" + pattern):
        call(f, d)


@pytest.mark.parametrize("path", ["cpu", "meta"])
def test_backward_rejects_wrong_grad_shape(path):
    f, d = torch.zeros(1, 2, 3, 8, device=path), torch.zeros(1, 1, 3, 8, device=path)
    expected = "grad_output must have feature's shape [1, 2, 3, 8], got [1, 1, 3, 8]"
    with pytest.raises(ValueError, match=re.escape(expected)):
        BACKWARD_OP(d, f, d)
