"""Caffe's update rules (``ComputeUpdateValue`` of SGDSolver and its subclasses), op for op in float32.

Each rule turns the regularised gradient ``g`` of one learnable parameter into the value the Net subtracts
(``w −= update``), with ``lr = rate · lr_mult`` (the local rate) and its history blobs ``h``:

- **SGD**: h = momentum·h + lr·g; update = h.
- **Nesterov**: h' = momentum·h + lr·g; update = (1 + momentum)·h' − momentum·h.
- **AdaGrad**: h += g²; update = lr · g / (sqrt(h) + delta). momentum must be 0.
- **RMSProp**: h = rms_decay·h + (1 − rms_decay)·g²; update = lr · g / (sqrt(h) + delta). momentum must be 0.
- **AdaDelta** (h₁ gradients, h₂ updates; momentum is the decay): h₁ = m·h₁ + (1 − m)·g²;
  u = g · sqrt((h₂ + delta) / (h₁ + delta)); h₂ = m·h₂ + (1 − m)·u²; update = lr·u.
- **Adam** (h₁ = m, h₂ = v, β₁ = momentum, β₂ = momentum2, t = iter + 1): m = β₁·m + (1 − β₁)·g;
  v = β₂·v + (1 − β₂)·g²; update = lr · sqrt(1 − β₂ᵗ) / (1 − β₁ᵗ) · m / (sqrt(v) + delta), the correction
  computed in double and rounded to float32 (``pow(float, int)`` is a double in C++). delta sits outside the
  square root and is not bias-corrected (unlike ``torch.optim.Adam``).

The arithmetic follows Caffe's CPU code: ``caffe_cpu_axpby(a, x, b, y)`` is ``sscal`` then ``saxpy``, i.e.
fl(fl(b·y) + fl(a·x)) with every product rounded (no fused multiply-add); the constants (1 − β₁, 1 + momentum,
…) are float32 values. History blobs are ordered as Caffe's ``history_``: the first history of every
parameter, then (AdaDelta, Adam) the second of every parameter — the order of a ``.solverstate``.

Two paths compute the Solver's update of a parameter. ``reference_update`` (iter_size scaling, regularisation,
then ``update_value``) is the reference: whole-tensor torch operations, written to read like Caffe's code.
``fused_update`` does the same arithmetic and ``w −= update`` in one pass of the C++ kernel
``msfnet_caffe.ops.solver_update_``, bit for bit the reference's result (``tests/test_solver_fused_update.py``);
the Solver chooses between them (see :class:`~msfnet_caffe.solver.Solver`).
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from typing import ClassVar

import numpy as np
import torch

from msfnet_caffe.ops.solver_update import solver_update_
from msfnet_caffe.proto import Params, SchemaError, to_float32

__all__ = ["UPDATE_RULES", "AdaDelta", "AdaGrad", "Adam", "Nesterov", "RMSProp", "SGD", "UpdateRule"]


def _sqrt(x: torch.Tensor) -> torch.Tensor:
    """Correctly rounded square root (Caffe's ``caffe_powx(x, 0.5)``, glibc's powf): torch's float32 CPU sqrt
    is not (1 ulp off for about 0.7 % of inputs with AVX-512); the float64 root rounded to float32 is."""
    return torch.sqrt(x.to(torch.float64)).to(x.dtype)


def _axpby(alpha: float, x: torch.Tensor, beta: float, y: torch.Tensor) -> torch.Tensor:
    """Caffe's ``caffe_cpu_axpby`` in place on ``y``: y = fl(fl(beta·y) + fl(alpha·x))."""
    return y.mul_(beta).add_(x * alpha)


def _require_zero_momentum(params: Params, type_name: str) -> None:
    if params.momentum != 0:
        raise SchemaError(params.location_of("momentum"), f"Momentum cannot be used with {type_name} (momentum "
                                                          f"{params.momentum:g}; Caffe CHECKs that it is 0)")


class UpdateRule:
    """Base class: the history blobs of one solver type and its ``ComputeUpdateValue``.

    Subclasses declare ``type_name`` (SolverParameter.type), ``histories`` (history blobs per parameter),
    ``uses`` (the SolverParameter fields the rule reads, for the ignored-field warnings) and ``fused`` (whether
    the C++ kernel implements ``type_name``'s arithmetic, so that :meth:`fused_update` may stand in for
    :meth:`reference_update`; a subclass that changes :meth:`update_value` must set it False), and may override
    :meth:`check` for Caffe's constructor CHECKs.
    """

    type_name: ClassVar[str] = ""
    histories: ClassVar[int] = 1
    uses: ClassVar[frozenset[str]] = frozenset()
    fused: ClassVar[bool] = False

    def __init__(self, params: Params, parameters: Sequence[torch.Tensor]):
        self.momentum = to_float32(params.momentum)
        self.delta = to_float32(params.delta)
        self.count = len(parameters)
        self.history: list[torch.Tensor] = [torch.zeros_like(p, memory_format=torch.contiguous_format).detach()
                                            for _ in range(self.histories) for p in parameters]

    @classmethod
    def check(cls, params: Params) -> None:
        """Caffe's CHECKs of this solver type (SchemaError at the offending field)."""

    def update_value(self, index: int, diff: torch.Tensor, local_rate: float, iteration: int) -> torch.Tensor:
        """The update of parameter ``index`` (to subtract) from its regularised gradient ``diff``."""
        raise NotImplementedError

    def histories_of(self, index: int) -> list[torch.Tensor]:
        """Parameter ``index``'s history blobs (first, then second)."""
        return [self.history[k * self.count + index] for k in range(self.histories)]

    def step_rate(self, local_rate: float, iteration: int) -> float:
        """The factor of the update's last product: the local rate (Adam: times its bias correction)."""
        return local_rate

    def reference_update(self, index: int, weight: torch.Tensor, diff: torch.Tensor, *, local_rate: float,
                         iteration: int, diff_scale: float, regularization: str, local_decay: float) -> torch.Tensor:
        """The reference path of the Solver's update of parameter ``index`` (SGDSolver's Normalize, Regularize,
        ComputeUpdateValue): ``diff`` (the raw gradient, modified in place) × ``diff_scale`` (1 / iter_size)
        when that is not 1, + ``local_decay`` · w (``regularization`` L2) or · sign(w) (L1; sign(0) = 0) when
        local_decay is not 0; returns :meth:`update_value` of it. The caller subtracts the update from
        ``weight`` (Net::Update)."""
        if diff_scale != 1:
            diff.mul_(diff_scale)
        if local_decay:
            source = weight if regularization == "L2" else torch.sign(weight)
            diff.add_(source * local_decay)
        return self.update_value(index, diff, local_rate, iteration)

    def fused_update(self, indices: Sequence[int], weights: Sequence[torch.Tensor], diffs: Sequence[torch.Tensor],
                     *, local_rates: Sequence[float], local_decays: Sequence[float], iteration: int,
                     diff_scale: float, regularization: str) -> None:
        """:meth:`reference_update` and ``weight −= update`` for the parameters ``indices`` (``weights[k]``,
        ``diffs[k]``, ``local_rates[k]``, ``local_decays[k]`` of parameter ``indices[k]``), all in one call of
        the C++ kernel, one pass over each, with the same bits; the update values are left in the diffs. Only
        for rules with ``fused``; each parameter's tensors must satisfy
        :func:`msfnet_caffe.ops.fused_update_applies`."""
        histories = [self.histories_of(index) for index in indices]
        solver_update_(weights, diffs, [h[0] for h in histories], [h[1] for h in histories if len(h) > 1],
                       rule=self.type_name, regularization=regularization, diff_scale=diff_scale,
                       local_decays=local_decays,
                       local_rates=[self.step_rate(rate, iteration) for rate in local_rates],
                       **self._fused_constants())

    def _fused_constants(self) -> dict[str, float]:
        """The SolverParameter values the kernel reads for this rule (float32 values)."""
        return {"momentum": self.momentum, "delta": self.delta}


class SGD(UpdateRule):
    type_name = "SGD"
    fused = True
    uses = frozenset({"momentum"})

    def update_value(self, index, diff, local_rate, iteration):
        return _axpby(local_rate, diff, self.momentum, self.history[index])


class Nesterov(UpdateRule):
    type_name = "Nesterov"
    fused = True
    uses = frozenset({"momentum"})

    def update_value(self, index, diff, local_rate, iteration):
        previous = self.history[index].clone()
        history = _axpby(local_rate, diff, self.momentum, self.history[index])
        return _axpby(to_float32(np.float32(1) + np.float32(self.momentum)), history, -self.momentum, previous)


class AdaGrad(UpdateRule):
    type_name = "AdaGrad"
    fused = True
    uses = frozenset({"delta"})

    @classmethod
    def check(cls, params):
        _require_zero_momentum(params, cls.type_name)

    def update_value(self, index, diff, local_rate, iteration):
        history = self.history[index].add_(diff * diff)
        return (diff / (_sqrt(history) + self.delta)) * local_rate


class RMSProp(UpdateRule):
    type_name = "RMSProp"
    fused = True
    uses = frozenset({"delta", "rms_decay"})

    def __init__(self, params, parameters):
        super().__init__(params, parameters)
        self.rms_decay = to_float32(params.rms_decay)

    @classmethod
    def check(cls, params):
        _require_zero_momentum(params, cls.type_name)
        if not 0 <= params.rms_decay < 1:
            raise SchemaError(params.location_of("rms_decay"), f"rms_decay should lie between 0 and 1, got "
                                                               f"{params.rms_decay:g}")

    def _fused_constants(self):
        return {**super()._fused_constants(), "rms_decay": self.rms_decay}

    def update_value(self, index, diff, local_rate, iteration):
        keep = to_float32(np.float32(1) - np.float32(self.rms_decay))
        history = _axpby(keep, diff * diff, self.rms_decay, self.history[index])
        return (diff / (_sqrt(history) + self.delta)) * local_rate


class AdaDelta(UpdateRule):
    type_name = "AdaDelta"
    fused = True
    histories = 2
    uses = frozenset({"momentum", "delta"})

    def update_value(self, index, diff, local_rate, iteration):
        keep = to_float32(np.float32(1) - np.float32(self.momentum))
        gradients = _axpby(keep, diff * diff, self.momentum, self.history[index])
        updates = self.history[self.count + index]
        step = diff * _sqrt((updates + self.delta) / (gradients + self.delta))
        _axpby(keep, step * step, self.momentum, updates)
        return step * local_rate


class Adam(UpdateRule):
    type_name = "Adam"
    fused = True
    histories = 2
    uses = frozenset({"momentum", "momentum2", "delta"})

    def __init__(self, params, parameters):
        super().__init__(params, parameters)
        self.momentum2 = to_float32(params.momentum2)

    def step_rate(self, local_rate, iteration):
        t = iteration + 1
        correction = np.float32(math.sqrt(1.0 - self.momentum2 ** t) / (1.0 - self.momentum ** t))
        return to_float32(np.float32(local_rate) * correction)

    def _fused_constants(self):
        return {**super()._fused_constants(), "momentum2": self.momentum2}

    def update_value(self, index, diff, local_rate, iteration):
        beta1, beta2 = self.momentum, self.momentum2
        m = _axpby(to_float32(np.float32(1) - np.float32(beta1)), diff, beta1, self.history[index])
        v = _axpby(to_float32(np.float32(1) - np.float32(beta2)), diff * diff, beta2, self.history[self.count + index])
        return (m / (_sqrt(v) + self.delta)) * self.step_rate(local_rate, iteration)


# SolverParameter.type -> rule (Caffe's SolverRegistry).
UPDATE_RULES: dict[str, type[UpdateRule]] = {cls.type_name: cls for cls in
                                             (SGD, Nesterov, AdaGrad, RMSProp, AdaDelta, Adam)}
