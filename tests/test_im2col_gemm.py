"""Caffe's im2col + GEMM convolutions (msfnet_caffe/ops/im2col_gemm.py) against torch.nn.functional.conv2d and
conv_transpose2d: values, gradients, gradcheck, which gradients are computed, views, empty batches and bad
arguments."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch.autograd.gradcheck import GradcheckError

import msfnet_caffe.ops.im2col_gemm as im2col_gemm
from msfnet_caffe.ops import im2col_conv2d, im2col_conv_transpose2d

# (N, C, H, W, C_out, kH, kW, stride, pad, dilation): MSFNet's deep levels in small (3 x 3 stride 1 and 2,
# 4 x 4 stride 2 and 4 deconvolutions), rectangular kernels and strides, dilation, 1 x 1, one output channel,
# one output pixel, a batch of 3, and padding wider than the kernel.
GEOMETRIES = [
    (2, 6, 2, 4, 5, 3, 3, (1, 1), (1, 1), (1, 1)),
    (2, 4, 4, 8, 6, 3, 3, (2, 2), (1, 1), (1, 1)),
    (1, 3, 5, 7, 2, 2, 3, (1, 2), (0, 1), (2, 1)),
    (3, 2, 3, 3, 1, 1, 1, (1, 1), (0, 0), (1, 1)),
    (2, 5, 3, 3, 4, 3, 3, (1, 1), (0, 0), (1, 1)),
    (1, 7, 4, 4, 3, 4, 4, (4, 4), (0, 0), (1, 1)),
    (2, 3, 4, 5, 2, 4, 4, (2, 2), (3, 2), (1, 1)),
]
IDS = [f"geometry{i}" for i in range(len(GEOMETRIES))]


def case(geometry, dtype, generator, transposed, bias=True):
    n, c, h, w, c_out, kh, kw, stride, pad, dilation = geometry
    x = torch.randn(n, c, h, w, dtype=dtype, generator=generator)
    shape = (c, c_out, kh, kw) if transposed else (c_out, c, kh, kw)
    weight = torch.randn(shape, dtype=dtype, generator=generator)
    b = torch.randn(c_out, dtype=dtype, generator=generator) if bias else None
    return x, weight, b, stride, pad, dilation


def ours(transposed, x, weight, bias, stride, pad, dilation):
    op = im2col_conv_transpose2d if transposed else im2col_conv2d
    return op(x, weight, bias, stride, pad, dilation)


def torch_reference(transposed, x, weight, bias, stride, pad, dilation):
    if transposed:
        return F.conv_transpose2d(x, weight, bias, stride, pad, 0, 1, dilation)
    return F.conv2d(x, weight, bias, stride, pad, dilation)


@pytest.mark.parametrize("transposed", [False, True], ids=["conv", "deconv"])
@pytest.mark.parametrize("dtype, tolerance", [(torch.float64, 1e-12), (torch.float32, 1e-5)],
                         ids=["float64", "float32"])
@pytest.mark.parametrize("geometry", GEOMETRIES, ids=IDS)
@pytest.mark.parametrize("bias", [True, False], ids=["bias", "no_bias"])
def test_values_and_gradients_match_torch(geometry, dtype, tolerance, transposed, bias, generator):
    if transposed and min(s * (n - 1) + d * (k - 1) + 1 - 2 * p for n, k, s, p, d in
                          zip(geometry[2:4], geometry[5:7], geometry[7], geometry[8], geometry[9])) < 1:
        pytest.skip("no positive deconvolution output for this geometry")
    x, weight, b, stride, pad, dilation = case(geometry, dtype, generator, transposed, bias)
    leaves = [t.requires_grad_() for t in (x, weight, b) if t is not None]
    got = ours(transposed, x, weight, b, stride, pad, dilation)
    want = torch_reference(transposed, x, weight, b, stride, pad, dilation)
    assert got.shape == want.shape and got.is_contiguous()
    torch.testing.assert_close(got, want, rtol=tolerance, atol=tolerance)
    grad = torch.randn(want.shape, dtype=dtype, generator=generator)
    for one, other in zip(torch.autograd.grad(got, leaves, grad), torch.autograd.grad(want, leaves, grad)):
        torch.testing.assert_close(one, other, rtol=tolerance, atol=tolerance * 10)


@pytest.mark.parametrize("transposed", [False, True], ids=["conv", "deconv"])
@pytest.mark.parametrize("geometry", [GEOMETRIES[1], GEOMETRIES[2], GEOMETRIES[6]], ids=["stride2", "dilated",
                                                                                         "over_padded"])
def test_gradcheck(geometry, transposed, generator):
    x, weight, b, stride, pad, dilation = case(geometry, torch.float64, generator, transposed)
    for t in (x, weight, b):
        t.requires_grad_()
    assert torch.autograd.gradcheck(lambda *t: ours(transposed, *t, stride, pad, dilation), (x, weight, b))


def test_gradcheck_catches_a_wrong_backward(monkeypatch, generator):
    """The checks above could fail: the same gradcheck fails when the weight gradient is off by a factor."""
    backward = im2col_gemm._Im2colConv2d.backward

    def wrong(ctx, grad_output):
        grad_input, grad_weight, *rest = backward(ctx, grad_output)
        return (grad_input, 1.01 * grad_weight, *rest)

    monkeypatch.setattr(im2col_gemm._Im2colConv2d, "backward", staticmethod(wrong))
    x, weight, b, stride, pad, dilation = case(GEOMETRIES[0], torch.float64, generator, False)
    for t in (x, weight, b):
        t.requires_grad_()
    with pytest.raises(GradcheckError):
        torch.autograd.gradcheck(lambda *t: im2col_conv2d(*t, stride, pad, dilation), (x, weight, b))


@pytest.mark.parametrize("transposed", [False, True], ids=["conv", "deconv"])
def test_only_the_gradients_asked_for(transposed, generator):
    x, weight, b, stride, pad, dilation = case(GEOMETRIES[0], torch.float32, generator, transposed)
    weight.requires_grad_()
    ours(transposed, x, weight, b, stride, pad, dilation).sum().backward()
    assert x.grad is None and weight.grad is not None
    copy = weight.detach().requires_grad_()
    want, = torch.autograd.grad(torch_reference(transposed, x, copy, b, stride, pad, dilation).sum(), copy)
    torch.testing.assert_close(weight.grad, want)


@pytest.mark.parametrize("transposed", [False, True], ids=["conv", "deconv"])
@pytest.mark.parametrize("n, c_out", [(1, 3), (2, 1), (1, 1)])
def test_output_is_its_own_tensor_so_an_in_place_relu_works(transposed, n, c_out, generator):
    # A Function may not return a view of its product: an in-place op on it would then be an error.
    geometry = (n, 3, 4, 4, c_out, 3, 3, (2, 2), (1, 1), (1, 1))
    x, weight, b, stride, pad, dilation = case(geometry, torch.float32, generator, transposed)
    x.requires_grad_()
    y = ours(transposed, x, weight, b, stride, pad, dilation)
    assert not y._is_view()
    y.relu_().sum().backward()
    want = torch_reference(transposed, x.detach().requires_grad_(), weight, b, stride, pad, dilation)
    torch.testing.assert_close(y, want.relu())


def test_twice_differentiable_is_refused_clearly(generator):
    x, weight, b, stride, pad, dilation = case(GEOMETRIES[0], torch.float64, generator, False)
    x.requires_grad_()
    weight.requires_grad_()
    y = im2col_conv2d(x, weight, b, stride, pad, dilation)
    grad, = torch.autograd.grad((y * y).sum(), x, create_graph=True)  # a grad_output that needs its own grad
    with pytest.raises(RuntimeError, match="differentiate twice"):
        grad.sum().backward()


@pytest.mark.parametrize("transposed", [False, True], ids=["conv", "deconv"])
def test_empty_batch(transposed, generator):
    x, weight, b, stride, pad, dilation = case((0, 3, 4, 4, 2, 3, 3, (1, 1), (1, 1), (1, 1)), torch.float32,
                                               generator, transposed)
    for t in (x, weight, b):
        t.requires_grad_()
    y = ours(transposed, x, weight, b, stride, pad, dilation)
    assert y.shape == torch_reference(transposed, x, weight, b, stride, pad, dilation).shape
    y.sum().backward()
    assert x.grad.shape == x.shape and not weight.grad.any() and not b.grad.any()


@pytest.mark.parametrize("transposed", [False, True], ids=["conv", "deconv"])
def test_strided_views_as_inputs(transposed, generator):
    x, weight, b, stride, pad, dilation = case(GEOMETRIES[1], torch.float64, generator, transposed)
    x_view = x.transpose(2, 3).contiguous().transpose(2, 3)  # same values, other strides
    b_view = torch.stack([b, b], dim=1)[:, 0]  # stride 2
    assert not x_view.is_contiguous() and not b_view.is_contiguous()
    torch.testing.assert_close(ours(transposed, x_view, weight, b_view, stride, pad, dilation),
                               torch_reference(transposed, x, weight, b, stride, pad, dilation))


def test_output_size_formulas():
    assert im2col_gemm.conv2d_output_size((2, 4), (3, 3), (1, 1), (1, 1), (1, 1)) == (2, 4)
    assert im2col_gemm.conv2d_output_size((7, 9), (3, 2), (2, 3), (1, 0), (1, 2)) == (4, 3)
    assert im2col_gemm.conv_transpose2d_output_size((2, 4), (4, 4), (2, 2), (1, 1), (1, 1)) == (4, 8)
    assert im2col_gemm.conv_transpose2d_output_size((4, 8), (8, 8), (4, 4), (2, 2), (1, 1)) == (16, 32)


X = torch.zeros(1, 3, 4, 4)


@pytest.mark.parametrize("op, args, error, words", [
    (im2col_conv2d, (torch.zeros(3, 4, 4), torch.zeros(2, 3, 3, 3)), ValueError, "input must be a 4-D"),
    (im2col_conv2d, (X.long(), torch.zeros(2, 3, 3, 3).long()), TypeError, "input must be float32 or float64"),
    (im2col_conv2d, (X, torch.zeros(2, 3, 3)), ValueError, r"weight must be a 4-D \(C_out, C_in"),
    (im2col_conv_transpose2d, (X, torch.zeros(3, 2, 3)), ValueError, r"weight must be a 4-D \(C_in, C_out"),
    (im2col_conv2d, (X, torch.zeros(2, 3, 3, 3).double()), TypeError, "weight has dtype torch.float64"),
    (im2col_conv2d, (X, torch.zeros(2, 4, 3, 3)), ValueError, r"takes 4 input channels but input of shape "
                                                              r"\[1, 3, 4, 4\] has 3"),
    (im2col_conv_transpose2d, (X, torch.zeros(2, 3, 3, 3)), ValueError, "takes 2 input channels"),
    (im2col_conv2d, (X, torch.zeros(2, 3, 3, 3), torch.zeros(3)), ValueError, r"bias must have shape \[2\], "
                                                                             r"got \[3\]"),
    (im2col_conv_transpose2d, (X, torch.zeros(3, 2, 3, 3), torch.zeros(3)), ValueError, r"bias must have shape "
                                                                                       r"\[2\]"),
    (im2col_conv2d, (X, torch.zeros(2, 3, 3, 3), None, (0, 1)), ValueError, "stride and dilation must be >= 1"),
    (im2col_conv2d, (X, torch.zeros(2, 3, 3, 3), None, (1, 1), (-1, 0)), ValueError, "padding >= 0"),
    (im2col_conv2d, (X, torch.zeros(2, 3, 3, 3), None, (1,)), ValueError, "stride must have 2 values"),
    (im2col_conv2d, (X, torch.zeros(2, 3, 5, 5)), ValueError, "larger than the padded input"),
    (im2col_conv2d, (X, torch.zeros(2, 3, 0, 3)), ValueError, r"kernel of at least 1 x 1, got shape \[2, 3, 0, 3\]"),
    (im2col_conv_transpose2d, (X, torch.zeros(3, 0, 3, 3)), ValueError, "at least one channel"),
    (im2col_conv_transpose2d, (X, torch.zeros(3, 2, 1, 1), None, (1, 1), (3, 3)), ValueError,
     "is not positive"),
])
def test_bad_arguments_name_the_tensor_and_its_shape(op, args, error, words):
    with pytest.raises(error, match=words):
        op(*args)


def test_torch_compile(generator):
    x, weight, b, stride, pad, dilation = case(GEOMETRIES[0], torch.float32, generator, False)
    up = torch.randn(5, 3, 4, 4, generator=generator)

    def net(x, weight, up):
        y = im2col_conv2d(x, weight, b, stride, pad, dilation).relu()
        return im2col_conv_transpose2d(y, up, None, (2, 2), (1, 1)).sum()

    compiled = torch.compile(net, backend="aot_eager", fullgraph=True)
    leaves = [t.clone().requires_grad_() for t in (x, weight, up)]
    twins = [t.clone().requires_grad_() for t in (x, weight, up)]
    compiled(*leaves).backward()
    net(*twins).backward()
    for one, other in zip(leaves, twins):
        torch.testing.assert_close(one.grad, other.grad)
