"""``caffe time`` (msfnet_caffe.cli.timing and ``msfnet-caffe time``): layer-by-layer backward equals autograd's,
and the output has Caffe's layout."""
from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch
from golden import CASES

from msfnet_caffe import models
from msfnet_caffe.cli.command_line import main
from msfnet_caffe.net import Net
import msfnet_caffe.ops as ops
from msfnet_caffe.cli.timing import (
    CopyRate,
    Machine,
    MatmulRate,
    cpu_instruction_set,
    cpu_model,
    describe_machine,
    format_report,
    measure_copy,
    measure_matmul,
    random_feeds,
    time_net,
)

REPO = Path(__file__).resolve().parent.parent

# A loss-weighted top also read by a later layer, a blob read by two layers (a split), an in-place ReLU, a
# propagate_down: false bottom and weights shared by two layers.
NET = """
name: "branches"
layer { name: "data" type: "Input" top: "data" input_param { shape { dim: 2 dim: 3 dim: 6 dim: 8 } } }
layer { name: "target" type: "Input" top: "target" input_param { shape { dim: 2 dim: 4 dim: 6 dim: 8 } } }
layer { name: "conv_a" type: "Convolution" bottom: "data" top: "conv_a" param { name: "w" } param { name: "b" }
        convolution_param { num_output: 4 kernel_size: 3 pad: 1 weight_filler { type: "gaussian" std: 0.3 } } }
layer { name: "relu_a" type: "ReLU" bottom: "conv_a" top: "conv_a" relu_param { negative_slope: 0.2 } }
layer { name: "conv_b" type: "Convolution" bottom: "data" top: "conv_b" param { name: "w" } param { name: "b" }
        convolution_param { num_output: 4 kernel_size: 3 pad: 1 weight_filler { type: "gaussian" std: 0.3 } } }
layer { name: "sum" type: "Eltwise" bottom: "conv_a" bottom: "conv_b" top: "sum" eltwise_param { coeff: 1 coeff: -2 } }
layer { name: "loss_sum" type: "EuclideanLoss" bottom: "sum" bottom: "target" top: "loss_sum" loss_weight: 0.5 }
layer { name: "scaled" type: "Power" bottom: "sum" top: "scaled" power_param { power: 2 } }
layer { name: "loss_scaled" type: "EuclideanLoss" bottom: "scaled" bottom: "conv_a" top: "loss_scaled"
        propagate_down: true propagate_down: false }
layer { name: "tap" type: "AbsVal" bottom: "conv_b" top: "tap" loss_weight: 0.25 }
"""


def reference_gradients(net: Net, feeds) -> dict[str, torch.Tensor]:
    net.zero_grad(set_to_none=True)
    net(**feeds)
    net.loss().backward()
    return {f"{info.layer}/{info.index}": info.parameter.grad.clone() for info in net.learnable_params()}


@pytest.mark.parametrize("model", ["branches", "msfnet_1stack_train"])
def test_layer_by_layer_backward_gives_autograds_gradients(model):
    if model == "branches":
        net = Net(NET, "TRAIN", seed=3)
    else:
        net = Net(models.render("msfnet_1stack_train.prototxt", data=None, batch=1, height=128,
                                        width=128), "TRAIN", seed=3)
    feeds = random_feeds(net, seed=1)
    expected = reference_gradients(net, feeds)
    report = time_net(net, iterations=1, feeds=feeds)
    for info in net.learnable_params():
        key = f"{info.layer}/{info.index}"
        torch.testing.assert_close(info.parameter.grad, expected[key], rtol=1e-4, atol=1e-5, msg=key)
    assert report.initial_loss == pytest.approx(float(net.loss().detach()), rel=1e-6)
    timed = {t.name: t for t in report.layers}
    assert timed["conv_a" if model == "branches" else "conv_1a"].backward_ms > 0
    assert all(len(t.forward_s) == 1 for t in report.layers if t.type != "Input")


def test_report_layout_and_averages():
    net = Net(NET, "TRAIN", seed=3)
    lines = []
    report = time_net(net, iterations=3, log=lines.append)
    assert lines[:5] == ["Performing Forward", f"Initial loss: {report.initial_loss:.6g}", "Performing Backward",
                         "*** Benchmark begins ***", "Testing for 3 iterations."]
    assert [re.fullmatch(r"Iteration: (\d) forward-backward time: [\d.e+-]+ ms\.", x).group(1) for x in lines[5:]] \
        == ["1", "2", "3"]
    out = format_report(report, sort="net")
    assert out[0] == "Average time per layer: "
    names = [line.split("\t")[0].strip() for line in out[1:-5]]
    assert names[::2] == net.layer_names and names[1::2] == net.layer_names
    assert re.fullmatch(r"\s+conv_a\tforward: [\d.e+-]+ ms\.", out[5])
    assert re.fullmatch(r"\s+conv_a\tbackward: [\d.e+-]+ ms\.", out[6])
    assert out[-5].startswith("Average Forward pass: ") and out[-2].startswith("Total Time: ")
    assert out[-1] == "*** Benchmark ends ***"
    assert report.iteration_s[0] >= report.forward_s[0]
    by_time = format_report(report)
    costs = [t.forward_ms + t.backward_ms for t in sorted(report.layers, key=lambda t: -(t.forward_ms + t.backward_ms))]
    assert costs == sorted(costs, reverse=True) and set(by_time) == set(out)
    with pytest.raises(ValueError, match="iterations must be at least 1"):
        time_net(net, iterations=0)


def test_force_backward_net_without_loss_times_its_backward():
    net = Net(CASES / "dispnet_mini" / "net.prototxt", "TRAIN")
    report = time_net(net, iterations=1)
    assert report.initial_loss is None
    assert {t.name: t for t in report.layers}["conv1_l"].backward_s[0] > 0


def test_time_command(tmp_path, capsys):
    model = tmp_path / "branches.prototxt"
    model.write_text(NET)
    assert main(["time", "--model", str(model), "--iterations", "2"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "Net 'branches' (TRAIN): 10 layers, %d threads" % torch.get_num_threads()
    assert "Testing for 2 iterations." in out and out[-1] == "*** Benchmark ends ***"
    assert sum(1 for line in out if "\tforward: " in line) == 10
    assert main(["time", "--model", str(model), "--iterations", "0"]) == 1
    assert "--iterations must be at least 1" in capsys.readouterr().err
    assert main(["time", "--model", str(tmp_path / "missing.prototxt")]) == 1
    assert "no such model file" in capsys.readouterr().err


# --- the machine a timing was measured on ---------------------------------------------------------------------

@pytest.mark.parametrize("flags, expected", [
    ("fpu sse4_2 avx fma avx2 avx512f avx512bw", "AVX-512"),
    ("fpu sse4_2 avx fma avx2 bmi2", "AVX2"),  # the AVX2 AMD EPYC of issue 11
    ("fpu sse4_2 avx avx2", "AVX"),  # AVX2 without FMA is not what the AVX2 kernels are built for
    ("fpu sse4_2", "SSE4.2"),
    ("fpu", "baseline"),
])
def test_cpu_instruction_set_is_the_widest_the_flags_list(flags, expected):
    assert cpu_instruction_set(flags) == expected


def test_matmul_rate_is_two_n_cubed_over_the_fastest_product():
    rate = measure_matmul(repeats=3, n=64)
    assert rate.n == 64 and len(rate.times_s) == 3 and rate.flops == 2 * 64 ** 3
    assert rate.gflops == pytest.approx(rate.flops / min(rate.times_s) / 1e9) and rate.gflops > 0
    assert MatmulRate(8, (0.5, 0.25, 1.0)).gflops == pytest.approx(2 * 8 ** 3 / 0.25 / 1e9)
    assert MatmulRate(8, (0.5, 0.25, 1.0)).median_s == 0.5
    with pytest.raises(ValueError, match="repeats must be at least 1"):
        measure_matmul(repeats=0)


def test_copy_rate_is_twice_the_buffer_over_the_fastest_copy():
    rate = measure_copy(repeats=2, mbytes=4)
    assert rate.mbytes == 4 and len(rate.times_s) == 2 and rate.bytes_moved == 2 * 4 * 2 ** 20
    assert rate.gbytes_per_s == pytest.approx(rate.bytes_moved / min(rate.times_s) / 1e9) and rate.gbytes_per_s > 0
    assert CopyRate(1, (0.5, 0.25, 1.0)).gbytes_per_s == pytest.approx(2 * 2 ** 20 / 0.25 / 1e9)
    assert CopyRate(1, (0.5, 0.25, 1.0)).median_s == 0.5
    with pytest.raises(ValueError, match="repeats must be at least 1"):
        measure_copy(repeats=0)


def test_machine_line_names_cpu_instruction_sets_and_matmul_rate():
    machine = describe_machine(matmul_repeats=1)
    assert machine.kernel_isa == ops.cpu_isa() and machine.cpu_model == cpu_model() and machine.cpu_model
    line = machine.describe()
    assert line.startswith(f"{machine.cpu_model}, {machine.instruction_set} (kernels: {machine.kernel_isa}), ")
    assert f"float32 matmul {machine.matmul.gflops:.0f} GFLOP/s (2048², best of 1)" in line
    assert machine.as_dict()["matmul_gflops"] == machine.matmul.gflops
    fixed = Machine("AMD EPYC", "AVX2", "avx2", 2, 2, MatmulRate(2048, (2 * 2048 ** 3 / 125e9,)), 0.5)
    assert fixed.describe() == ("AMD EPYC, AVX2 (kernels: avx2), 2 CPUs, 2 threads; float32 matmul 125 GFLOP/s "
                                "(2048², best of 1); load average 0.50")
