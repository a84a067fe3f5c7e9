"""The fused solver update (``torch.ops.msfnet_caffe.solver_update_``, csrc/solver_update*.cpp) against the
reference path (the rules' ``reference_update``: whole-tensor torch operations), bit for bit: every rule, L2 /
L1 / no weight decay, iter_size scaling, many sizes around the vector widths, several iterations (Adam's bias
correction), large, tiny, subnormal and signed-zero values, every instruction set and thread count; the
Solver's choice between the two paths; the operator's argument checks and fake kernel; and the kernels'
machine code, which must hold no fused multiply-add (each product is rounded on its own in the reference)."""
from __future__ import annotations

import platform
import re
import shutil
import subprocess

import numpy as np
import pytest
import torch

from msfnet_caffe import ops
from msfnet_caffe.ops import _library
from msfnet_caffe.solver import Solver, read_solver_parameter

pytestmark = pytest.mark.usefixtures("one_thread")

RULE_SETTINGS = {
    "SGD": "momentum: 0.9",
    "Nesterov": "momentum: 0.95",
    "AdaGrad": "delta: 1e-6",
    "RMSProp": "rms_decay: 0.98 delta: 1e-6",
    "AdaDelta": "momentum: 0.95 delta: 1e-6",
    "Adam": "momentum: 0.9 momentum2: 0.999 delta: 1e-8",
}
RULES = list(RULE_SETTINGS)
# Histories that are sums of squares (a negative value there would be NaN's business, tested apart).
SQUARE_HISTORIES = {"SGD": (), "Nesterov": (), "AdaGrad": (0,), "RMSProp": (0,), "AdaDelta": (0, 1), "Adam": (1,)}

# Around the vector widths (4, 8 and 16 floats), a 3-D blob, and across the kernel's 32768-element tasks.
SHAPES = [(0,), (1,), (2,), (3,), (4,), (5,), (7,), (8,), (9,), (15,), (16,), (17,), (31,), (32,), (33,), (63,),
          (64,), (65,), (127,), (3, 5, 7), (1000,), (2 * 32768 + 5,)]
f32 = np.float32


def _rule(type_name: str, shapes, settings: str | None = None):
    """A fresh UpdateRule of ``type_name`` for parameters of ``shapes`` (histories zero)."""
    spec = read_solver_parameter(f'type: "{type_name}" {RULE_SETTINGS[type_name] if settings is None else settings} '
                                 f'base_lr: 0.05 lr_policy: "fixed" net: "unused.prototxt"')
    return spec.update_rule(spec.params, [torch.empty(shape) for shape in shapes])


def _bits(t: torch.Tensor) -> torch.Tensor:
    return t.detach().contiguous().view(torch.int32)


def _assert_same_bits(got: torch.Tensor, want: torch.Tensor, what: str, nan_payloads: bool = True) -> None:
    """Same bits in every element; with ``nan_payloads`` False, NaN where the other is NaN, whatever its sign
    and payload (where two different NaNs meet in a sum, the one x86 returns depends on the operand order
    the compiler chose, here and inside torch's own kernels)."""
    assert got.shape == want.shape and got.dtype == want.dtype, f"{what}: {got.shape}/{got.dtype} vs " \
                                                                 f"{want.shape}/{want.dtype}"
    differ = (_bits(got) != _bits(want)).reshape(-1)
    if not nan_payloads:
        differ &= ~(got.isnan() & want.isnan()).reshape(-1)
    if differ.any():
        first = int(differ.nonzero()[0])
        raise AssertionError(f"{what}: {int(differ.sum())} of {differ.numel()} elements differ; first at flat index "
                             f"{first}: {got.reshape(-1)[first].item()!r} (fused) vs "
                             f"{want.reshape(-1)[first].item()!r} (reference)")


def _random_histories(rule, generator):
    with torch.no_grad():
        for k, history in enumerate(rule.history):
            value = torch.randn(history.shape, generator=generator)
            if k // rule.count in SQUARE_HISTORIES[rule.type_name]:
                value = value.abs()
            history.copy_(value)


def _run_both(type_name, shapes, *, weights, diffs_per_iteration, histories=None, settings=None,
              regularization="L2", local_decays, diff_scale=1.0, local_rates, first_iteration=0, nan_payloads=True):
    """Runs the reference and the fused update over the iterations from the same state; asserts equal bits of
    the weights, histories and update values after every iteration."""
    reference, fused = _rule(type_name, shapes, settings), _rule(type_name, shapes, settings)
    if histories is not None:
        with torch.no_grad():
            for a, b, h in zip(reference.history, fused.history, histories, strict=True):
                a.copy_(h)
                b.copy_(h)
    reference_weights = [w.clone() for w in weights]
    fused_weights = [w.clone() for w in weights]
    indices = list(range(len(shapes)))
    for step, diffs in enumerate(diffs_per_iteration):
        iteration = first_iteration + step
        shared = {"iteration": iteration, "diff_scale": diff_scale, "regularization": regularization}
        updates = []
        for index, diff in enumerate(diffs):
            update = reference.reference_update(index, reference_weights[index], diff.clone(),
                                                local_rate=local_rates[index], local_decay=local_decays[index],
                                                **shared)
            reference_weights[index].sub_(update)
            updates.append(update)
        fused_diffs = [diff.clone() for diff in diffs]
        assert fused.fused and all(ops.fused_update_applies(fused_weights[i], fused_diffs[i],
                                                            *fused.histories_of(i)) for i in indices)
        # All parameters in one call, as the Solver makes it.
        fused.fused_update(indices, fused_weights, fused_diffs, local_rates=local_rates, local_decays=local_decays,
                           **shared)
        for index in indices:
            where = f"{type_name} {regularization} iteration {iteration} parameter {index} {shapes[index]}"
            _assert_same_bits(fused_weights[index], reference_weights[index], f"{where}: weight", nan_payloads)
            _assert_same_bits(fused_diffs[index], updates[index], f"{where}: update value", nan_payloads)
            for k, (got, want) in enumerate(zip(fused.histories_of(index), reference.histories_of(index))):
                _assert_same_bits(got, want, f"{where}: history {k}", nan_payloads)


def _float32(values) -> list[float]:
    return [float(f32(v)) for v in values]


@pytest.mark.parametrize("type_name", RULES)
@pytest.mark.parametrize("regularization,weight_decay", [("L2", 0.01), ("L1", 0.003), ("L2", 0.0)])
@pytest.mark.parametrize("iter_size", [1, 3, 4])
def test_fused_update_gives_the_reference_bits(type_name, regularization, weight_decay, iter_size):
    generator = torch.Generator().manual_seed(100 * RULES.index(type_name) + 10 * iter_size + len(regularization)
                                              + int(weight_decay * 1000))
    weights = [torch.randn(shape, generator=generator) for shape in SHAPES]
    weights[5].view(-1)[:2] = 0  # sign(0) = 0 in L1
    diffs = [[torch.randn(shape, generator=generator) * 10 ** (it - 2) for shape in SHAPES] for it in range(4)]
    # decay_mult 0 (no regularisation at all) and lr_mult 0 (rate 0) for some parameters, as Caffe's biases.
    local_decays = _float32(f32(weight_decay) * f32(1 if i % 3 else 0) for i in range(len(SHAPES)))
    local_rates = _float32(f32(0.05) * f32((1, 2, 0.5, 0)[i % 4]) for i in range(len(SHAPES)))
    rule = _rule(type_name, SHAPES)
    _random_histories(rule, generator)
    _run_both(type_name, SHAPES, weights=weights, diffs_per_iteration=diffs, histories=rule.history,
              regularization=regularization, local_decays=local_decays,
              diff_scale=float(f32(1) / f32(iter_size)), local_rates=local_rates)


@pytest.mark.parametrize("type_name", RULES)
def test_every_isa_and_thread_count_gives_the_reference_bits(type_name, isa):
    generator = torch.Generator().manual_seed(11)
    shapes = [(2 * 32768 + 5,), (33,), (1,)]
    weights = [torch.randn(shape, generator=generator) for shape in shapes]
    diffs = [[torch.randn(shape, generator=generator) for shape in shapes] for _ in range(2)]
    previous = torch.get_num_threads()
    try:
        for threads in (1, 2, 3):
            torch.set_num_threads(threads)
            _run_both(type_name, shapes, weights=weights, diffs_per_iteration=diffs, regularization="L2",
                      local_decays=_float32([0.01] * 3), diff_scale=0.5, local_rates=_float32([0.05] * 3))
    finally:
        torch.set_num_threads(previous)


# Every combination of these, as weights, gradients and histories: signed zeros, subnormals (the smallest and
# one near the normal range), tiny, ordinary, huge and near-overflow values.
SPECIAL = _float32([0.0, -0.0, 1.4e-45, -1.4e-45, 3e-39, -1e-40, 1.1754944e-38, 1e-30, -1e-20, 1e-3, -0.5, 1.0,
                    3.0, -7.25, 1e10, -1e20, 1e30, 3e38, -3.4028235e38])


def _special_grid():
    """Flat tensors holding every (weight, diff, history) triple of SPECIAL values."""
    values = torch.tensor(SPECIAL)
    w, g, h = torch.meshgrid(values, values, values, indexing="ij")
    return w.reshape(-1).clone(), g.reshape(-1).clone(), h.reshape(-1).clone()


@pytest.mark.parametrize("type_name", RULES)
@pytest.mark.parametrize("regularization", ["L2", "L1"])
def test_extreme_values_give_the_reference_bits(type_name, regularization):
    weight, diff, history = _special_grid()
    shape = weight.shape
    rule = _rule(type_name, [shape])
    histories = [history.abs() if k in SQUARE_HISTORIES[type_name] else history.clone()
                 for k in range(rule.histories)]
    if rule.histories == 2:
        histories[1] = histories[1].flip(0)  # another pairing for the second history
    # Zero, tiny, subnormal and huge rates and decays; iterations 0 and 1000 (Adam's correction near 1 / 0.1
    # and near 1).
    for local_rate, local_decay in [(0.05, 0.0005), (1e-30, 1e20), (1e-42, 1e-42), (0.0, 0.5), (3e38, 1.0)]:
        for first_iteration in (0, 1000):
            _run_both(type_name, [shape], weights=[weight], diffs_per_iteration=[[diff], [diff.flip(0)]],
                      histories=histories, regularization=regularization, local_decays=_float32([local_decay]),
                      diff_scale=float(f32(1) / f32(3)), local_rates=_float32([local_rate]),
                      first_iteration=first_iteration)


@pytest.mark.parametrize("type_name", RULES)
def test_infinities_and_nans_give_the_reference_bits(type_name):
    """Same bits, except that a NaN's sign and payload may differ (see _assert_same_bits)."""
    values = torch.tensor(_float32([0.0, -0.0, 1.0, -2.0, 1e30, float("inf"), float("-inf"), float("nan")]))
    w, g, h = (t.reshape(-1).clone() for t in torch.meshgrid(values, values, values, indexing="ij"))
    rule = _rule(type_name, [w.shape])
    histories = [h.clone() for _ in range(rule.histories)]
    _run_both(type_name, [w.shape], weights=[w], diffs_per_iteration=[[g]], histories=histories,
              regularization="L2", local_decays=_float32([0.01]), diff_scale=0.5, local_rates=_float32([0.05]),
              nan_payloads=False)
    _run_both(type_name, [w.shape], weights=[w], diffs_per_iteration=[[g]], histories=histories,
              regularization="L1", local_decays=_float32([0.01]), diff_scale=1.0, local_rates=_float32([0.05]),
              nan_payloads=False)


# --- the Solver's choice ----------------------------------------------------------------------------------------

NET = """
  name: "two_convs"
  layer { name: "data" type: "Input" top: "data" top: "target"
          input_param { shape { dim: 2 dim: 3 dim: 9 dim: 11 } shape { dim: 2 dim: 5 dim: 9 dim: 11 } } }
  layer { name: "conv1" type: "Convolution" bottom: "data" top: "conv1"
          param { lr_mult: 1 decay_mult: 1 } param { lr_mult: 2 decay_mult: 0 }
          convolution_param { num_output: 7 kernel_size: 3 pad: 1 weight_filler { type: "gaussian" std: 0.3 }
                              bias_filler { type: "gaussian" std: 1 } } }
  layer { name: "relu1" type: "ReLU" bottom: "conv1" top: "conv1" }
  layer { name: "conv2" type: "Convolution" bottom: "conv1" top: "conv2"
          param { lr_mult: 1 decay_mult: 1 } param { lr_mult: 0 decay_mult: 0 }
          convolution_param { num_output: 5 kernel_size: 3 pad: 1 weight_filler { type: "gaussian" std: 0.3 } } }
  layer { name: "scale" type: "Scale" bottom: "conv2" top: "scaled" param { lr_mult: 0.5 decay_mult: 3 }
          scale_param { filler { type: "gaussian" std: 1 } } }
  layer { name: "loss" type: "EuclideanLoss" bottom: "scaled" bottom: "target" top: "loss" }
"""


def _solver(type_name: str, regularization: str, fused_update: bool) -> Solver:
    generator = torch.Generator().manual_seed(5)
    feeds = [{"data": torch.randn(2, 3, 9, 11, generator=generator),
              "target": torch.randn(2, 5, 9, 11, generator=generator)} for _ in range(4)]
    text = (f'type: "{type_name}" {RULE_SETTINGS[type_name]} base_lr: 0.05 lr_policy: "step" gamma: 0.5 '
            f'stepsize: 2 max_iter: 10 iter_size: 2 weight_decay: 0.004 regularization_type: "{regularization}" '
            f"snapshot_after_train: false random_seed: 7 net_param {{ {NET} }}")
    return Solver(text, train_feed=lambda k, j: feeds[(2 * k + j) % 4], device="cpu", fused_update=fused_update)


@pytest.mark.parametrize("type_name", RULES)
@pytest.mark.parametrize("regularization", ["L2", "L1"])
def test_solver_trains_to_the_same_bits_on_both_paths(type_name, regularization):
    fused, reference = _solver(type_name, regularization, True), _solver(type_name, regularization, False)
    for _ in range(3):
        fused.step(1)
        reference.step(1)
        assert all(fused.uses_fused_update(i, torch.zeros_like(info.parameter))
                   for i, info in enumerate(fused.learnable))
        assert not any(reference.uses_fused_update(i, torch.zeros_like(info.parameter))
                       for i, info in enumerate(reference.learnable))
        for a, b in zip(fused.learnable, reference.learnable, strict=True):
            _assert_same_bits(a.parameter, b.parameter, f"{type_name} iteration {fused.iter} {a.layer}[{a.index}]")
        for k, (a, b) in enumerate(zip(fused.history, reference.history, strict=True)):
            _assert_same_bits(a, b, f"{type_name} iteration {fused.iter} history {k}")
        # What a snapshot_diff snapshot writes.
        for k, (a, b) in enumerate(zip(fused._diffs, reference._diffs, strict=True)):
            _assert_same_bits(a, b, f"{type_name} iteration {fused.iter} update value {k}")


def test_solver_switches_paths_between_iterations():
    switching, reference = _solver("Adam", "L2", True), _solver("Adam", "L2", False)
    for fused_update in (True, False, True, True):
        switching.fused_update = fused_update
        switching.step(1)
        reference.step(1)
    for a, b in zip(switching.learnable, reference.learnable, strict=True):
        _assert_same_bits(a.parameter, b.parameter, f"{a.layer}[{a.index}]")


def test_a_strided_gradient_takes_the_reference_path():
    fused, reference = _solver("Adam", "L2", True), _solver("Adam", "L2", False)
    weight = fused.learnable[0].parameter
    strided = torch.randn(tuple(reversed(weight.shape))).permute(3, 2, 1, 0)  # weight's shape, not contiguous
    assert strided.shape == weight.shape and not strided.is_contiguous()
    assert not fused.uses_fused_update(0, strided)
    assert fused.uses_fused_update(1, torch.zeros_like(fused.learnable[1].parameter))
    for solver in (fused, reference):
        for info in solver.learnable:
            info.parameter.grad = torch.ones_like(info.parameter)
        solver.learnable[0].parameter.grad = strided.clone()
        solver.apply_update()
    for a, b in zip(fused.learnable, reference.learnable, strict=True):
        _assert_same_bits(a.parameter, b.parameter, f"{a.layer}[{a.index}]")


def test_the_rule_for_the_fused_path():
    w = torch.zeros(4, 3)
    assert ops.fused_update_applies(w, torch.zeros(4, 3), torch.zeros(4, 3), None)
    assert ops.fused_update_applies(torch.nn.Parameter(w), torch.zeros(4, 3))
    assert not ops.fused_update_applies(w.double(), torch.zeros(4, 3, dtype=torch.float64))  # float64
    assert not ops.fused_update_applies(w, torch.zeros(3, 4).t())  # strided
    assert not ops.fused_update_applies(w, torch.zeros(12))  # another shape
    assert not ops.fused_update_applies(w, torch.zeros(4, 3, device="meta"))  # not on the CPU (as CUDA)
    assert not ops.fused_update_applies()


# --- the operator -----------------------------------------------------------------------------------------------

def _call(weight, diff, history, history2=None, rule="SGD", regularization="L2"):
    """The operator on one parameter."""
    ops.solver_update_([weight], [diff], [history], [] if history2 is None else [history2], rule=rule,
                       regularization=regularization, diff_scale=1.0, local_decays=[0.01], local_rates=[0.1],
                       momentum=0.9, momentum2=0.999, delta=1e-8)


def _z(*shape, **kwargs):
    return torch.zeros(*shape, **kwargs)


@pytest.mark.parametrize("arguments,error,words", [
    ((_z(2, 3), _z(2, 3, dtype=torch.float64), _z(2, 3)), TypeError,
     ["diffs[0]", "float32", "Double", "[2, 3]"]),
    ((_z(2, 3, dtype=torch.float64), _z(2, 3), _z(2, 3)), TypeError, ["weights[0]", "float32"]),
    ((_z(2, 3), _z(2, 3), _z(2, 3, dtype=torch.float16)), TypeError, ["histories[0]", "float32", "Half"]),
    ((_z(2, 3), _z(3, 2), _z(2, 3)), ValueError, ["diffs[0]", "weights[0]'s shape [2, 3]", "[3, 2]"]),
    ((_z(2, 3), _z(2, 3), _z(6)), ValueError, ["histories[0]", "weights[0]'s shape"]),
    ((_z(2, 3), _z(3, 2).t(), _z(2, 3)), ValueError, ["diffs[0]", "contiguous", "strides"]),
    ((_z(2, 3), _z(2, 3), _z(2, 3), _z(2, 3)), ValueError, ["SGD", "histories2", "empty"]),
])
def test_the_operator_rejects_bad_tensors(arguments, error, words):
    with pytest.raises(error) as caught:
        _call(*arguments)
    for word in words:
        assert word in str(caught.value)


def test_the_operator_rejects_shared_memory_and_bad_names():
    w, h = _z(5), _z(5)

    def either_order(a: str, b: str) -> str:
        a, b = re.escape(a), re.escape(b)
        return f"({a} and {b}|{b} and {a}) share memory; the update writes both"

    with pytest.raises(ValueError, match=either_order("weights[0]", "diffs[0]")):
        _call(w, w, h)
    with pytest.raises(ValueError, match=either_order("diffs[0]", "histories[0]")):
        _call(w, h, h)
    with pytest.raises(ValueError, match=either_order("histories[0]", "histories2[0]")):
        _call(w, _z(5), h, h, rule="Adam")
    with pytest.raises(ValueError, match=either_order("weights[0]", "weights[1]")):  # across parameters
        ops.solver_update_([w, w[1:3]], [_z(5), _z(2)], [_z(5), _z(2)], rule="SGD", regularization="L2",
                           diff_scale=1.0, local_decays=[0.0, 0.0], local_rates=[0.1, 0.1])
    with pytest.raises(ValueError, match="Adam keeps two history blobs; histories2 must have one entry per "
                                         r"parameter \(1\), got 0"):
        _call(w, _z(5), h, rule="Adam")
    with pytest.raises(ValueError, match="one entry per parameter; got 1, 1, 1, 2 and 1"):
        ops.solver_update_([w], [_z(5)], [h], rule="SGD", regularization="L2", diff_scale=1.0,
                           local_decays=[0.0, 0.0], local_rates=[0.1])
    with pytest.raises(ValueError, match="rule must be one of .*; got 'adam'"):
        _call(w, _z(5), h, rule="adam")
    with pytest.raises(ValueError, match="regularization must be L2 or L1, got 'L3'"):
        _call(w, _z(5), h, regularization="L3")


def test_one_call_for_many_parameters_gives_the_bits_of_one_call_each():
    generator = torch.Generator().manual_seed(3)
    shapes = [(70001,), (0,), (5,), (40000,), (1,)]
    start = [[torch.randn(shape, generator=generator) for shape in shapes] for _ in range(4)]  # w, g, m, v
    together, alone = [[t.clone() for t in ts] for ts in start], [[t.clone() for t in ts] for ts in start]
    constants = {"rule": "Adam", "regularization": "L1", "diff_scale": 0.5, "momentum": 0.9, "momentum2": 0.999,
                 "delta": 1e-8}
    rates, decays = _float32([0.1, 0.2, 0.3, 0.4, 0.5]), _float32([0.0, 0.01, 0.02, 0.0, 0.03])
    previous = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        ops.solver_update_(*together, local_decays=decays, local_rates=rates, **constants)
        for i in range(len(shapes)):
            ops.solver_update_(*([ts[i]] for ts in alone), local_decays=[decays[i]], local_rates=[rates[i]],
                               **constants)
    finally:
        torch.set_num_threads(previous)
    for name, got, want in zip(("weight", "update value", "m", "v"), together, alone):
        for i, (a, b) in enumerate(zip(got, want)):
            _assert_same_bits(a, b, f"{name} {i}")


def test_the_operator_bumps_the_version_counters_of_what_it_writes():
    weight = torch.nn.Parameter(torch.randn(6))
    saved = (weight * weight).sum()  # saves weight for its backward pass
    diff, m, v = torch.randn(6), torch.zeros(6), torch.zeros(6)
    with torch.no_grad():
        _call(weight, diff, m, v, rule="Adam")
    assert (weight._version, diff._version, m._version, v._version) == (1, 1, 1, 1)
    with pytest.raises(RuntimeError, match="modified by an inplace operation"):
        saved.backward()


def test_the_fake_kernel_checks_and_returns_nothing():
    from torch._subclasses.fake_tensor import FakeTensorMode

    with FakeTensorMode():
        w, g, h = torch.empty(4, 3), torch.empty(4, 3), torch.empty(4, 3)
        assert torch.ops.msfnet_caffe.solver_update_([w], [g], [h], [h.clone()], "Adam", "L2", 1.0, [0.0], [0.1],
                                                     0.9, 0.999, 0.0, 1e-8) is None
        with pytest.raises(ValueError, match=r"histories\[0\] must have weights\[0\]'s shape"):
            torch.ops.msfnet_caffe.solver_update_([w], [g], [torch.empty(12)], [], "SGD", "L2", 1.0, [0.0], [0.1],
                                                  0.9, 0.0, 0.0, 0.0)
        with pytest.raises(TypeError, match=r"diffs\[0\] must be float32"):
            torch.ops.msfnet_caffe.solver_update_([w], [g.double()], [h], [], "SGD", "L2", 1.0, [0.0], [0.1], 0.9,
                                                  0.0, 0.0, 0.0)


def test_the_operator_passes_torch_s_opcheck():
    generator = torch.Generator().manual_seed(0)
    args = [torch.randn(37, generator=generator), torch.randn(37, generator=generator),
            torch.rand(37, generator=generator), torch.rand(37, generator=generator)]
    torch.library.opcheck(torch.ops.msfnet_caffe.solver_update_.default,
                          ([args[0]], [args[1]], [args[2]], [args[3]], "Adam", "L2", 0.5, [0.01], [0.1], 0.9, 0.999,
                           0.0, 1e-8),
                          test_utils=("test_schema", "test_faketensor"))


# --- the machine code -------------------------------------------------------------------------------------------

def test_the_kernels_hold_no_fused_multiply_add():
    """The compiler may not contract a product and a sum into an FMA anywhere in the update kernels: the
    reference rounds both. (solver_update_kernels.cpp turns contraction off; this is the check that it took.)"""
    objdump = shutil.which("objdump")
    if objdump is None:
        pytest.skip("objdump is not installed")
    listing = subprocess.run([objdump, "-d", "--no-show-raw-insn", "-C", _library.load_library()],
                             capture_output=True, text=True, check=True).stdout
    functions = re.split(r"\n(?=[0-9a-f]+ <)", listing)
    # The range kernels and the helpers they inline (in case a compiler keeps one out of line).
    kernels = [f for f in functions
               if re.search(r"::(update_range|update_lanes)<|::(square_root|sign_of|rule_constants)\(",
                            f.split("\n", 1)[0])]
    if not kernels:
        pytest.skip("the library has no symbols for the update kernels (stripped)")
    assert sum("update_range<" in f.split("\n", 1)[0] for f in kernels) >= len(RULES)  # per rule and ISA
    fused = [(f.split("\n", 1)[0], line) for f in kernels for line in f.split("\n")
             if re.search(r"\tv?fn?m(add|sub)|\tfml[as]\b|\tfn?madd\b", line)]
    assert not fused, f"fused multiply-adds in the update kernels: {fused[:5]}"
    if platform.machine() == "x86_64":
        assert any(re.search(r"\tv?sqrtps", f) for f in kernels)  # the vectors' correctly rounded root
