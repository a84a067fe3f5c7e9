"""Snapshots and exact resumption: N + N iterations equal 2N bit for bit on the CPU (DummyData and Dropout draw
random numbers, a data layer keeps state, test nets run in between); Caffe's files and the side file; restore
errors; the solver's action requests (what SIGINT / SIGHUP map to)."""
from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os

import numpy as np
import pytest
import torch

from msfnet_caffe.files.caffemodel import read_caffemodel, read_solverstate
from msfnet_caffe.solver import ResumeStateError, Solver, SolverAction, SolverError, read_solver_parameter

pytestmark = pytest.mark.usefixtures("one_thread")

NET = """name: "noisy"
layer { name: "data" type: "DummyData" top: "data" top: "target"
        dummy_data_param { shape { dim: 2 dim: 2 dim: 6 dim: 6 } shape { dim: 2 dim: 1 dim: 6 dim: 6 }
                           data_filler { type: "gaussian" } } }
layer { name: "conv1" type: "Convolution" bottom: "data" top: "conv1"
        convolution_param { num_output: 3 kernel_size: 3 pad: 1 weight_filler { type: "gaussian" std: 0.3 } } }
layer { name: "relu" type: "ReLU" bottom: "conv1" top: "conv1" }
layer { name: "drop" type: "Dropout" bottom: "conv1" top: "conv1" dropout_param { dropout_ratio: 0.3 }
        include { phase: TRAIN } }
layer { name: "conv2" type: "Convolution" bottom: "conv1" top: "conv2"
        convolution_param { num_output: 1 kernel_size: 1 weight_filler { type: "gaussian" std: 0.3 } } }
layer { name: "loss" type: "EuclideanLoss" bottom: "conv2" bottom: "target" top: "loss" }
"""

SOLVER = """net: "net.prototxt"
type: "{type}"
base_lr: 0.05
momentum: 0.9
lr_policy: "multistep"
stepvalue: 3
stepvalue: 6
gamma: 0.5
weight_decay: 0.001
max_iter: 8
snapshot: 4
test_iter: 2
test_interval: 3
display: 2
random_seed: 11
"""


class CountingData:
    """Gives the DummyData layer a data state (as the stereo data layers have): a counter added to its tops."""

    def __init__(self, layer):
        self.count = 0
        layer.data_state = lambda: {"count": self.count}
        layer.load_data_state = lambda state: setattr(self, "count", state["count"])
        layer.register_forward_hook(self._shift)

    def _shift(self, module, inputs, outputs):
        self.count += 1
        return tuple(top + 0.01 * self.count for top in outputs)


@pytest.fixture
def folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "net.prototxt").write_text(NET)
    for type_name in ("SGD", "Adam"):
        (tmp_path / f"{type_name}.prototxt").write_text(SOLVER.format(type=type_name))
    return tmp_path


def make_solver(type_name: str, prefix: str) -> Solver:
    spec = dataclasses.replace(read_solver_parameter(f"{type_name}.prototxt"), snapshot_prefix=prefix)
    solver = Solver(spec)
    for net in [solver.net, *solver.test_nets]:
        CountingData(net.layer("data"))
    return solver


def state_of(solver: Solver) -> list[np.ndarray]:
    return [i.parameter.detach().numpy().copy() for i in solver.learnable] + [h.numpy().copy()
                                                                              for h in solver.history]


@pytest.mark.parametrize("type_name", ["SGD", "Adam"])
def test_n_plus_n_iterations_equal_2n_bit_for_bit(folder, type_name):
    straight = make_solver(type_name, "a")
    straight.solve()
    assert straight.iter == 8 and os.path.exists("a_iter_4.solverstate") and os.path.exists("a_iter_8.solverstate")
    resumed = make_solver(type_name, "b")
    resumed.solve("a_iter_4.solverstate")
    assert resumed.iter == 8 and not os.path.exists("b_iter_4.solverstate")
    for got, want in zip(state_of(resumed), state_of(straight), strict=True):
        np.testing.assert_array_equal(got, want)
    assert resumed.test_scores == straight.test_scores  # the test nets' draws were restored too
    with open("a_iter_8.caffemodel", "rb") as a, open("b_iter_8.caffemodel", "rb") as b:
        assert a.read() == b.read()
    a, b = read_solverstate("a_iter_8.solverstate"), read_solverstate("b_iter_8.solverstate")
    assert (a.iter, a.current_step, a.learned_net, b.learned_net) == (8, 2, "a_iter_8.caffemodel",
                                                                      "b_iter_8.caffemodel")
    for x, y in zip(a.history, b.history, strict=True):
        np.testing.assert_array_equal(x, y)


def test_without_the_side_file_the_run_continues_but_differs(folder, caplog):
    straight = make_solver("SGD", "a")
    straight.solve()
    os.remove("a_iter_4.resume.json")
    resumed = make_solver("SGD", "b")
    with caplog.at_level(logging.INFO, logger="msfnet_caffe"):
        resumed.solve("a_iter_4.solverstate")
    assert "a_iter_4.solverstate has no a_iter_4.resume.json: random numbers and data layers start afresh (as in " \
           "Caffe)" in caplog.messages
    assert resumed.iter == 8
    assert not all(np.array_equal(x, y) for x, y in zip(state_of(resumed), state_of(straight)))


def test_snapshot_files_and_side_file(folder):
    solver = make_solver("SGD", "snap")
    solver.step(4)
    files = solver.snapshot()
    assert (files.caffemodel, files.solverstate, files.resume_state) == (
        "snap_iter_4.caffemodel", "snap_iter_4.solverstate", "snap_iter_4.resume.json")
    state = read_solverstate(files.solverstate)
    assert (state.iter, state.learned_net, state.current_step) == (4, "snap_iter_4.caffemodel", 1)
    assert [h.shape for h in state.history] == [tuple(i.parameter.shape) for i in solver.learnable]
    model = read_caffemodel(files.caffemodel)
    assert model.name == "noisy" and model.layer_names == solver.net.layer_names
    side = json.loads((folder / files.resume_state).read_text())
    assert side["format"] == "msfnet-caffe resume state" and side["version"] == 2 and side["iter"] == 4
    for role, name in (("caffemodel", files.caffemodel), ("solverstate", files.solverstate)):
        data = (folder / name).read_bytes()
        assert side["files"][role] == {"path": name, "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    assert set(side["nets"]) == {"train", "test#0"}
    assert side["nets"]["train"]["data"] == {"data": {"count": 4}}
    assert side["nets"]["test#0"]["data"] == {"data": {"count": 4}}  # tests at iterations 0 and 3, 2 batches each
    assert list(side["nets"]["train"]["generators"]) == ["data"]  # one generator, shared by the layers
    assert set(side["rng"]) == {"torch", "torch_cuda", "numpy", "python"}
    assert not [name for name in os.listdir(folder) if name.startswith(".") or name.endswith(".tmp")]


def test_snapshot_diff_holds_caffe_s_diff_the_last_update(folder):
    (folder / "diff.prototxt").write_text(SOLVER.format(type="SGD") + "snapshot_diff: true\n")
    solver = Solver(dataclasses.replace(read_solver_parameter("diff.prototxt"), snapshot_prefix="d"))
    solver.step(2)
    layer = read_caffemodel(solver.snapshot().caffemodel).layer("conv1")
    np.testing.assert_array_equal(layer.diffs[0], solver.history[0].numpy())  # SGD: the update is the history


def test_actions_snapshot_and_stop(folder, caplog):
    solver = make_solver("SGD", "act")
    requests = {2: SolverAction.SNAPSHOT, 5: SolverAction.STOP}
    solver.action_request = lambda: requests.pop(solver.iter, SolverAction.NONE)
    with caplog.at_level(logging.INFO, logger="msfnet_caffe"):
        solver.solve()
    assert solver.iter == 5 and solver.requested_early_exit
    assert sorted(name for name in os.listdir(folder) if name.endswith(".solverstate")) == [
        "act_iter_2.solverstate", "act_iter_4.solverstate", "act_iter_5.solverstate"]
    assert caplog.messages[-1] == "Optimization stopped early."


def test_a_stop_during_testing_interrupts_the_test(folder, caplog):
    solver = make_solver("SGD", "t")
    calls = []

    def request():  # the second poll at iteration 3 is the test's first batch
        calls.append(solver.iter)
        return SolverAction.STOP if calls.count(3) == 2 else SolverAction.NONE

    solver.action_request = request
    with caplog.at_level(logging.INFO, logger="msfnet_caffe"):
        solver.solve()
    assert "Test interrupted." in caplog.messages and solver.iter == 3
    assert os.path.exists("t_iter_3.solverstate")


def test_restore_errors(folder):
    adam = make_solver("Adam", "adam")
    adam.step(1)
    adam.snapshot()
    sgd = make_solver("SGD", "sgd")
    with pytest.raises(SolverError, match=r"adam_iter_1.solverstate: Incorrect length of history blobs: the file has "
                                          r"8, the SGD solver of net 'noisy' keeps 4"):
        sgd.restore("adam_iter_1.solverstate")
    with pytest.raises(SolverError, match="HDF5 solver states are not supported"):
        sgd.restore("x.solverstate.h5")
    os.rename("adam_iter_1.caffemodel", "moved.caffemodel")
    with pytest.raises(SolverError, match=r"its learned_net 'adam_iter_1.caffemodel' does not exist \(Caffe "
                                          r"resolves it against the current directory"):
        make_solver("Adam", "x").restore("adam_iter_1.solverstate")
    os.rename("moved.caffemodel", "adam_iter_1.caffemodel")
    (folder / "adam_iter_1.resume.json").write_text('{"format": "something else"}')
    with pytest.raises(ResumeStateError, match=r"adam_iter_1.resume.json: not a resume state file"):
        make_solver("Adam", "x").restore("adam_iter_1.solverstate")
    (folder / "adam_iter_1.resume.json").write_text('{"format": "msfnet-caffe resume state", "version": 1, '
                                                    '"iter": 7}')
    with pytest.raises(ResumeStateError, match="written at iteration 7, but the solver state is at iteration 1"):
        make_solver("Adam", "x").restore("adam_iter_1.solverstate")


def test_weights_fine_tuning_and_shape_mismatch(folder):
    source = make_solver("SGD", "w")
    source.step(2)
    source.snapshot()
    tuned = Solver(dataclasses.replace(read_solver_parameter("SGD.prototxt"), snapshot_prefix="t"),
                   weights=["w_iter_2.caffemodel"])
    for mine, theirs in zip(tuned.learnable, source.learnable):
        torch.testing.assert_close(mine.parameter, theirs.parameter, rtol=0, atol=0)
    assert tuned.iter == 0
    (folder / "net.prototxt").write_text(NET.replace("num_output: 3", "num_output: 4"))
    with pytest.raises(ValueError, match=r"w_iter_2.caffemodel: cannot copy blob 0 of layer 'conv1': shape "
                                         r"mismatch: the net's shape is 4 2 3 3 \(72\), the weights file's shape is "
                                         r"3 2 3 3 \(54\)"):
        Solver(dataclasses.replace(read_solver_parameter("SGD.prototxt"), snapshot_prefix="t"),
               weights=["w_iter_2.caffemodel"])
