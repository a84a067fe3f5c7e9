"""The solver against real BVLC Caffe: every golden solver case (Adam step / multistep with lr_mult and decay_mult,
SGD with momentum, weight decay and iter_size, every lr policy, a snapshot / restore pair), every parameter after
every iteration, the loss, the learning rate and Caffe's log lines; a Caffe ``.solverstate`` restored and
continued; our snapshot of the same run against Caffe's files.

Tolerances. The learning rate is bit-exact. The update arithmetic is Caffe's op for op in float32
(test_solver_rules.py checks it bit for bit); what differs is the gradient, whose float32 sums run in another
order than OpenBLAS's (about one rounding per iteration). So a parameter must agree with Caffe's within 32 float32
ulps of that blob's scale (its largest magnitude over the run: 3.8e-6 relative; the worst seen is 6 ulps), and the
loss within 8 ulps. The README's suggested tolerances (rtol 1e-4, atol 1e-5) would be 25 times looser.
"""
from __future__ import annotations

import dataclasses
import logging
import re

import numpy as np
import pytest
import torch
from golden import all_cases

from msfnet_caffe.files.caffemodel import read_caffemodel, read_solverstate
from msfnet_caffe.net_io import copy_from
from msfnet_caffe.solver import LearningRateSchedule, Solver, read_solver_parameter

pytestmark = pytest.mark.usefixtures("one_thread")

SOLVER_CASES = [case for case in all_cases() if case.kind == "solver"]
EPS = float(np.finfo(np.float32).eps)
PARAM_ULPS = 32
LOSS_ULPS = 8


def _feed(case):
    z, meta = case.arrays, case.meta
    if meta["feed"] == "plain":
        return lambda k, j: {b: torch.from_numpy(z[f"iter_input/{k}/{b}"]) for b in meta["inputs"]}
    return lambda k, j: {b: torch.from_numpy(z[f"iter_input/{k}/{j}/{b}"]) for b in meta["inputs"]}


def _blob_scales(case) -> dict[str, float]:
    z = case.arrays
    scales: dict[str, float] = {}
    for key in z:
        match = re.fullmatch(r"(?:iter_param|resume_iter_param)/\d+/(.+)", key)
        if match:
            scales[match[1]] = max(scales.get(match[1], 0.0), float(np.abs(z[key]).max()))
    return scales


def _assert_param(got: np.ndarray, ref: np.ndarray, scale: float, what: str) -> None:
    assert got.shape == ref.shape, f"{what}: shape {got.shape} != Caffe's {ref.shape}"
    error = float(np.abs(got.astype(np.float64) - ref).max())
    assert error <= PARAM_ULPS * EPS * scale, f"{what}: max error {error:.3g} = {error / (EPS * scale):.1f} ulps " \
                                              f"of the blob's scale {scale:.3g} (allowed {PARAM_ULPS})"


def _assert_loss(got: float, ref: float, what: str) -> None:
    assert abs(got - ref) <= LOSS_ULPS * EPS * abs(ref), f"{what}: loss {got!r} != Caffe's {ref!r}"


def _solver(case, monkeypatch) -> Solver:
    monkeypatch.chdir(case.path)  # Caffe ran each case in its folder: net: "net.prototxt" is relative
    solver = Solver("solver.prototxt", train_feed=_feed(case))
    copy_from(solver.net, "init.caffemodel")
    return solver


def _record(solver: Solver, out: list) -> None:
    solver.callbacks.append(lambda s: out.append(
        (float(s.smoothed_loss), {(i.layer, i.index): i.parameter.detach().numpy().copy() for i in s.learnable})))


@pytest.mark.parametrize("case", SOLVER_CASES, ids=lambda c: c.name)
def test_every_parameter_after_every_iteration(case, monkeypatch, caplog):
    z, meta = case.arrays, case.meta
    solver = _solver(case, monkeypatch)
    assert solver.spec.type_name == meta["solver_type"]
    for info in solver.learnable:
        np.testing.assert_array_equal(info.parameter.detach().numpy(), z[f"init_param/{info.layer}/{info.index}"])
    scales = _blob_scales(case)
    steps: list = []
    _record(solver, steps)
    with caplog.at_level(logging.INFO, logger="msfnet_caffe"):
        solver.step(meta["n_iter"])
    assert solver.iter == meta["n_iter"] and len(steps) == meta["n_iter"]
    for k, (loss, params) in enumerate(steps):  # display 1, average_loss 1: the smoothed loss is iteration k's
        _assert_loss(loss, float(z[f"loss/{k}"]), f"{case.name} iteration {k}")
        for (layer, index), value in params.items():
            _assert_param(value, z[f"iter_param/{k}/{layer}/{index}"], scales[f"{layer}/{index}"],
                          f"{case.name} iteration {k} param {layer}/{index}")
    messages = [r.getMessage() for r in caplog.records]
    lr_lines = [m for m in messages if re.fullmatch(r"Iteration \d+, lr = \S+", m)]
    loss_lines = [m for m in messages if re.fullmatch(r"Iteration \d+ \(\S+ iter/s, \S+s/1 iters\), loss = \S+", m)]
    assert len(lr_lines) == len(loss_lines) == meta["n_iter"]
    for k, (lr_line, loss_line) in enumerate(zip(lr_lines, loss_lines)):
        assert lr_line.startswith(f"Iteration {k}, ") and loss_line.startswith(f"Iteration {k} (")
        assert np.float32(lr_line.rsplit(" ", 1)[1]) == z["lr"][k], lr_line  # Caffe's 6 digits, same text
        np.testing.assert_allclose(float(loss_line.rsplit(" ", 1)[1]), z["loss_log"][k], rtol=5e-6)
    outputs = [m for m in messages if m.startswith("    Train net output #0: loss = ")]
    assert len(outputs) == meta["n_iter"] and all(m.endswith(" loss)") and "(* 1 = " in m for m in outputs)


@pytest.mark.parametrize("case", SOLVER_CASES, ids=lambda c: c.name)
def test_learning_rate_is_bit_exact(case):
    """GetLearningRate at every iteration, with Caffe's float32 / float64 rounding (from the parameters alone)."""
    spec = read_solver_parameter(case.path / "solver.prototxt")
    schedule = LearningRateSchedule(spec.params, spec.lr_policy)
    rates = np.array([schedule.rate(k) for k in range(case.meta["n_iter"])], dtype=np.float32)
    np.testing.assert_array_equal(rates, case.arrays["lr_exact"])


RESUME = next(case for case in SOLVER_CASES if case.meta.get("snapshot"))


def test_restore_a_caffe_solverstate_and_continue(monkeypatch, caplog):
    z, snap = RESUME.arrays, RESUME.meta["snapshot"]
    solver = _solver(RESUME, monkeypatch)  # as Caffe's restore test: a fresh solver, then Restore()
    with caplog.at_level(logging.INFO, logger="msfnet_caffe"):
        solver.restore(snap["solverstate"])
    assert "SGDSolver: restoring history" in caplog.messages
    assert any("has no snap_iter_3.resume.json" in m for m in caplog.messages)  # a real Caffe state: no side file
    assert (solver.iter, solver.current_step) == (snap["state_iter"], snap["state_current_step"])
    assert len(solver.history) == snap["n_history"]
    for h, history in enumerate(solver.history):
        np.testing.assert_array_equal(history.numpy(), z[f"snap_history/{h}"])
    weights = read_caffemodel(snap["caffemodel"]).params()
    for info in solver.learnable:
        np.testing.assert_array_equal(info.parameter.detach().numpy(), weights[info.layer][info.index])
    scales = _blob_scales(RESUME)
    steps: list = []
    _record(solver, steps)
    solver.step(RESUME.meta["n_iter"] - solver.iter)
    for k, (loss, params) in enumerate(steps, start=snap["state_iter"]):
        _assert_loss(loss, float(z[f"resume_loss/{k}"]), f"resumed iteration {k}")
        for (layer, index), value in params.items():
            _assert_param(value, z[f"resume_iter_param/{k}/{layer}/{index}"], scales[f"{layer}/{index}"],
                          f"resumed iteration {k} param {layer}/{index}")


def test_our_snapshot_has_caffe_s_structure_and_values(monkeypatch, tmp_path):
    """Snapshot after 3 iterations, as the golden run did: the same SolverState fields and history layout (Adam:
    m of every parameter, then v), the same NetParameter layers and blobs, values within the tolerances."""
    snap = RESUME.meta["snapshot"]
    monkeypatch.chdir(RESUME.path)
    spec = read_solver_parameter("solver.prototxt")
    spec = dataclasses.replace(spec, snapshot_prefix=str(tmp_path / "snap"))
    solver = Solver(spec, train_feed=_feed(RESUME))
    copy_from(solver.net, "init.caffemodel")
    solver.step(snap["after_iterations"])
    files = solver.snapshot()
    assert files.caffemodel == str(tmp_path / "snap_iter_3.caffemodel")
    ours, theirs = read_solverstate(files.solverstate), read_solverstate(RESUME.path / snap["solverstate"])
    assert (ours.iter, ours.current_step, ours.learned_net) == (theirs.iter, theirs.current_step,
                                                                files.caffemodel)
    assert [h.shape for h in ours.history] == [h.shape for h in theirs.history]
    history_scale = max(float(np.abs(h).max()) for h in theirs.history[:4])
    for h, (mine, caffe) in enumerate(zip(ours.history, theirs.history)):
        scale = float(np.abs(caffe).max())
        if h < 4:  # m: about one gradient rounding; v = Σ (1 − β₂) g² is tiny, compare it relative to itself
            scale = history_scale
        _assert_param(mine, caffe, scale, f"history blob {h}")
    model, caffe_model = read_caffemodel(files.caffemodel), read_caffemodel(RESUME.path / snap["caffemodel"])
    assert [(layer.name, layer.type, layer.bottoms, layer.tops) for layer in model.layers] == \
           [(layer.name, layer.type, layer.bottoms, layer.tops) for layer in caffe_model.layers]
    scales = _blob_scales(RESUME)
    for layer, caffe_layer in zip(model.layers, caffe_model.layers):
        for i, (mine, caffe) in enumerate(zip(layer.blobs, caffe_layer.blobs, strict=True)):
            _assert_param(mine, caffe, scales[f"{layer.name}/{i}"], f"snapshot blob {layer.name}/{i}")
