"""The few-output 2-D convolution operator (csrc/few_output_conv.cpp) against torch.nn.functional.conv2d, its
reference: values, gradients, gradcheck, opcheck, every kernel variant, threads, layouts and bad arguments."""
from __future__ import annotations

import re

import pytest
import torch
import torch.nn.functional as F
from torch.autograd.gradcheck import GradcheckError

import msfnet_caffe.ops as ops
from msfnet_caffe.ops.few_output_conv import few_output_conv2d_backward_reference, few_output_conv2d_reference
from msfnet_caffe.testing import GradientChecker

OP = torch.ops.msfnet_caffe.few_output_conv2d
BACKWARD_OP = torch.ops.msfnet_caffe.few_output_conv2d_backward

# (N, C, H, W, C_out, kH, kW, pad (h, w), dilation (h, w)): MSFNet's 3 x 3 predictions, widths that are not a
# multiple of any vector width, asymmetric and over-wide padding, dilation, 1 x 1 and even kernels, one pixel.
GEOMETRIES = [
    (2, 5, 7, 9, 1, 3, 3, (1, 1), (1, 1)),
    (1, 3, 4, 33, 2, 3, 5, (0, 2), (1, 2)),
    (2, 4, 5, 6, 3, 2, 2, (3, 0), (2, 1)),
    (1, 2, 3, 3, 1, 1, 1, (0, 0), (1, 1)),
    (1, 6, 9, 17, 4, 7, 7, (3, 3), (1, 1)),
    (1, 3, 1, 1, 1, 3, 3, (1, 1), (1, 1)),
    (1, 2, 8, 70, 1, 4, 4, (2, 2), (2, 3)),
    (2, 40, 6, 21, 1, 3, 3, (1, 1), (1, 1)),
]


def case(geometry, dtype, generator, bias=True):
    n, c, h, w, c_out, kh, kw, padding, dilation = geometry
    x = torch.randn(n, c, h, w, dtype=dtype, generator=generator)
    weight = torch.randn(c_out, c, kh, kw, dtype=dtype, generator=generator)
    b = torch.randn(c_out, dtype=dtype, generator=generator) if bias else None
    return x, weight, b, list(padding), list(dilation)


def tolerances(dtype):
    return {"rtol": 1e-12, "atol": 1e-12} if dtype == torch.float64 else {"rtol": 1e-5, "atol": 1e-5}


@pytest.mark.parametrize("geometry", GEOMETRIES, ids=str)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_forward_backward_match_conv2d(geometry, dtype, isa, generator):
    x, weight, bias, padding, dilation = case(geometry, dtype, generator)
    expected = F.conv2d(x, weight, bias, 1, padding, dilation)
    got = OP(x, weight, bias, padding, dilation)
    assert got.shape == expected.shape and got.is_contiguous()
    torch.testing.assert_close(got, expected, **tolerances(dtype))
    grad = torch.randn(expected.shape, dtype=dtype, generator=generator)
    xr, wr = x.clone().requires_grad_(), weight.clone().requires_grad_()
    want = torch.autograd.grad(F.conv2d(xr, wr, bias, 1, padding, dilation), (xr, wr), grad)
    for got_grad, want_grad in zip(BACKWARD_OP(grad, x, weight, padding, dilation), want):
        torch.testing.assert_close(got_grad, want_grad, **tolerances(dtype))


def test_hand_computed_values():
    # One 3-channel pixel row, a 1 x 2 kernel, pad 1 along x: out[x] = b + sum_c w[c,0] in[c,x-1] + w[c,1] in[c,x].
    x = torch.tensor([[[[1.0, 2.0]], [[3.0, 4.0]], [[5.0, 6.0]]]], dtype=torch.float64)
    weight = torch.tensor([[[[1.0, 10.0]], [[100.0, 1000.0]], [[0.5, 0.25]]]], dtype=torch.float64)
    out = OP(x, weight, torch.tensor([7.0], dtype=torch.float64), [0, 1], [1, 1])
    expected = [7 + 10 * 1 + 1000 * 3 + 0.25 * 5,
                7 + (1 * 1 + 100 * 3 + 0.5 * 5) + (10 * 2 + 1000 * 4 + 0.25 * 6),
                7 + 1 * 2 + 100 * 4 + 0.5 * 6]
    assert out.tolist() == [[[expected]]]


def test_gradcheck(generator):
    x, weight, bias, padding, dilation = case((2, 3, 5, 7, 2, 3, 3, (1, 2), (1, 2)), torch.float64, generator)
    inputs = (x.requires_grad_(), weight.requires_grad_(), bias.requires_grad_())
    assert torch.autograd.gradcheck(lambda a, b, c: ops.few_output_conv2d(a, b, c, padding, dilation), inputs)


class _ScaledInputGradient(torch.autograd.Function):
    """The operator with its input gradient off by 10 %: must be caught."""

    @staticmethod
    def forward(ctx, x, weight, bias, padding, dilation):
        ctx.save_for_backward(x, weight)
        ctx.padding, ctx.dilation = padding, dilation
        return OP(x, weight, bias, padding, dilation)

    @staticmethod
    def backward(ctx, grad):
        grad_input, grad_weight = BACKWARD_OP(grad, *ctx.saved_tensors, ctx.padding, ctx.dilation)
        return grad_input * 0.9, grad_weight, grad.sum(dim=(0, 2, 3)), None, None


def test_gradient_checks_catch_a_wrong_backward(generator):
    x, weight, bias, padding, dilation = case((1, 2, 4, 5, 1, 3, 3, (1, 1), (1, 1)), torch.float64, generator)
    with pytest.raises(AssertionError, match="bottom 0"):
        GradientChecker().check_gradient(
            lambda b: _ScaledInputGradient.apply(b[0], weight.float(), bias.float(), padding, dilation), [x.float()])
    with pytest.raises(GradcheckError):
        torch.autograd.gradcheck(lambda a: _ScaledInputGradient.apply(a, weight, bias, padding, dilation),
                                 (x.requires_grad_(),))


def test_caffe_gradient_checker(generator):
    # Caffe's test_convolution_layer.cpp setting: small weights (gaussian std 0.1), so the float32 objective's
    # rounding stays well under the threshold.
    x, weight, bias, padding, dilation = case((1, 3, 4, 6, 2, 3, 3, (1, 1), (1, 1)), torch.float32, generator)
    weight, bias = weight * 0.1, bias * 0.1
    result = GradientChecker(stepsize=1e-2, threshold=1e-3).check_gradient(
        lambda b: ops.few_output_conv2d(b[0], b[1], b[2], padding, dilation), [x, weight, bias])
    assert result.num_checked == x.numel() + weight.numel() + bias.numel()


def test_bias_is_optional_and_its_gradient_sums_the_output_gradient(generator):
    x, weight, bias, padding, dilation = case((2, 4, 5, 6, 2, 3, 3, (1, 1), (1, 1)), torch.float64, generator)
    torch.testing.assert_close(OP(x, weight, None, padding, dilation), F.conv2d(x, weight, None, 1, padding, dilation))
    b = bias.clone().requires_grad_()
    out = ops.few_output_conv2d(x, weight, b, padding, dilation)
    grad = torch.randn(out.shape, dtype=torch.float64, generator=generator)
    out.backward(grad)
    torch.testing.assert_close(b.grad, grad.sum(dim=(0, 2, 3)))


def test_opcheck(generator):
    for bias in (True, False):
        x, weight, b, padding, dilation = case((2, 3, 4, 9, 2, 3, 3, (1, 1), (1, 1)), torch.float32, generator, bias)
        args = (x.requires_grad_(), weight.requires_grad_(), b.requires_grad_() if bias else None, padding, dilation)
        torch.library.opcheck(OP, args)
    grad = torch.randn(2, 2, 4, 9, generator=generator)
    torch.library.opcheck(BACKWARD_OP, (grad, x.detach(), weight.detach(), padding, dilation))


def test_cuda_kernel_is_the_reference():
    for name in ("msfnet_caffe::few_output_conv2d", "msfnet_caffe::few_output_conv2d_backward"):
        assert torch._C._dispatch_has_kernel_for_dispatch_key(name, "CUDA")


def test_reference_is_conv2d_and_its_backward(generator):
    x, weight, bias, padding, dilation = case((1, 3, 5, 8, 2, 3, 3, (1, 0), (2, 1)), torch.float64, generator)
    torch.testing.assert_close(few_output_conv2d_reference(x, weight, bias, padding, dilation),
                               OP(x, weight, bias, padding, dilation))
    grad = torch.randn(1, 2, 3, 6, dtype=torch.float64, generator=generator)
    for got, want in zip(few_output_conv2d_backward_reference(grad, x, weight, padding, dilation),
                         BACKWARD_OP(grad, x, weight, padding, dilation)):
        torch.testing.assert_close(got, want)


def test_same_bits_with_one_and_two_threads(threads, generator):
    x, weight, bias, padding, dilation = case((2, 33, 24, 70, 1, 3, 3, (1, 1), (1, 1)), torch.float32, generator)
    grad = torch.randn(2, 1, 24, 70, generator=generator)
    results = []
    for n in (1, 2):
        torch.set_num_threads(n)
        results.append((OP(x, weight, bias, padding, dilation),) + BACKWARD_OP(grad, x, weight, padding, dilation))
    for one, two in zip(*results):
        assert torch.equal(one, two)


def test_non_contiguous_and_channels_last(generator):
    x, weight, bias, padding, dilation = case((2, 5, 6, 14, 2, 3, 3, (1, 1), (1, 1)), torch.float64, generator)
    grad = torch.randn(2, 2, 6, 14, dtype=torch.float64, generator=generator)
    expected = (OP(x, weight, bias, padding, dilation),) + BACKWARD_OP(grad, x, weight, padding, dilation)
    variants = [
        (x.contiguous(memory_format=torch.channels_last), weight.contiguous(memory_format=torch.channels_last),
         grad.contiguous(memory_format=torch.channels_last)),
        (x.transpose(2, 3).contiguous().transpose(2, 3), weight.transpose(0, 1).contiguous().transpose(0, 1),
         grad.transpose(0, 1).contiguous().transpose(0, 1)),
    ]
    for a, w, g in variants:
        got = (OP(a, w, bias, padding, dilation),) + BACKWARD_OP(g, a, w, padding, dilation)
        for one, want in zip(got, expected):
            assert torch.equal(one, want)


def test_large_reduction_stays_accurate(generator):
    # The weight gradient sums N x H x W products (here 2 x 256 x 512 = 262144): in double per row, it stays
    # as close to the float64 result as oneDNN's float32 sum is.
    x = torch.randn(2, 3, 256, 512, generator=generator) + 1
    weight = torch.randn(1, 3, 3, 3, generator=generator)
    grad = torch.randn(2, 1, 256, 512, generator=generator) + 1
    exact = torch.nn.grad.conv2d_weight(x.double(), weight.shape, grad.double(), 1, 1)
    got = BACKWARD_OP(grad, x, weight, [1, 1], [1, 1])[1]
    onednn = torch.nn.grad.conv2d_weight(x, weight.shape, grad, 1, 1)
    error = (got.double() - exact).abs().max().item()
    assert error <= max((onednn.double() - exact).abs().max().item(), 1e-6 * exact.abs().max().item())


def test_empty_batch_and_no_input_channels():
    assert OP(torch.zeros(0, 2, 3, 4), torch.zeros(1, 2, 3, 3), None, [1, 1], [1, 1]).shape == (0, 1, 3, 4)
    out = OP(torch.zeros(2, 0, 3, 4), torch.zeros(2, 0, 3, 3), torch.tensor([1.0, 2.0]), [1, 1], [1, 1])
    torch.testing.assert_close(out, torch.tensor([1.0, 2.0]).view(1, 2, 1, 1).expand(2, 2, 3, 4))
    grad_input, grad_weight = BACKWARD_OP(torch.ones(0, 1, 3, 4), torch.zeros(0, 2, 3, 4), torch.zeros(1, 2, 3, 3),
                                          [1, 1], [1, 1])
    assert grad_input.shape == (0, 2, 3, 4) and torch.equal(grad_weight, torch.zeros(1, 2, 3, 3))


BAD_ARGUMENTS = [
    ("input rank", (2, 3, 8), (1, 3, 3, 3), None, (1, 1), (1, 1), torch.float32, ValueError,
     r"input must be a 4-D \(N, C, H, W\) tensor, got shape \[2, 3, 8\]"),
    ("weight rank", (1, 3, 4, 8), (3, 3, 3), None, (1, 1), (1, 1), torch.float32, ValueError,
     r"weight must be a 4-D \(C_out, C_in, kH, kW\) tensor, got shape \[3, 3, 3\]"),
    ("channels", (1, 3, 4, 8), (1, 2, 3, 3), None, (1, 1), (1, 1), torch.float32, ValueError,
     r"weight of shape \[1, 2, 3, 3\] takes 2 input channels but input of shape \[1, 3, 4, 8\] has 3 "
     r"\(one group only\)"),
    ("no outputs", (1, 3, 4, 8), (0, 3, 3, 3), None, (1, 1), (1, 1), torch.float32, ValueError,
     r"at least one output channel .*got shape \[0, 3, 3, 3\]"),
    ("padding", (1, 3, 4, 8), (1, 3, 3, 3), None, (-1, 1), (1, 1), torch.float32, ValueError,
     r"padding must be >= 0, got \[-1, 1\]"),
    ("dilation", (1, 3, 4, 8), (1, 3, 3, 3), None, (1, 1), (1, 0), torch.float32, ValueError,
     r"dilation must be >= 1, got \[1, 0\]"),
    ("kernel too large", (1, 3, 2, 8), (1, 3, 5, 3), None, (1, 1), (1, 1), torch.float32, ValueError,
     r"the kernel of shape \[1, 3, 5, 3\] with dilation \[1, 1\] is larger than the padded input of shape "
     r"\[1, 3, 2, 8\] with padding \[1, 1\] \(output 0 x 8\)"),
    ("bias shape", (1, 3, 4, 8), (2, 3, 3, 3), (3,), (1, 1), (1, 1), torch.float32, ValueError,
     r"bias must have shape \[2\] \(weight's C_out\), got \[3\]"),
    ("integer", (1, 3, 4, 8), (1, 3, 3, 3), None, (1, 1), (1, 1), torch.int64, TypeError,
     r"input must be float32 or float64, got (torch.int64|Long)"),
]


@pytest.mark.parametrize("bad", BAD_ARGUMENTS, ids=[b[0] for b in BAD_ARGUMENTS])
@pytest.mark.parametrize("path", ["cpu", "meta", "reference"])
def test_bad_arguments_raise_clear_errors(bad, path):
    _, xs, ws, bs, padding, dilation, dtype, exception, pattern = bad
    device = "meta" if path == "meta" else "cpu"
    x, w = torch.zeros(xs, dtype=dtype, device=device), torch.zeros(ws, dtype=dtype, device=device)
    b = torch.zeros(bs, dtype=dtype, device=device) if bs else None
    call = few_output_conv2d_reference if path == "reference" else OP
    with pytest.raises(exception, match="few_output_conv2d: .*" + pattern):
        call(x, w, b, list(padding), list(dilation))


def test_mixed_dtypes_and_devices_raise():
    with pytest.raises(TypeError, match=r"few_output_conv2d: weight has dtype (torch.float64|Double) but input"):
        OP(torch.zeros(1, 2, 3, 4), torch.zeros(1, 2, 3, 3, dtype=torch.float64), None, [1, 1], [1, 1])
    with pytest.raises(ValueError, match="few_output_conv2d: weight is on device meta but input is on device cpu"):
        OP(torch.zeros(1, 2, 3, 4), torch.zeros(1, 2, 3, 3, device="meta"), None, [1, 1], [1, 1])


@pytest.mark.parametrize("path", ["cpu", "meta"])
def test_backward_rejects_wrong_grad_shape(path):
    x, w = torch.zeros(1, 2, 3, 8, device=path), torch.zeros(1, 2, 3, 3, device=path)
    expected = "grad_output must have the output's shape [1, 1, 3, 8], got [1, 1, 3, 7]"
    with pytest.raises(ValueError, match=re.escape(expected)):
        BACKWARD_OP(torch.zeros(1, 1, 3, 7, device=path), x, w, [1, 1], [1, 1])
