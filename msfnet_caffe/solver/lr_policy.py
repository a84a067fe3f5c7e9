"""Caffe's learning-rate policies (``SGDSolver::GetLearningRate``), with Caffe's float32 / float64 rounding.

With ``k`` the iteration (the number of updates done so far), ``base_lr``, ``gamma`` and ``power`` caffe.proto
floats (float32 values):

=============  ==================================================  ==============================================
policy         rate                                                rounding (as Caffe's C++ computes it)
=============  ==================================================  ==============================================
``fixed``      base_lr                                             —
``step``       base_lr · γ^floor(k / stepsize)                     f32(f64(base_lr) · pow(f64(γ), n))
``exp``        base_lr · γ^k                                       f32(f64(base_lr) · pow(f64(γ), k))
``inv``        base_lr · (1 + γ·k)^(−power)                        float32 expression, powf
``multistep``  base_lr · γ^s, s = current_step                     f32(f64(base_lr) · pow(f64(γ), s))
``poly``       base_lr · (1 − k / max_iter)^power                  float32 expression, powf
``sigmoid``    base_lr / (1 + exp(−γ·(k − stepsize)))              float32 expression, expf
=============  ==================================================  ==============================================

``pow(float, int)`` promotes to double in C++, so step / exp / multistep are double products rounded once;
``powf`` / ``expf`` are modelled as the float64 function rounded to float32 (glibc's are correctly rounded).
``multistep`` advances ``current_step`` by one when ``k ≥ stepvalue[current_step]``: Caffe's ``if``, once per
call (one call per iteration), not a loop; ``step`` sets ``current_step = floor(k / stepsize)``. Both are saved
in the solver state. The parse-time checks (:func:`check_policy`) are Caffe's run-time CHECKs, made errors at
the field's ``file:line:column``.
"""
from __future__ import annotations

import enum
import logging
from collections.abc import Callable

import numpy as np

from msfnet_caffe.proto import Params, SchemaError

__all__ = ["LearningRateSchedule", "LrPolicy", "check_policy", "POLICY_FIELDS"]

log = logging.getLogger("msfnet_caffe.solver")

f32 = np.float32
f64 = np.float64


class LrPolicy(enum.Enum):
    """SolverParameter.lr_policy (a string field in caffe.proto, typed here)."""

    FIXED = "fixed"
    STEP = "step"
    EXP = "exp"
    INV = "inv"
    MULTISTEP = "multistep"
    POLY = "poly"
    SIGMOID = "sigmoid"


# The SolverParameter fields each policy reads (besides base_lr); another policy ignores them.
POLICY_FIELDS: dict[str, frozenset[LrPolicy]] = {
    "gamma": frozenset({LrPolicy.STEP, LrPolicy.EXP, LrPolicy.INV, LrPolicy.MULTISTEP, LrPolicy.SIGMOID}),
    "power": frozenset({LrPolicy.INV, LrPolicy.POLY}),
    "stepsize": frozenset({LrPolicy.STEP, LrPolicy.SIGMOID}),
    "stepvalue": frozenset({LrPolicy.MULTISTEP}),
}


def _c_pow(x, y) -> f64:
    """C's pow on doubles (NaN for a negative base with a fractional exponent, as C gives)."""
    with np.errstate(all="ignore"):
        return f64(np.power(f64(x), f64(y)))


def _c_exp(x) -> f64:
    with np.errstate(all="ignore"):
        return f64(np.exp(f64(x)))


def check_policy(params: Params) -> LrPolicy:
    """The typed lr_policy of a SolverParameter, after Caffe's CHECKs on its fields (SchemaError on failure)."""
    where = params.location_of("lr_policy")
    if not params.is_set("lr_policy"):
        raise SchemaError(params.location, "SolverParameter has no lr_policy (one of "
                                           f"{', '.join(p.value for p in LrPolicy)}; Caffe: 'Unknown learning rate "
                                           "policy: ')")
    try:
        policy = LrPolicy(params.lr_policy)
    except ValueError:
        raise SchemaError(where, f"unknown lr_policy \"{params.lr_policy}\" (known: "
                                 f"{', '.join(p.value for p in LrPolicy)})") from None
    if policy in POLICY_FIELDS["gamma"] and params.gamma < 0:
        raise SchemaError(params.location_of("gamma"), f"lr_policy \"{policy.value}\" needs gamma >= 0, got "
                                                       f"{params.gamma:g}")
    if policy is LrPolicy.STEP and params.stepsize <= 0:
        raise SchemaError(params.location_of("stepsize"), f"lr_policy \"step\" needs stepsize > 0, got "
                                                          f"{params.stepsize}")
    if policy is LrPolicy.POLY and params.max_iter <= 0:
        raise SchemaError(params.location_of("max_iter"), f"lr_policy \"poly\" divides by max_iter, which must be "
                                                          f"> 0, got {params.max_iter}")
    if policy is LrPolicy.MULTISTEP:
        values = list(params.stepvalue)
        for previous, value in zip(values, values[1:]):
            if value <= previous:
                raise SchemaError(params.location_of("stepvalue"), f"stepvalue must increase: {value} follows "
                                                                   f"{previous} (values {values})")
    return policy


class LearningRateSchedule:
    """``SGDSolver::GetLearningRate`` with its ``current_step_`` (see the module docstring for the formulas).

    ``rate(k)`` returns the float32 rate at iteration ``k`` as a Python float and, for ``step`` / ``multistep``,
    updates :attr:`current_step` exactly as Caffe does, so call it once per iteration, in order.
    """

    def __init__(self, params: Params, policy: LrPolicy, current_step: int = 0):
        self.policy = policy
        self.current_step = current_step
        self.base_lr = f32(params.base_lr)
        self.gamma = f32(params.gamma)
        self.power = f32(params.power)
        self.stepsize = int(params.stepsize)
        self.stepvalue = tuple(int(v) for v in params.stepvalue)
        self.max_iter = int(params.max_iter)
        rates: dict[LrPolicy, Callable[[int], f32]] = {
            LrPolicy.FIXED: self._fixed, LrPolicy.STEP: self._step, LrPolicy.EXP: self._exp, LrPolicy.INV: self._inv,
            LrPolicy.MULTISTEP: self._multistep, LrPolicy.POLY: self._poly, LrPolicy.SIGMOID: self._sigmoid,
        }
        self._rate = rates[policy]

    def rate(self, iteration: int) -> float:
        return float(self._rate(int(iteration)))

    def step_reached(self, iteration: int) -> int:
        """The :attr:`current_step` after ``rate(0)`` ... ``rate(iteration - 1)``: what a snapshot at
        ``iteration`` holds (for one that lacks it). ``multistep``: the stepvalues ≤ iteration − 1 (they
        increase, so Caffe's ``if`` passes each once); ``step``: ⌊(iteration − 1) / stepsize⌋; else 0."""
        if iteration <= 0:
            return 0
        if self.policy is LrPolicy.MULTISTEP:
            return sum(1 for value in self.stepvalue if value <= iteration - 1)
        if self.policy is LrPolicy.STEP:
            return (iteration - 1) // self.stepsize
        return 0

    def _fixed(self, k: int) -> f32:
        return self.base_lr

    def _step(self, k: int) -> f32:
        self.current_step = k // self.stepsize
        return f32(f64(self.base_lr) * _c_pow(self.gamma, self.current_step))

    def _exp(self, k: int) -> f32:
        return f32(f64(self.base_lr) * _c_pow(self.gamma, k))

    def _inv(self, k: int) -> f32:
        base = f32(f32(1) + self.gamma * f32(k))
        return self.base_lr * f32(_c_pow(base, -self.power))

    def _multistep(self, k: int) -> f32:
        if self.current_step < len(self.stepvalue) and k >= self.stepvalue[self.current_step]:
            self.current_step += 1
            log.info("MultiStep Status: Iteration %d, step = %d", k, self.current_step)
        return f32(f64(self.base_lr) * _c_pow(self.gamma, self.current_step))

    def _poly(self, k: int) -> f32:
        with np.errstate(all="ignore"):
            remaining = f32(f32(1) - f32(k) / f32(self.max_iter))
            return self.base_lr * f32(_c_pow(remaining, self.power))

    def _sigmoid(self, k: int) -> f32:
        with np.errstate(all="ignore"):
            argument = f32(-self.gamma * f32(f32(k) - f32(self.stepsize)))
            return self.base_lr * f32(f32(1) / f32(f32(1) + f32(_c_exp(argument))))
