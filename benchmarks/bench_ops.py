#!/usr/bin/env python
"""Forward + backward timings of msfnet-caffe's operators at MSFNet's sizes.

Runs, in one process and so under the same conditions:

1. Correlation1D (float32, k = 1, s1 = s2 = 1, pad = D, single_direction 0) at
   two MSFNet sizes: the C++ kernel (forward alone, backward alone, and
   forward + backward through autograd), the pure-PyTorch reference and a
   plain-torch shift-and-multiply baseline (both forward + backward through
   autograd), with GFLOP/s and % of the matmul rate.
2. float32 matmul GFLOP/s: the machine's practical compute peak (msfnet_caffe.cli.timing's
   measure_matmul, the same figure every benchmark's header gives with the CPU model and ISA).
3. The disparity warp (float32, N=2, C=32, H=384, W=768): the C++ kernel,
   the reference and torch.nn.functional.grid_sample doing the same warp
   (forward + backward), and the C++ time against the memory-traffic floor
   given by the copy bandwidth measured here.
4. The few-output convolution (float32, 3 x 3, pad 1): the C++ kernel against torch.nn.functional.conv2d
   (oneDNN) at MSFNet's prediction sizes, forward and backward (input and weight gradients) separately, for
   1 to 8 outputs over 97 channels; the ratio conv2d / C++ decides FEW_OUTPUTS_MAX.
5. Caffe's im2col + GEMM (msfnet_caffe.ops.im2col_conv2d / im2col_conv_transpose2d) against F.conv2d /
   F.conv_transpose2d (oneDNN), forward + backward through autograd, at MSFNet's deep levels at the demo's
   2 x 128 x 256, three of them past GEMM_COLUMNS_MAX. These are isolated calls with torch's default
   allocator; the threshold itself was measured on the whole training iteration (docs/architecture.md).

Each timing: one warm-up call, then the best (min) and median of --repeats
calls, timed with time.perf_counter. Ratios use the min. Targets are printed
as met / NOT met; nothing is asserted and the exit status is 0.

    python benchmarks/bench_ops.py [--repeats N] [--threads T] [--quick] [--json PATH]
"""
from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import statistics
import sys
import time

import torch
import torch.nn.functional as F

import msfnet_caffe.ops as ops
from msfnet_caffe.cli.timing import MatmulRate, describe_machine, measure_copy

MS = 1e3


# --------------------------------------------------------------------------- timing

def bench(fn, repeats: int, setup=None) -> dict:
    """Warm up once, then time ``repeats`` calls of ``fn``; ``setup`` runs
    untimed before each call. Returns min / median / all times in seconds."""
    gc.collect()
    if setup is not None:
        setup()
    fn()
    times = []
    for _ in range(repeats):
        if setup is not None:
            setup()
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return {"min_s": min(times), "median_s": statistics.median(times), "times_s": times}


def target_line(label: str, value_text: str, met: bool) -> str:
    return f"  target {label}: {value_text} : {'met' if met else 'NOT met'}"


def load_average():
    try:
        return list(os.getloadavg())
    except (AttributeError, OSError):
        return None


def cpu_busy_percent(interval: float = 1.0):
    """Share of all CPUs busy (any process) over ``interval`` seconds, from /proc/stat."""
    def read():
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:]]
        return sum(v), v[3] + (v[4] if len(v) > 4 else 0)  # total, idle + iowait
    try:
        t1, i1 = read()
        time.sleep(interval)
        t2, i2 = read()
    except (OSError, ValueError, IndexError):
        return None
    return 100.0 * (1.0 - (i2 - i1) / max(1, t2 - t1))


class Table:
    """Rows of name | min ms | median ms | extra columns."""

    def __init__(self, extra_headers=()):
        self.extra_headers = list(extra_headers)
        self.rows = []

    def add(self, name: str, result: dict, *extra: str):
        self.rows.append((name, f"{result['min_s'] * MS:.2f}", f"{result['median_s'] * MS:.2f}", *extra))

    def render(self) -> str:
        headers = ["", "min ms", "median ms", *self.extra_headers]
        rows = [tuple(r) + ("",) * (len(headers) - len(r)) for r in self.rows]
        widths = [max(len(str(x)) for x in col) for col in zip(headers, *rows)]
        def fmt(r):
            cells = [str(r[0]).ljust(widths[0])] + [str(c).rjust(w) for c, w in zip(r[1:], widths[1:])]
            return "  " + "  ".join(cells).rstrip()
        lines = [fmt(headers), "  " + "-" * (sum(widths) + 2 * (len(widths) - 1))]
        lines += [fmt(r) for r in rows]
        return "\n".join(lines)


# --------------------------------------------------------------------------- matmul peak

def matmul_result(rate: MatmulRate) -> dict:
    """The shared helper's matmul measurement (msfnet_caffe.cli.timing, also in the header) as this script's dict."""
    return {"min_s": rate.min_s, "median_s": rate.median_s, "times_s": list(rate.times_s), "n": rate.n,
            "flops": rate.flops, "gflops": rate.gflops}


# --------------------------------------------------------------------------- copy bandwidth

def bench_copy(repeats: int, mbytes: int = 256) -> dict:
    """The shared helper's copy bandwidth (msfnet_caffe.cli.timing.measure_copy) as this script's dict."""
    rate = measure_copy(repeats, mbytes)
    return {"min_s": rate.min_s, "median_s": rate.median_s, "times_s": list(rate.times_s), "mbytes": mbytes,
            "bytes_moved": rate.bytes_moved, "gbytes_per_s": rate.gbytes_per_s}


# --------------------------------------------------------------------------- correlation

def shift_and_multiply(f1: torch.Tensor, f2: torch.Tensor, d_max: int) -> torch.Tensor:
    """Plain torch: for each displacement d in [-D, D], (f1 * f2 shifted by d,
    zero-padded).mean over channels, stacked. Equals correlation1d with
    k = 1, strides 1, pad = D."""
    w = f1.shape[-1]
    f2p = F.pad(f2, (d_max, d_max))
    return torch.stack([(f1 * f2p[..., d_max + d: d_max + d + w]).mean(1) for d in range(-d_max, d_max + 1)], dim=1)


def bench_correlation(label: str, n: int, c: int, h: int, w: int, d: int, repeats: int, matmul_gflops: float,
                      ) -> tuple[dict, str]:
    torch.manual_seed(0)
    params = dict(max_displacement=d, kernel_size=1, pad=d, stride_1=1, stride_2=1, single_direction=0,
                  correlation_type="MULTIPLY", do_abs=False)
    raw = (1, d, d, 1, 1, 0, 0, False)  # k, D, pad, s1, s2, single_direction, type, do_abs
    f1 = torch.randn(n, c, h, w)
    f2 = torch.randn(n, c, h, w)
    g = ops.Correlation1dGeometry.of(f1, f2, *raw)
    n_, c_out, h_out, w_out = g.output_shape
    grad = torch.randn(g.output_shape)
    flops_fwd = 2 * n * h_out * w_out * c_out * c
    flops_bwd = 2 * flops_fwd

    # Sanity (not asserted): the three implementations agree.
    with torch.no_grad():
        out_cpp = torch.ops.msfnet_caffe.correlation1d(f1, f2, *raw)
        diff_ref = (out_cpp - ops.correlation1d_reference(f1, f2, *raw)).abs().max().item()
        diff_shift = (out_cpp - shift_and_multiply(f1, f2, d)).abs().max().item()
    del out_cpp

    a1 = f1.clone().requires_grad_(True)
    a2 = f2.clone().requires_grad_(True)

    def clear():
        a1.grad = None
        a2.grad = None

    def cpp_fwd():
        with torch.no_grad():
            torch.ops.msfnet_caffe.correlation1d(f1, f2, *raw)

    def cpp_bwd():
        with torch.no_grad():
            torch.ops.msfnet_caffe.correlation1d_backward(grad, f1, f2, *raw)

    def cpp_fwd_bwd():
        ops.correlation1d(a1, a2, **params).backward(grad)

    def ref_fwd_bwd():
        ops.correlation1d_reference(a1, a2, *raw).backward(grad)

    def shift_fwd_bwd():
        shift_and_multiply(a1, a2, d).backward(grad)

    res = {
        "cpp_forward": bench(cpp_fwd, repeats),
        "cpp_backward": bench(cpp_bwd, repeats),
        "cpp_forward_backward": bench(cpp_fwd_bwd, repeats, setup=clear),
        "reference_forward_backward": bench(ref_fwd_bwd, repeats, setup=clear),
        "shift_multiply_forward_backward": bench(shift_fwd_bwd, repeats, setup=clear),
    }

    def gf(flops, key):
        rate = flops / res[key]["min_s"] / 1e9
        return rate, 100.0 * rate / matmul_gflops

    t = Table(["GFLOP/s", "% matmul"])
    for name, key, flops in (("C++ forward (raw op)", "cpp_forward", flops_fwd),
                             ("C++ backward (raw op)", "cpp_backward", flops_bwd),
                             ("C++ forward+backward (autograd)", "cpp_forward_backward", flops_fwd + flops_bwd),
                             ("reference forward+backward", "reference_forward_backward", flops_fwd + flops_bwd),
                             ("plain torch shift-and-multiply f+b", "shift_multiply_forward_backward",
                              flops_fwd + flops_bwd)):
        rate, pct = gf(flops, key)
        res[key].update(flops=flops, gflops=rate, pct_matmul=pct)
        t.add(name, res[key], f"{rate:.1f}", f"{pct:.1f}")

    cpp = res["cpp_forward_backward"]["min_s"]
    ratio_ref = res["reference_forward_backward"]["min_s"] / cpp
    ratio_shift = res["shift_multiply_forward_backward"]["min_s"] / cpp
    pct_fb = res["cpp_forward_backward"]["pct_matmul"]
    summary = {
        "label": label, "shape": [n, c, h, w], "max_displacement": d, "output_shape": list(g.output_shape),
        "flops_forward": flops_fwd, "flops_backward": flops_bwd,
        "max_abs_diff_vs_reference": diff_ref, "max_abs_diff_vs_shift_multiply": diff_shift,
        "ratio_reference_over_cpp": ratio_ref, "ratio_shift_multiply_over_cpp": ratio_shift,
        "target_ratio_met": ratio_ref >= 20.0, "target_pct_matmul_met": pct_fb >= 20.0,
        "timings": res,
    }
    lines = [
        f"Correlation1D {label}: f1, f2 ({n}, {c}, {h}, {w}) float32, D={d}, k=1, s1=s2=1, pad={d}, "
        f"single_direction=0 -> out {tuple(g.output_shape)}",
        f"  FLOPs: forward = 2*N*H_out*W_out*C_out*C = 2*{n}*{h_out}*{w_out}*{c_out}*{c} = {flops_fwd / 1e9:.3f} G; "
        f"backward = 2*forward = {flops_bwd / 1e9:.3f} G",
        f"  check (not asserted): max |C++ - reference| = {diff_ref:.2e}, max |C++ - shift-and-multiply| = "
        f"{diff_shift:.2e}",
        t.render(),
        f"  ratio reference / C++ (forward+backward, min): {ratio_ref:.1f}x",
        f"  ratio plain shift-and-multiply / C++ (forward+backward, min): {ratio_shift:.1f}x",
        target_line("reference/C++ >= 20x", f"{ratio_ref:.1f}x", ratio_ref >= 20.0),
        target_line("C++ forward+backward >= 20% of matmul rate",
                    f"{res['cpp_forward_backward']['gflops']:.1f} GFLOP/s = {pct_fb:.1f}%", pct_fb >= 20.0),
    ]
    return summary, "\n".join(lines)


# --------------------------------------------------------------------------- disparity warp

def warp_grid_sample(feature: torch.Tensor, disparity: torch.Tensor, ys: torch.Tensor, xs: torch.Tensor):
    """The warp through grid_sample: x_norm from x - d (align_corners=True),
    y_norm on exact rows; differentiable in feature and disparity."""
    h, w = feature.shape[-2:]
    x_norm = (xs - disparity[:, 0]) * (2.0 / (w - 1)) - 1.0  # (N, H, W)
    y_norm = ys.expand_as(x_norm)
    grid = torch.stack((x_norm, y_norm), dim=-1)
    return F.grid_sample(feature, grid, mode="bilinear", padding_mode="zeros", align_corners=True)


def bench_warp(repeats: int, copy_gbps: float, n=2, c=32, h=384, w=768, d_max=64.0) -> tuple[dict, str]:
    torch.manual_seed(0)
    feature = torch.randn(n, c, h, w)
    disparity = torch.rand(n, 1, h, w) * d_max  # uniform in [0, d_max)
    grad = torch.randn(n, c, h, w)
    ys = (torch.arange(h, dtype=torch.float32) * (2.0 / (h - 1)) - 1.0).view(1, h, 1)
    xs = torch.arange(w, dtype=torch.float32).view(1, 1, w)

    with torch.no_grad():
        out_cpp, valid = torch.ops.msfnet_caffe.disparity_warp(feature, disparity)
        out_ref, _ = ops.disparity_warp_reference(feature, disparity)
        out_gs = warp_grid_sample(feature, disparity, ys, xs)
        mask = valid.bool().expand_as(out_cpp)
        valid_frac = valid.mean().item()
        diff_ref = (out_cpp - out_ref).abs().max().item()
        diff_gs = (out_cpp - out_gs).abs()[mask].max().item()
    del out_cpp, valid, out_ref, out_gs, mask

    fe = feature.clone().requires_grad_(True)
    di = disparity.clone().requires_grad_(True)

    def clear():
        fe.grad = None
        di.grad = None

    def cpp_fwd():
        with torch.no_grad():
            torch.ops.msfnet_caffe.disparity_warp(feature, disparity)

    def cpp_bwd():
        with torch.no_grad():
            torch.ops.msfnet_caffe.disparity_warp_backward(grad, feature, disparity)

    def cpp_fwd_bwd():
        ops.disparity_warp(fe, di)[0].backward(grad)

    def ref_fwd_bwd():
        ops.disparity_warp_reference(fe, di)[0].backward(grad)

    def gs_fwd_bwd():
        warp_grid_sample(fe, di, ys, xs).backward(grad)

    res = {
        "cpp_forward": bench(cpp_fwd, repeats),
        "cpp_backward": bench(cpp_bwd, repeats),
        "cpp_forward_backward": bench(cpp_fwd_bwd, repeats, setup=clear),
        "reference_forward_backward": bench(ref_fwd_bwd, repeats, setup=clear),
        "grid_sample_forward_backward": bench(gs_fwd_bwd, repeats, setup=clear),
    }

    # Informational: what a freshly allocated (N, C, H, W) output costs over a
    # preallocated one (first-touch page faults; the ops allocate their outputs).
    prealloc = torch.empty(n, c, h, w)
    fill_pre = bench(lambda: prealloc.fill_(1.0), repeats)
    fill_new = bench(lambda: torch.empty(n, c, h, w).fill_(1.0), repeats)
    alloc_cost = fill_new["min_s"] - fill_pre["min_s"]

    big = n * c * h * w * 4  # bytes of one (N, C, H, W) float32 tensor
    small = n * h * w * 4    # bytes of one (N, 1, H, W) float32 tensor
    bytes_fwd = 2 * big + 2 * small   # reads feature + disparity, writes out + valid
    bytes_bwd = 3 * big + 2 * small   # reads grad_out + feature + disparity, writes grad_feature + grad_disparity
    bytes_fb = bytes_fwd + bytes_bwd
    bw = copy_gbps * 1e9
    floors = {"cpp_forward": bytes_fwd / bw, "cpp_backward": bytes_bwd / bw, "cpp_forward_backward": bytes_fb / bw}

    t = Table(["floor ms", "x floor", "GB/s"])
    for name, key, nbytes in (("C++ forward (raw op)", "cpp_forward", bytes_fwd),
                              ("C++ backward (raw op)", "cpp_backward", bytes_bwd),
                              ("C++ forward+backward (autograd)", "cpp_forward_backward", bytes_fb)):
        r = res[key]
        r.update(bytes=nbytes, floor_s=floors[key], over_floor=r["min_s"] / floors[key],
                 gbytes_per_s=nbytes / r["min_s"] / 1e9)
        t.add(name, r, f"{floors[key] * MS:.2f}", f"{r['over_floor']:.2f}", f"{r['gbytes_per_s']:.1f}")
    t.add("reference forward+backward", res["reference_forward_backward"])
    t.add("grid_sample forward+backward", res["grid_sample_forward_backward"])

    cpp = res["cpp_forward_backward"]["min_s"]
    ratio_gs = res["grid_sample_forward_backward"]["min_s"] / cpp
    ratio_ref = res["reference_forward_backward"]["min_s"] / cpp
    over_floor = res["cpp_forward_backward"]["over_floor"]
    summary = {
        "shape": [n, c, h, w], "disparity_range": [0.0, d_max], "valid_fraction": valid_frac,
        "max_abs_diff_vs_reference": diff_ref, "max_abs_diff_vs_grid_sample_on_valid": diff_gs,
        "bytes_forward": bytes_fwd, "bytes_backward": bytes_bwd, "bytes_forward_backward": bytes_fb,
        "copy_gbytes_per_s": copy_gbps,
        "ratio_grid_sample_over_cpp": ratio_gs, "ratio_reference_over_cpp": ratio_ref,
        "cpp_over_floor": over_floor,
        "fill_preallocated": fill_pre, "fill_fresh_allocation": fill_new, "fresh_allocation_cost_s": alloc_cost,
        "target_grid_sample_met": ratio_gs > 1.0, "target_floor_met": over_floor <= 2.0,
        "timings": res,
    }
    lines = [
        f"Disparity warp: feature ({n}, {c}, {h}, {w}) float32, disparity (N, 1, H, W) uniform in [0, {d_max:g}); "
        f"valid fraction {valid_frac:.4f}",
        "  grid_sample: x_norm = 2 (x - d) / (W - 1) - 1, y_norm = 2 y / (H - 1) - 1, bilinear, zeros, "
        "align_corners=True; grads to feature and disparity",
        f"  check (not asserted): max |C++ - reference| = {diff_ref:.2e}, max |C++ - grid_sample| on valid pixels = "
        f"{diff_gs:.2e}",
        "  bytes: forward = 4*(2*N*C*H*W + 2*N*H*W) (reads feature + disparity, writes out + valid) = "
        f"{bytes_fwd / 1e6:.1f} MB;",
        "         backward = 4*(3*N*C*H*W + 2*N*H*W) (reads grad_out + feature + disparity, writes grad_feature + "
        f"grad_disparity) = {bytes_bwd / 1e6:.1f} MB;",
        f"         forward+backward = {bytes_fb / 1e6:.1f} MB; floor time = bytes / copy bandwidth "
        f"({copy_gbps:.1f} GB/s)",
        t.render(),
        f"  ratio grid_sample / C++ (forward+backward, min): {ratio_gs:.2f}x",
        f"  ratio reference / C++ (forward+backward, min): {ratio_ref:.2f}x",
        f"  info: a fresh {big / 1e6:.1f} MB (N, C, H, W) tensor costs {alloc_cost * MS:.2f} ms more to fill than a "
        f"preallocated one ({fill_new['min_s'] * MS:.2f} vs {fill_pre['min_s'] * MS:.2f} ms; first-touch page faults, "
        "paid per allocated output, not in the floor)",
        target_line("grid_sample/C++ > 1", f"{ratio_gs:.2f}x", ratio_gs > 1.0),
        target_line("C++ forward+backward / memory floor <= 2x", f"{over_floor:.2f}x", over_floor <= 2.0),
    ]
    return summary, "\n".join(lines)


# --------------------------------------------------------------------------- few-output convolution

def bench_few_output_conv(repeats: int, copy_gbps: float) -> tuple[dict, str]:
    """The few-output convolution's kernel against F.conv2d, forward and backward (input + weight gradients)."""
    forward_op, backward_op = torch.ops.msfnet_caffe.few_output_conv2d, torch.ops.msfnet_caffe.few_output_conv2d_backward
    lines = [f"Few-output convolution, 3 x 3, pad 1, float32 (C++ kernel vs F.conv2d; ratio conv2d / C++; floor: "
             f"bytes read and written / copy bandwidth {copy_gbps:.1f} GB/s)"]
    results = {}
    generator = torch.Generator().manual_seed(0)
    for n, c, h, w, outputs in ((1, 97, 384, 768, 1), (2, 97, 128, 256, 1), (2, 32, 128, 256, 1),
                                (1, 97, 384, 768, 2), (1, 97, 384, 768, 4), (1, 97, 384, 768, 8)):
        x = torch.randn(n, c, h, w, generator=generator)
        weight = torch.randn(outputs, c, 3, 3, generator=generator) * 0.1
        bias = torch.zeros(outputs)
        grad = torch.randn(n, outputs, h, w, generator=generator)
        xr, wr = x.clone().requires_grad_(), weight.clone().requires_grad_()
        ours_forward = bench(lambda: forward_op(x, weight, bias, [1, 1], [1, 1]), repeats)
        ours_backward = bench(lambda: backward_op(grad, x, weight, [1, 1], [1, 1]), repeats)
        onednn_forward = bench(lambda: F.conv2d(x, weight, bias, 1, 1), repeats)
        output = F.conv2d(xr, wr, bias, 1, 1)
        onednn_backward = bench(lambda: torch.autograd.grad(output, (xr, wr), grad, retain_graph=True), repeats)
        floor_forward = (x.numel() + grad.numel()) * 4 / (copy_gbps * 1e9)
        floor_backward = (2 * x.numel() + grad.numel()) * 4 / (copy_gbps * 1e9)
        label = f"{n}x{c}x{h}x{w} -> {outputs}"
        results[label] = {"cpp_forward": ours_forward, "cpp_backward": ours_backward,
                          "conv2d_forward": onednn_forward, "conv2d_backward": onednn_backward,
                          "floor_forward_s": floor_forward, "floor_backward_s": floor_backward}
        lines.append(f"  {label:24s} forward  C++ {ours_forward['min_s'] * MS:7.2f} ms, conv2d "
                     f"{onednn_forward['min_s'] * MS:7.2f} ms: {onednn_forward['min_s'] / ours_forward['min_s']:4.1f}x "
                     f"(C++ {ours_forward['min_s'] / floor_forward:4.1f}x its floor)")
        lines.append(f"  {'':24s} backward C++ {ours_backward['min_s'] * MS:7.2f} ms, conv2d "
                     f"{onednn_backward['min_s'] * MS:7.2f} ms: "
                     f"{onednn_backward['min_s'] / ours_backward['min_s']:4.1f}x "
                     f"(C++ {ours_backward['min_s'] / floor_backward:4.1f}x its floor)")
    lines.append(f"  the Convolution layer takes the kernel for num_output <= {ops.FEW_OUTPUTS_MAX}")
    return results, "\n".join(lines)


# --------------------------------------------------------------------------- im2col + GEMM

# (name, transposed, input shape, output channels, kernel, stride, pad): MSFNet's layers at 2 x 128 x 256, and
# three with more than GEMM_COLUMNS_MAX columns (1024).
IM2COL_CASES = (
    ("conv6_1", False, (2, 1024, 2, 4), 1024, 3, 1, 1),
    ("conv6", False, (2, 512, 4, 8), 1024, 3, 2, 1),
    ("conv5_1", False, (2, 512, 4, 8), 512, 3, 1, 1),
    ("conv4_1", False, (2, 512, 8, 16), 512, 3, 1, 1),
    ("upconv5", True, (2, 1024, 2, 4), 512, 4, 2, 1),
    ("upsample_5a", True, (2, 512, 4, 8), 512, 4, 4, 0),
    ("conv3_1", False, (2, 145, 16, 32), 256, 3, 1, 1),
    ("iconv3", False, (2, 385, 16, 32), 128, 3, 1, 1),
    ("upconv2", True, (2, 128, 16, 32), 64, 4, 2, 1),
)


def bench_im2col_gemm(repeats: int) -> tuple[dict, str]:
    """im2col + GEMM against oneDNN, forward + backward (input, weight and bias gradients) through autograd."""
    lines = ["Caffe's im2col + GEMM against oneDNN, float32, forward + backward (ratio oneDNN / im2col; columns: "
             "batch x output pixels of a Convolution, x input pixels of a Deconvolution)"]
    results = {}
    generator = torch.Generator().manual_seed(0)
    for name, transposed, shape, outputs, kernel, stride, pad in IM2COL_CASES:
        x = torch.randn(shape, generator=generator).requires_grad_()
        weight_shape = (shape[1], outputs, kernel, kernel) if transposed else (outputs, shape[1], kernel, kernel)
        weight = (torch.randn(weight_shape, generator=generator) * 0.01).requires_grad_()
        bias = torch.zeros(outputs, requires_grad=True)
        if transposed:
            onednn = lambda: F.conv_transpose2d(x, weight, bias, stride, pad)  # noqa: E731
            gemm = lambda: ops.im2col_conv_transpose2d(x, weight, bias, (stride, stride), (pad, pad))  # noqa: E731
            columns = shape[0] * shape[2] * shape[3]
        else:
            onednn = lambda: F.conv2d(x, weight, bias, stride, pad)  # noqa: E731
            gemm = lambda: ops.im2col_conv2d(x, weight, bias, (stride, stride), (pad, pad))  # noqa: E731
            columns = shape[0] * ((shape[2] + 2 * pad - kernel) // stride + 1) * ((shape[3] + 2 * pad - kernel)
                                                                                  // stride + 1)
        grad = torch.randn(onednn().shape, generator=generator)
        times = {path: bench(lambda f=f: torch.autograd.grad(f(), (x, weight, bias), grad), repeats)
                 for path, f in (("onednn", onednn), ("im2col_gemm", gemm))}
        ratio = times["onednn"]["min_s"] / times["im2col_gemm"]["min_s"]
        taken = columns <= ops.GEMM_COLUMNS_MAX
        results[name] = {**times, "columns": columns, "taken": taken, "ratio": ratio}
        lines.append(f"  {name:12s} {'x'.join(map(str, shape)):>14s} -> {outputs:4d}, {kernel}x{kernel} s{stride}, "
                     f"{columns:4d} columns ({'taken' if taken else 'not taken'}): oneDNN "
                     f"{times['onednn']['min_s'] * MS:6.2f} ms, im2col {times['im2col_gemm']['min_s'] * MS:6.2f} ms: "
                     f"{ratio:4.2f}x")
    lines.append(f"  the layers take im2col + GEMM for at most GEMM_COLUMNS_MAX = {ops.GEMM_COLUMNS_MAX} columns")
    return results, "\n".join(lines)


# --------------------------------------------------------------------------- main


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=None, help="timed runs per measurement (default 10; 3 with --quick)")
    p.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's default)")
    p.add_argument("--quick", action="store_true", help="fewer repeats, for a smoke run")
    p.add_argument("--json", metavar="PATH", default=None, help="also write the results as JSON to PATH")
    args = p.parse_args(argv)
    repeats = args.repeats if args.repeats is not None else (3 if args.quick else 10)
    repeats = max(1, repeats)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    threads = torch.get_num_threads()

    t_start = time.perf_counter()
    header = {
        "torch": torch.__version__, "python": platform.python_version(), "threads": threads,
        "cpu_isa": ops.cpu_isa(), "cpu_count": os.cpu_count(),
        "repeats": repeats, "quick": args.quick, "load_average_before": load_average(),
        "cpu_busy_percent_before": cpu_busy_percent(),
    }
    machine = describe_machine(repeats)  # before anything else runs, like the busy figures above
    header.update(machine.as_dict())
    print("msfnet-caffe operator benchmark")
    print(f"  torch {header['torch']}, python {header['python']}, threads {threads} "
          f"(os.cpu_count {header['cpu_count']})")
    print(f"  machine: {machine.describe()}")
    busy = []
    if header["cpu_busy_percent_before"] is not None:
        busy.append(f"CPUs {header['cpu_busy_percent_before']:.0f}% busy over the 1 s before the run")
    if header["load_average_before"] is not None:
        busy.append("load average (1/5/15 min) " + " / ".join(f"{x:.2f}" for x in header["load_average_before"]))
    if busy:
        print(f"  {'; '.join(busy)} (other busy processes skew the timings)")
    print(f"  timing: 1 warm-up, then min and median of {repeats} runs (time.perf_counter); ratios use min; "
          "all figures from this run")
    print(flush=True)

    mm = matmul_result(machine.matmul)
    cp = bench_copy(repeats)
    t = Table(["rate"])
    t.add(f"matmul {mm['n']}x{mm['n']} @ {mm['n']}x{mm['n']} (2*n^3 FLOPs)", mm, f"{mm['gflops']:.1f} GFLOP/s")
    t.add(f"copy_ {cp['mbytes']} MB float32 (2*bytes moved)", cp, f"{cp['gbytes_per_s']:.1f} GB/s")
    print("Machine reference rates (practical peaks)")
    print(t.render())
    print(flush=True)

    corr = {}
    for label, shape in (("(a)", (2, 128, 48, 96, 40)), ("(b)", (2, 16, 192, 384, 20))):
        summary, text = bench_correlation(label, *shape, repeats=repeats, matmul_gflops=mm["gflops"])
        corr[label] = summary
        print(text)
        print(flush=True)

    warp, text = bench_warp(repeats, cp["gbytes_per_s"])
    print(text)
    print()

    few_output, text = bench_few_output_conv(repeats, cp["gbytes_per_s"])
    print(text)
    print()

    im2col, text = bench_im2col_gemm(repeats)
    print(text)
    print()

    elapsed = time.perf_counter() - t_start
    targets = [
        ("correlation (a) reference/C++ >= 20x", corr["(a)"]["target_ratio_met"]),
        ("correlation (a) C++ >= 20% of matmul", corr["(a)"]["target_pct_matmul_met"]),
        ("correlation (b) reference/C++ >= 20x", corr["(b)"]["target_ratio_met"]),
        ("correlation (b) C++ >= 20% of matmul", corr["(b)"]["target_pct_matmul_met"]),
        ("warp grid_sample/C++ > 1", warp["target_grid_sample_met"]),
        ("warp C++ / memory floor <= 2x", warp["target_floor_met"]),
    ]
    print("Summary of targets")
    for name, met in targets:
        print(f"  {name}: {'met' if met else 'NOT met'}")
    print(f"  ({sum(m for _, m in targets)}/{len(targets)} met; benchmark took {elapsed:.1f} s)")

    if args.json:
        results = {"header": header, "matmul": mm, "copy": cp, "correlation": corr, "disparity_warp": warp,
                   "few_output_conv": few_output, "im2col_gemm": im2col, "targets": dict(targets), "elapsed_s": elapsed}
        d = os.path.dirname(os.path.abspath(args.json))
        os.makedirs(d, exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
        print(f"  results written to {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
