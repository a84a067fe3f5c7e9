"""The fused solver update as the operator ``torch.ops.msfnet_caffe.solver_update_``: Caffe's ApplyUpdate for a
list of learnable parameters (iter_size normalisation, L2 / L1 regularisation, the update rule's history and
update value, ``w −= update``) in one pass over each parameter, all in one parallel region, by the C++ kernel
of ``csrc/solver_update.cpp``.

It computes bit for bit what the Python reference path of :mod:`msfnet_caffe.solver` computes (the rules'
``reference_update`` in :mod:`msfnet_caffe.solver.update_rules`): every float32 operation
in the same order, each rounded on its own (no fused multiply-add), and the correctly rounded float32 square
root. ``tests/test_solver_fused_update.py`` holds the two paths to the same bits.

When it applies (:func:`fused_update_applies`): every tensor of a parameter on the CPU, float32, contiguous and
of one shape. Elsewhere (CUDA, float64, strided gradients) the Solver runs the reference path; the operator
itself has only a CPU kernel and rejects anything else with an error naming the tensor.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch

from ._library import load_library

_OP = "msfnet_caffe::solver_update_"

FUSED_RULES = frozenset({"SGD", "Nesterov", "AdaGrad", "RMSProp", "AdaDelta", "Adam"})
TWO_HISTORY_RULES = frozenset({"AdaDelta", "Adam"})


def fused_update_applies(*tensors: torch.Tensor | None) -> bool:
    """Whether the fused kernel runs on these tensors of one parameter (weight, diff and the histories; ``None``
    entries are skipped): all on the CPU, float32, contiguous and of the first one's shape. This is the Solver's
    rule for choosing the fused path over the reference path, parameter by parameter."""
    present = [t for t in tensors if t is not None]
    if not present:
        return False
    shape = present[0].shape
    return all(t.device.type == "cpu" and t.dtype == torch.float32 and t.is_contiguous() and t.shape == shape
               for t in present)


def solver_update_(weights: Sequence[torch.Tensor], diffs: Sequence[torch.Tensor],
                   histories: Sequence[torch.Tensor], histories2: Sequence[torch.Tensor] = (), *, rule: str,
                   regularization: str, diff_scale: float, local_decays: Sequence[float],
                   local_rates: Sequence[float], momentum: float = 0.0, momentum2: float = 0.0,
                   rms_decay: float = 0.0, delta: float = 0.0) -> None:
    """The fused update of the parameters ``weights[i]``, in place.

    ``diffs[i]`` holds the gradient on entry and the update value on return (Caffe's diff after
    ComputeUpdateValue); ``weights[i]`` becomes ``weights[i] − update``; ``histories[i]`` (and ``histories2[i]``
    for AdaDelta and Adam; empty for the other rules) advance. ``rule``: the SolverParameter.type (SGD,
    Nesterov, AdaGrad, RMSProp, AdaDelta, Adam); ``regularization``: L2 or L1, added only where
    ``local_decays[i]`` (weight_decay · decay_mult) is not 0; ``diff_scale``: 1 / iter_size (applied when not
    1); ``local_rates[i]``: the factor of the update's last product (rate · lr_mult; Adam: that times the bias
    correction, rounded to float32). Every number must be a float32 value (as the rules' constants are): the
    kernel converts them to float. No two of the tensors may share memory.
    """
    torch.ops.msfnet_caffe.solver_update_(list(weights), list(diffs), list(histories), list(histories2), rule,
                                          regularization, float(diff_scale), [float(v) for v in local_decays],
                                          [float(v) for v in local_rates], float(momentum), float(momentum2),
                                          float(rms_decay), float(delta))


def _fake(weights, diffs, histories, histories2, rule, regularization, diff_scale, local_decays, local_rates,
          momentum, momentum2, rms_decay, delta):
    """Fake (meta) kernel: the checks that need no data (as the C++ ones word them); the operator returns
    nothing."""
    if rule not in FUSED_RULES:
        raise ValueError(f"solver_update_: rule must be one of {', '.join(sorted(FUSED_RULES))}; got {rule!r}")
    if regularization not in ("L2", "L1"):
        raise ValueError(f"solver_update_: regularization must be L2 or L1, got {regularization!r}")
    count = len(weights)
    if not len(diffs) == len(histories) == len(local_decays) == len(local_rates) == count:
        raise ValueError(f"solver_update_: weights, diffs, histories, local_decays and local_rates must have one "
                         f"entry per parameter; got {count}, {len(diffs)}, {len(histories)}, {len(local_decays)} "
                         f"and {len(local_rates)}")
    lists = [("diffs", diffs), ("histories", histories)]
    if rule in TWO_HISTORY_RULES:
        if len(histories2) != count:
            raise ValueError(f"solver_update_: rule {rule} keeps two history blobs; histories2 must have one "
                             f"entry per parameter ({count}), got {len(histories2)}")
        lists.append(("histories2", histories2))
    elif histories2:
        raise ValueError(f"solver_update_: rule {rule} keeps one history blob; histories2 must be empty, got "
                         f"{len(histories2)} tensors")
    for i, weight in enumerate(weights):
        for name, t in [(f"weights[{i}]", weight)] + [(f"{label}[{i}]", tensors[i]) for label, tensors in lists]:
            if t.dtype != torch.float32:
                raise TypeError(f"solver_update_: {name} must be float32 (the fused update's kernels are float32 "
                                f"only), got {t.dtype} (shape {list(t.shape)})")
            if t.shape != weight.shape:
                raise ValueError(f"solver_update_: {name} must have weights[{i}]'s shape {list(weight.shape)}, got "
                                 f"{list(t.shape)}")


def register() -> None:
    """Registers the fake kernel of the operator defined by the C++ library."""
    load_library()
    torch.library.register_fake(_OP)(_fake)
