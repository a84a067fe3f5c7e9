"""Caffe's ApplyUpdate bit for bit: normalisation (iter_size), L2 / L1 regularisation with decay_mult, lr_mult
and every update rule, against a literal numpy float32 transcription of Caffe's CPU code (sgd_solver.cpp and
the solvers/*.cpp, BLAS calls spelled out as their float32 operations). Gradients are set by hand, so this checks
the update arithmetic alone; test_solver_golden.py checks whole runs against real Caffe."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from msfnet_caffe.proto import SchemaError
from msfnet_caffe.solver import Solver

pytestmark = pytest.mark.usefixtures("one_thread")

f32 = np.float32

NET = """
  name: "one_conv"
  layer { name: "data" type: "Input" top: "data" top: "target"
          input_param { shape { dim: 2 dim: 3 dim: 5 dim: 5 } shape { dim: 2 dim: 4 dim: 5 dim: 5 } } }
  layer { name: "conv" type: "Convolution" bottom: "data" top: "conv"
          param { lr_mult: 1 decay_mult: 1 } param { lr_mult: 2 decay_mult: 0 }
          convolution_param { num_output: 4 kernel_size: 3 pad: 1 weight_filler { type: "gaussian" std: 1 }
                              bias_filler { type: "gaussian" std: 1 } } }
  layer { name: "scale" type: "Scale" bottom: "conv" top: "scaled" param { lr_mult: 0.5 decay_mult: 3 }
          scale_param { filler { type: "gaussian" std: 1 } } }
  layer { name: "loss" type: "EuclideanLoss" bottom: "scaled" bottom: "target" top: "loss" }
"""

SETTINGS = {
    "SGD": "momentum: 0.9",
    "Nesterov": "momentum: 0.95",
    "AdaGrad": "delta: 1e-6",
    "RMSProp": "rms_decay: 0.98 delta: 1e-6",
    "AdaDelta": "momentum: 0.95 delta: 1e-6",
    "Adam": "momentum: 0.9 momentum2: 0.999 delta: 1e-8",
}


def _solver(type_name: str, extra: str) -> Solver:
    text = (f'type: "{type_name}" {SETTINGS[type_name]} base_lr: 0.05 lr_policy: "fixed" max_iter: 10 '
            f"snapshot_after_train: false random_seed: 7 {extra} net_param {{ {NET} }}")
    return Solver(text, train_feed=lambda k, j: {})


# --- Caffe's CPU math, transcribed (mkl_alternate.hpp / math_functions.cpp) -------------------------------------

def axpby(alpha, x, beta, y):  # cblas_sscal(beta, y); cblas_saxpy(alpha, x, y)
    return f32(beta) * y + f32(alpha) * x


def caffe_update(type_name, p, w, h, diff, lr_mult, decay_mult, it, iter_size, weight_decay, l1):
    """One parameter's Normalize, Regularize, ComputeUpdateValue; returns (new w, new history list)."""
    if iter_size != 1:
        diff = diff * (f32(1) / f32(iter_size))
    local_decay = f32(weight_decay) * f32(decay_mult)
    if local_decay:
        diff = diff + local_decay * (np.sign(w).astype(f32) if l1 else w)
    local_rate = f32(p["base_lr"]) * f32(lr_mult)
    momentum, delta = f32(p.get("momentum", 0)), f32(p.get("delta", 1e-8))
    h = [x.copy() for x in h]
    if type_name == "SGD":
        h[0] = axpby(local_rate, diff, momentum, h[0])
        update = h[0].copy()
    elif type_name == "Nesterov":
        saved = h[0].copy()
        h[0] = axpby(local_rate, diff, momentum, h[0])
        update = axpby(f32(1) + momentum, h[0], -momentum, saved)
    elif type_name == "AdaGrad":
        h[0] = diff * diff + h[0]
        update = axpby(local_rate, diff / (np.sqrt(h[0]) + delta), 0, np.zeros_like(diff))
    elif type_name == "RMSProp":
        rms_decay = f32(p["rms_decay"])
        h[0] = axpby(f32(1) - rms_decay, diff * diff, rms_decay, h[0])
        update = axpby(local_rate, diff / (np.sqrt(h[0]) + delta), 0, np.zeros_like(diff))
    elif type_name == "AdaDelta":
        h[0] = axpby(f32(1) - momentum, diff * diff, momentum, h[0])
        ratio = (delta + h[1]) / (delta + h[0])
        diff = diff * np.sqrt(ratio)
        h[1] = axpby(f32(1) - momentum, diff * diff, momentum, h[1])
        update = local_rate * diff
    else:  # Adam
        beta1, beta2 = momentum, f32(p["momentum2"])
        t = it + 1
        correction = f32(math.sqrt(1.0 - float(beta2) ** t) / (1.0 - float(beta1) ** t))
        h[0] = axpby(f32(1) - beta1, diff, beta1, h[0])
        h[1] = axpby(f32(1) - beta2, diff * diff, beta2, h[1])
        update = (local_rate * correction) * (h[0] / (np.sqrt(h[1]) + delta))
    return w - update, h


PARAMS = {
    "SGD": {"momentum": 0.9}, "Nesterov": {"momentum": 0.95}, "AdaGrad": {"delta": 1e-6},
    "RMSProp": {"rms_decay": 0.98, "delta": 1e-6}, "AdaDelta": {"momentum": 0.95, "delta": 1e-6},
    "Adam": {"momentum": 0.9, "momentum2": 0.999, "delta": 1e-8},
}


@pytest.mark.parametrize("type_name", list(SETTINGS))
@pytest.mark.parametrize("regularization", ["L2", "L1"])
def test_update_matches_caffe_bit_for_bit(type_name, regularization):
    iter_size, weight_decay = 2, 0.01
    solver = _solver(type_name, f'weight_decay: {weight_decay} regularization_type: "{regularization}" '
                                f"iter_size: {iter_size}")
    p = {"base_lr": 0.05, **PARAMS[type_name]}
    infos = solver.learnable
    assert [(i.layer, i.index, i.lr_mult, i.decay_mult) for i in infos] == [
        ("conv", 0, 1.0, 1.0), ("conv", 1, 2.0, 0.0), ("scale", 0, 0.5, 3.0)]
    generator = torch.Generator().manual_seed(3)
    weights = [i.parameter.detach().numpy().copy() for i in infos]
    weights[0].flat[:5] = 0  # sign(0) = 0 in L1
    with torch.no_grad():
        for info, value in zip(infos, weights):
            info.parameter.copy_(torch.from_numpy(value))
    histories = [[np.zeros_like(w) for _ in range(solver.rule.histories)] for w in weights]
    for it in range(4):
        grads = [torch.randn(w.shape, generator=generator) for w in weights]
        grads[0].view(-1)[::7] = 0
        for info, grad in zip(infos, grads):
            info.parameter.grad = grad.clone()
        solver.apply_update()
        solver.iter += 1
        for j, (info, grad) in enumerate(zip(infos, grads)):
            weights[j], histories[j] = caffe_update(type_name, p, weights[j], histories[j], grad.numpy(),
                                                    info.lr_mult, info.decay_mult, it, iter_size, weight_decay,
                                                    regularization == "L1")
            np.testing.assert_array_equal(info.parameter.detach().numpy(), weights[j],
                                          err_msg=f"{type_name} iteration {it} parameter {j}")
    # Caffe's history_ order: every parameter's first history, then every parameter's second.
    expected = [h[k] for k in range(solver.rule.histories) for h in histories]
    for got, want in zip(solver.history, expected, strict=True):
        np.testing.assert_array_equal(got.numpy(), want)


def test_lr_mult_zero_parameter_gets_no_gradient_and_stays():
    net = NET.replace("lr_mult: 0.5", "lr_mult: 0")
    feed = {"data": torch.ones(2, 3, 5, 5), "target": torch.zeros(2, 4, 5, 5)}
    solver = Solver(f'type: "SGD" momentum: 0.9 base_lr: 0.1 lr_policy: "fixed" snapshot_after_train: false '
                    f'weight_decay: 0.1 net_param {{ {net} }}', train_feed=lambda k, j: feed)
    frozen = solver.learnable[2]
    assert frozen.lr_mult == 0 and not frozen.parameter.requires_grad
    before = frozen.parameter.detach().clone()
    solver.step(2)
    torch.testing.assert_close(frozen.parameter.detach(), before, rtol=0, atol=0)
    assert torch.count_nonzero(solver.history[2]) == 0  # Caffe: diff 0 + decay·w, times local rate 0
    assert torch.count_nonzero(solver.history[0]) > 0


def test_clip_gradients_scales_by_the_global_norm(caplog):
    solver = _solver("SGD", "clip_gradients: 1.5")  # first update: momentum · 0 + lr · g
    infos = solver.learnable
    grads = [torch.full(tuple(i.parameter.shape), 0.5) for i in infos]
    norm = math.sqrt(sum(g.numel() * 0.25 for g in grads))
    before = [i.parameter.detach().clone() for i in infos]
    for info, grad in zip(infos, grads):
        info.parameter.grad = grad.clone()
    with caplog.at_level("INFO", logger="msfnet_caffe"):
        solver.apply_update()
    scale = 1.5 / norm
    for info, grad, old in zip(infos, grads, before):
        local_rate = 0.05 * info.lr_mult
        torch.testing.assert_close(info.parameter.detach(), old - grad * scale * local_rate, rtol=1e-6, atol=1e-7)
    assert any(m.startswith(f"Gradient clipping: scaling down gradients (L2 norm {norm:g} > 1.5) by scale factor ")
               for m in caplog.messages)


@pytest.mark.parametrize("type_name, field", [("AdaGrad", "momentum: 0.9"), ("RMSProp", "momentum: 0.5"),
                                              ("RMSProp", "rms_decay: 1.0")])
def test_solver_type_checks(type_name, field):
    with pytest.raises(SchemaError, match=r"<string>:1:\d+: (Momentum cannot be used with|rms_decay should lie)"):
        Solver(f'type: "{type_name}" {field} base_lr: 0.1 lr_policy: "fixed" net_param {{ {NET} }}',
               train_feed=lambda k, j: {})
