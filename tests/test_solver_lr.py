"""The paper's schedules (prototxt/solver_*.prototxt) at every iteration boundary, and GetLearningRate's state
rules (test_solver_golden.py checks every policy bit for bit against real Caffe)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from msfnet_caffe.solver import LearningRateSchedule, LrPolicy, read_solver_parameter

REPO = Path(__file__).resolve().parent.parent
f32 = np.float32


def schedule_of(name: str):
    spec = read_solver_parameter(REPO / "prototxt" / name)  # reads the parameters only: the net is not built
    return spec, LearningRateSchedule(spec.params, spec.lr_policy)


def _adam_as_in_the_paper(spec, train_net: str):
    p = spec.params
    assert spec.type_name == "Adam" and (p.momentum, p.momentum2) == (f32(0.9), f32(0.999))
    assert spec.train_net.path == train_net  # test_solver_files.py runs it on the data it names


def test_scene_flow_schedule():
    """Adam, lr 1e-4 halved every 100k iterations, stopped at 350k."""
    spec, schedule = schedule_of("solver_sceneflow.prototxt")
    _adam_as_in_the_paper(spec, "prototxt/msfnet_train.prototxt")
    assert spec.lr_policy is LrPolicy.STEP and spec.params.max_iter == 350_000
    boundaries = [0, 99_999, 100_000, 199_999, 200_000, 299_999, 300_000, 349_999]
    expected = [1e-4, 1e-4, 5e-5, 5e-5, 2.5e-5, 2.5e-5, 1.25e-5, 1.25e-5]
    for k, rate in zip(boundaries, expected):
        assert schedule.rate(k) == float(f32(1e-4) * f32(rate / 1e-4)), k  # halving a float32 is exact
        assert schedule.current_step == k // 100_000


def test_kitti_schedule_iteration_by_iteration():
    """Adam, lr 2e-5 halved at 20k and 120k, stopped at 140k; multistep steps once per iteration."""
    spec, schedule = schedule_of("solver_kitti.prototxt")
    _adam_as_in_the_paper(spec, "prototxt/msfnet_train_kitti.prototxt")
    assert spec.lr_policy is LrPolicy.MULTISTEP and spec.params.max_iter == 140_000
    rates = np.array([schedule.rate(k) for k in range(spec.params.max_iter)])
    base = float(f32(2e-5))
    np.testing.assert_array_equal(rates[:20_000], base)
    np.testing.assert_array_equal(rates[20_000:120_000], base / 2)
    np.testing.assert_array_equal(rates[120_000:], base / 4)
    assert schedule.current_step == 2


def test_multistep_advances_by_one_per_call_as_caffe():
    """Caffe's ``if`` (not a loop): a schedule that starts late catches up one step per iteration."""
    spec = read_solver_parameter('net: "n"\nbase_lr: 1\nlr_policy: "multistep"\ngamma: 0.5\nstepvalue: 5\n'
                                 "stepvalue: 6\n")
    schedule = LearningRateSchedule(spec.params, spec.lr_policy, current_step=0)
    assert [schedule.rate(10), schedule.rate(11), schedule.rate(12)] == [0.5, 0.25, 0.25]
    assert schedule.current_step == 2


@pytest.mark.parametrize("policy, fields", [("multistep", "stepvalue: 3 stepvalue: 4 stepvalue: 9"),
                                            ("step", "stepsize: 4"), ("fixed", ""), ("exp", "")])
def test_step_reached_is_the_step_after_the_calls_before_an_iteration(policy, fields):
    # What a snapshot at iteration k holds, for a solver state that lacks it.
    spec = read_solver_parameter(f'net: "n"\nbase_lr: 1\ngamma: 0.5\nlr_policy: "{policy}"\n{fields}\n')
    schedule = LearningRateSchedule(spec.params, spec.lr_policy)
    for k in range(14):
        assert schedule.step_reached(k) == schedule.current_step, k
        schedule.rate(k)


@pytest.mark.parametrize("policy, fields, k, expected", [
    ("inv", "gamma: 0.0001 power: 0.75", 10_000, 0.01 * (1 + 0.0001 * 10_000) ** -0.75),
    ("poly", "power: 2 max_iter: 100", 50, 0.01 * 0.25),
    ("sigmoid", "gamma: 0.1 stepsize: 20", 20, 0.01 * 0.5),
    ("exp", "gamma: 0.99", 100, 0.01 * 0.99 ** 100),
])
def test_policy_values(policy, fields, k, expected):
    spec = read_solver_parameter(f'net: "n"\nbase_lr: 0.01\nlr_policy: "{policy}"\n{fields}\n')
    assert LearningRateSchedule(spec.params, spec.lr_policy).rate(k) == pytest.approx(expected, rel=1e-6)
