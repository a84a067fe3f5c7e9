"""A Python/PyTorch port of BVLC Caffe's ``GradientChecker``.

Reference: ``caffe/include/caffe/test/test_gradient_check_util.hpp``.
The port keeps Caffe's numerics and checking rules so that a layer's
PyTorch implementation can be checked with the same ``stepsize``,
``threshold``, ``kink`` and ``kink_range`` values its Caffe unit test uses.

Caffe's rules, reproduced here
------------------------------
*Objective* (``GetObjAndGradient``) over the tops ``y``:

* ``top_id is None`` (Caffe ``top_id < 0``):
  ``E = 1/2 * sum_k sum_i y_k[i]**2`` over every top; so the top diff is
  ``dE/dy = y``.
* ``top_id = k, top_data_id = i``: ``E = 2 * y_k[i]`` (Caffe's
  ``loss_weight = 2``, see :data:`SINGLE_ELEMENT_LOSS_WEIGHT`); the top diff is
  2 at that element and 0 everywhere else.  ``i`` is a flat, row-major index.
* ``top_id = k, top_data_id = None`` (an extension; Caffe has no such mode):
  ``E = 1/2 * sum_i y_k[i]**2`` over top ``k`` only.

*Analytic gradient*: one forward, then back-propagation of the top diff above
(``torch.autograd.grad`` with ``grad_outputs`` = top diff) into every checked
blob: the checked bottoms and every parameter.

*Numeric gradient* (central difference), for each element ``x`` of each
checked blob, with the forward re-run (and the RNG re-seeded) each time::

    x <- x + h;  E+ = E(...);   x <- x - 2h;  E- = E(...);   restore x
    numeric = (E+ - E-) / h / 2

The perturbations are computed in the blob's dtype exactly as Caffe does
(``x + h`` then ``(x + h) - 2h``); the element is then restored from a saved
copy, so the blob is bit-for-bit unchanged afterwards (Caffe's ``+= h`` restore
is not always exact).

*Comparison*, per element, with ``feature`` the unperturbed value of ``x``:

* kink rule: the element is skipped when
  ``kink - kink_range <= |feature| <= kink + kink_range`` (a negative
  ``kink_range``, Caffe's default ``-1``, skips nothing);
* otherwise ``scale = max(|analytic|, |numeric|, 1)`` and the check requires
  ``|analytic - numeric| <= threshold * scale``.

Modes (Caffe's method names in brackets):
:meth:`GradientChecker.check_gradient` (``CheckGradient``),
:meth:`~GradientChecker.check_gradient_single` (``CheckGradientSingle``),
:meth:`~GradientChecker.check_gradient_exhaustive`
(``CheckGradientExhaustive``) and
:meth:`~GradientChecker.check_gradient_eltwise` (``CheckGradientEltwise``).
Like Caffe's ``EXPECT_NEAR``, a failing element does not stop the check: all
mismatches are collected and reported together in one
:class:`GradientCheckError` at the end.

The layer is a callable ``fn(bottoms) -> top | sequence of tops`` that takes a
*list* of tensors (Caffe's ``bottom`` vector); ``fn`` must not modify its
inputs in place.  Parameters (Caffe's ``layer->blobs()``) are leaf tensors,
e.g. ``list(module.parameters())``, that ``fn`` reads through a closure.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Callable, List, Optional, Sequence, Tuple, Union

import torch
from torch import Tensor

__all__ = [
    "SINGLE_ELEMENT_LOSS_WEIGHT",
    "MAX_REPORTED_FAILURES",
    "GradientChecker",
    "GradientCheckError",
    "GradientCheckResult",
    "GradientMismatch",
    "check_gradient",
    "check_gradient_single",
    "check_gradient_exhaustive",
    "check_gradient_eltwise",
]

#: Caffe's ``GetObjAndGradient`` uses ``loss = 2 * top[top_id][top_data_id]``
#: in single-element mode (``const Dtype loss_weight = 2``); keeping the factor
#: keeps the scaled threshold ``threshold * max(|g|, 1)`` identical to Caffe's.
SINGLE_ELEMENT_LOSS_WEIGHT: float = 2.0

#: How many mismatches a :class:`GradientCheckError` message lists in full.
MAX_REPORTED_FAILURES: int = 10

LayerFn = Callable[[List[Tensor]], Union[Tensor, Sequence[Tensor]]]
Inputs = Union[Tensor, Sequence[Tensor]]
CheckBottom = Union[None, int, Sequence[int]]


@dataclass(frozen=True)
class GradientMismatch:
    """One element whose analytic and numeric gradients disagree."""

    blob: str  # "bottom <input index>" or "param <params index>"
    flat_index: int
    index: Tuple[int, ...]
    analytic: float
    numeric: float
    tolerance: float  # threshold * scale
    feature: float  # unperturbed value of the element
    top_id: Optional[int]
    top_data_id: Optional[int]
    objective_plus: float
    objective_minus: float

    def describe(self) -> str:
        """A one-line description in the spirit of Caffe's EXPECT_NEAR text."""
        return (
            f"{self.blob}, element {self.flat_index} (index {self.index}): "
            f"analytic {self.analytic:.9g} vs numeric {self.numeric:.9g}, "
            f"|difference| {abs(self.analytic - self.numeric):.9g} exceeds "
            f"threshold * scale = {self.tolerance:.9g} "
            f"[objective top_id={self.top_id}, "
            f"top_data_id={self.top_data_id}; "
            f"feature = {self.feature:.9g}; "
            f"objective+ = {self.objective_plus:.9g}; "
            f"objective- = {self.objective_minus:.9g}]"
        )


class GradientCheckError(AssertionError):
    """Raised when at least one checked element fails the scaled threshold.

    ``failures`` holds every mismatch (the message lists the first
    :data:`MAX_REPORTED_FAILURES`); ``num_checked`` is the number of
    comparisons made in the whole check.
    """

    def __init__(self, failures: Sequence[GradientMismatch], num_checked: int,
                 stepsize: float, threshold: float) -> None:
        self.failures: Tuple[GradientMismatch, ...] = tuple(failures)
        self.num_failures: int = len(self.failures)
        self.num_checked: int = num_checked
        shown = self.failures[:MAX_REPORTED_FAILURES]
        lines = [
            f"gradient check failed for {self.num_failures} of {num_checked} "
            f"checked elements (stepsize={stepsize:g}, "
            f"threshold={threshold:g})"
            + (f"; first {len(shown)} shown:" if len(shown) < self.num_failures
               else ":")
        ]
        lines.extend("  " + failure.describe() for failure in shown)
        super().__init__("\n".join(lines))


@dataclass(frozen=True)
class GradientCheckResult:
    """Summary of a passed check (summed over every objective it used).

    ``max_scaled_error`` is ``max |analytic - numeric| / scale`` over the
    checked elements; the check passes when it is ``<= threshold``.
    """

    num_objectives: int  # CheckGradientSingle calls (analytic passes)
    num_checked: int  # element comparisons made
    num_skipped: int  # comparisons skipped by the kink rule
    max_abs_error: float
    max_scaled_error: float


class _Tally:
    """Mutable accumulator behind GradientCheckResult / GradientCheckError."""

    def __init__(self) -> None:
        self.num_objectives = 0
        self.num_checked = 0
        self.num_skipped = 0
        self.max_abs_error = 0.0
        self.max_scaled_error = 0.0
        self.failures: List[GradientMismatch] = []

    def result(self) -> GradientCheckResult:
        return GradientCheckResult(
            num_objectives=self.num_objectives,
            num_checked=self.num_checked,
            num_skipped=self.num_skipped,
            max_abs_error=self.max_abs_error,
            max_scaled_error=self.max_scaled_error,
        )


def _is_real(value: object) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _unravel(flat_index: int, shape: Sequence[int]) -> Tuple[int, ...]:
    """Row-major multi-index of ``flat_index`` (Caffe's blob offset order)."""
    index = []
    for size in reversed(shape):
        flat_index, rest = divmod(flat_index, size)
        index.append(rest)
    return tuple(reversed(index))


def _as_tops(output: object) -> List[Tensor]:
    tops = [output] if isinstance(output, Tensor) else output
    if not isinstance(tops, (list, tuple)) or not all(
            isinstance(top, Tensor) for top in tops):
        raise ValueError(
            "fn must return a tensor or a list/tuple of tensors (the tops), "
            f"got {type(output).__name__}")
    if len(tops) == 0:
        raise ValueError("fn returned no top blob; at least one is required")
    for top_id, top in enumerate(tops):
        if not top.is_floating_point():
            raise ValueError(
                f"top {top_id} has dtype {top.dtype}; the objective needs "
                "floating-point tops")
    return list(tops)


def _objective(tops: Sequence[Tensor], top_id: Optional[int],
               top_data_id: Optional[int]) -> Tensor:
    """Caffe's GetObjAndGradient loss, evaluated in the tops' dtype."""
    if top_id is None:
        total = sum((top * top).sum() for top in tops)
        return total / 2.0
    top = tops[top_id]
    if top_data_id is None:
        return (top * top).sum() / 2.0
    return top.reshape(-1)[top_data_id] * SINGLE_ELEMENT_LOSS_WEIGHT


def _top_diffs(tops: Sequence[Tensor], top_id: Optional[int],
               top_data_id: Optional[int]) -> List[Tensor]:
    """Caffe's GetObjAndGradient top diff: dE/dtop for the chosen objective."""
    if top_id is None:
        return [top.detach().clone() for top in tops]
    # Contiguous zeros, so that the flat index is the row-major one even
    # for a permuted (non-contiguous) top.
    diffs = [torch.zeros(top.shape, dtype=top.dtype, device=top.device)
             for top in tops]
    if top_data_id is None:
        diffs[top_id] = tops[top_id].detach().clone()
    else:
        diffs[top_id].view(-1)[top_data_id] = SINGLE_ELEMENT_LOSS_WEIGHT
    return diffs


class GradientChecker:
    """Caffe's ``GradientChecker(stepsize, threshold, seed, kink,
    kink_range)``.

    Args:
        stepsize: finite-difference step ``h`` (> 0), applied in the blob's
            dtype.
        threshold: relative tolerance (> 0): an element passes when
            ``|analytic - numeric| <=
            threshold * max(|analytic|, |numeric|, 1)``.
        seed: ``torch.manual_seed(seed)`` is called before every forward, as
            Caffe calls ``Caffe::set_random_seed(seed_)``, so stochastic
            layers see the same random numbers in every pass.  The global RNG
            state is saved and restored around each check.
        kink, kink_range: elements whose unperturbed value satisfies
            ``kink - kink_range <= |x| <= kink + kink_range`` are not compared
            (non-differentiable points such as ReLU's 0).  A negative
            ``kink_range`` (the default, as in Caffe) disables skipping.  To
            be meaningful ``kink_range`` should be at least ``stepsize``: an
            element closer than ``stepsize`` to a kink has a central
            difference that straddles it.
    """

    def __init__(self, stepsize: float = 1e-2, threshold: float = 1e-3,
                 seed: int = 1701, kink: float = 0.0,
                 kink_range: float = -1.0) -> None:
        for name, value in (("stepsize", stepsize), ("threshold", threshold)):
            if not _is_real(value) or not math.isfinite(value) or value <= 0:
                raise ValueError(
                    f"{name} must be a finite number > 0, got {value!r}")
        for name, value in (("kink", kink), ("kink_range", kink_range)):
            if not _is_real(value) or not math.isfinite(value):
                raise ValueError(
                    f"{name} must be a finite number, got {value!r} "
                    "(use a negative kink_range to disable kink skipping)")
        if (not isinstance(seed, numbers.Integral) or isinstance(seed, bool)
                or not 0 <= seed < 2 ** 64):
            raise ValueError(
                f"seed must be an integer in [0, 2**64), got {seed!r}")
        self.stepsize = float(stepsize)
        self.threshold = float(threshold)
        self.seed = int(seed)
        self.kink = float(kink)
        self.kink_range = float(kink_range)

    def __repr__(self) -> str:
        return (f"GradientChecker(stepsize={self.stepsize!r}, "
                f"threshold={self.threshold!r}, seed={self.seed!r}, "
                f"kink={self.kink!r}, kink_range={self.kink_range!r})")

    # ------------------------------------------------------------------ API

    def check_gradient(self, fn: LayerFn, inputs: Inputs,
                       params: Sequence[Tensor] = (),
                       check_bottom: CheckBottom = None
                       ) -> GradientCheckResult:
        """Caffe's ``CheckGradient``: objective ``1/2 * sum of all tops**2``.

        Args:
            fn: the layer, ``fn(bottoms: list[Tensor]) -> Tensor | sequence``.
            inputs: the bottoms (a tensor or a sequence of tensors).  ``fn``
                is called on copies; the caller's tensors are never modified.
            params: leaf tensors read by ``fn`` (e.g. a module's parameters);
                all of them are always checked, as Caffe checks every
                ``layer->blobs()``.  They are perturbed in place and restored
                bit-for-bit, also when the check fails.
            check_bottom: which bottoms to check: ``None`` or ``-1`` = all;
                an index ``>= 0`` = that bottom only; a sequence of indices =
                those; ``()`` or an int ``< -1`` = none (parameters only, as
                Caffe's ``check_bottom = -2``).  Unchecked bottoms may have
                any dtype (e.g. integer indices).

        Returns:
            A :class:`GradientCheckResult`.

        Raises:
            GradientCheckError: if any checked element fails.
            ValueError: for invalid arguments.
        """
        return self.check_gradient_single(fn, inputs, params, check_bottom,
                                          top_id=None, top_data_id=None)

    def check_gradient_single(self, fn: LayerFn, inputs: Inputs,
                              params: Sequence[Tensor] = (),
                              check_bottom: CheckBottom = None,
                              top_id: Optional[int] = None,
                              top_data_id: Optional[int] = None,
                              element_wise: bool = False
                              ) -> GradientCheckResult:
        """Caffe's ``CheckGradientSingle`` for one objective.

        ``top_id=None``: ``E = 1/2 * sum over all tops of top**2``;
        ``top_id=k``: ``E = 1/2 * sum(top_k**2)`` (extension);
        ``top_id=k, top_data_id=i``: ``E = 2 * top_k.flatten()[i]`` (Caffe).

        ``element_wise=True`` (needs ``top_id`` and ``top_data_id``, no params,
        and every bottom with as many elements as top ``k``) finite-differences
        only bottom element ``i`` of each bottom and checks that the analytic
        gradient of every other element is 0 (numeric taken as 0), as Caffe.

        See :meth:`check_gradient` for the other arguments.
        """
        tally = _Tally()
        self._run(fn, inputs, params, check_bottom, tally,
                  objectives=[(top_id, top_data_id)],
                  element_wise=element_wise)
        return tally.result()

    def check_gradient_exhaustive(self, fn: LayerFn, inputs: Inputs,
                                  params: Sequence[Tensor] = (),
                                  check_bottom: CheckBottom = None
                                  ) -> GradientCheckResult:
        """Caffe's ``CheckGradientExhaustive``.

        Runs :meth:`check_gradient_single` with ``(top_id, top_data_id)`` for
        every top and every element of it, i.e. checks the full Jacobian.
        Costs ``2 * (checked elements)`` forwards per top element.
        """
        tally = _Tally()
        self._run(fn, inputs, params, check_bottom, tally, objectives=None,
                  element_wise=False)
        return tally.result()

    def check_gradient_eltwise(self, fn: LayerFn,
                               inputs: Inputs) -> GradientCheckResult:
        """Caffe's ``CheckGradientEltwise`` for element-wise layers.

        For every top ``k`` and element ``i``: objective ``E = 2 * top_k[i]``,
        all bottoms checked, only bottom element ``i`` finite-differenced;
        the analytic gradient of every other bottom element must be ~0
        (within ``threshold``).  Element-wise layers have no parameters and
        every bottom must have as many elements as every top.
        """
        tally = _Tally()
        self._run(fn, inputs, (), None, tally, objectives=None,
                  element_wise=True)
        return tally.result()

    # ------------------------------------------------------------ internals

    def _run(self, fn: LayerFn, inputs: Inputs, params: Sequence[Tensor],
             check_bottom: CheckBottom, tally: _Tally,
             objectives: Optional[List[Tuple[Optional[int], Optional[int]]]],
             element_wise: bool) -> None:
        """Validate, then run each objective; ``None`` = every top element."""
        if not callable(fn):
            raise ValueError("fn must be callable")
        originals = self._validate_inputs(inputs)
        params = self._validate_params(params)
        checked_bottoms = self._resolve_check_bottom(check_bottom,
                                                     len(originals))
        for bottom_id in checked_bottoms:
            if not originals[bottom_id].is_floating_point():
                raise ValueError(
                    f"bottom {bottom_id} has dtype "
                    f"{originals[bottom_id].dtype} and cannot be checked; "
                    "exclude it with check_bottom")
        if element_wise and params:
            raise ValueError(
                "element-wise mode requires a layer without parameters "
                "(Caffe: CHECK_EQ(0, layer->blobs().size()))")
        if not params and not checked_bottoms:
            raise ValueError("No blobs to check.")

        # Working copies: fn only ever sees these, so the caller's inputs
        # stay untouched whatever fn or the checker does.
        bottoms = [x.detach().clone() for x in originals]
        for bottom_id in checked_bottoms:
            bottoms[bottom_id].requires_grad_(True)
        blobs: List[Tuple[str, Tensor]] = [
            (f"param {i}", p) for i, p in enumerate(params)]
        blobs += [(f"bottom {i}", bottoms[i]) for i in checked_bottoms]

        cuda_devices = sorted({t.device.index or 0
                               for t in (*originals, *params)
                               if t.device.type == "cuda"})
        # Parameters must require grad for autograd; switch it on temporarily.
        frozen = [p for p in params if not p.requires_grad]
        param_backup = [p.detach().clone() for p in params]
        try:
            for p in frozen:
                p.requires_grad_(True)
            with torch.random.fork_rng(devices=cuda_devices):
                if objectives is None:
                    objectives = self._every_top_element(fn, bottoms)
                for top_id, top_data_id in objectives:
                    self._check_single(fn, bottoms, blobs, top_id,
                                       top_data_id, element_wise, tally)
        finally:
            with torch.no_grad():
                for p, saved in zip(params, param_backup):
                    p.copy_(saved)
            for p in frozen:
                p.requires_grad_(False)
        if tally.failures:
            raise GradientCheckError(tally.failures, tally.num_checked,
                                     self.stepsize, self.threshold)

    @staticmethod
    def _validate_inputs(inputs: Inputs) -> List[Tensor]:
        if isinstance(inputs, Tensor):
            return [inputs]
        if not isinstance(inputs, (list, tuple)) or not all(
                isinstance(x, Tensor) for x in inputs):
            raise ValueError(
                "inputs must be a tensor or a list/tuple of tensors")
        return list(inputs)

    @staticmethod
    def _validate_params(params: Sequence[Tensor]) -> List[Tensor]:
        if isinstance(params, Tensor):
            params = [params]
        params = list(params)
        for i, p in enumerate(params):
            if not isinstance(p, Tensor):
                raise ValueError(
                    f"param {i} is a {type(p).__name__}, not a tensor")
            if not p.is_floating_point():
                raise ValueError(f"param {i} has non-floating dtype {p.dtype}")
            if not p.is_leaf:
                raise ValueError(
                    f"param {i} is not a leaf tensor; pass the parameter "
                    "itself (e.g. module.weight)")
        return params

    @staticmethod
    def _resolve_check_bottom(check_bottom: CheckBottom,
                              num_bottoms: int) -> List[int]:
        if check_bottom is None or (isinstance(check_bottom, int)
                                    and check_bottom == -1):
            return list(range(num_bottoms))
        if isinstance(check_bottom, bool):
            raise ValueError("check_bottom must be None, an int or a sequence")
        if isinstance(check_bottom, int):
            indices = [check_bottom] if check_bottom >= 0 else []
        elif isinstance(check_bottom, (list, tuple)):
            indices = list(check_bottom)
        else:
            raise ValueError(
                "check_bottom must be None, an int or a sequence of ints, got "
                f"{type(check_bottom).__name__}")
        for index in indices:
            if (not isinstance(index, int) or isinstance(index, bool)
                    or not 0 <= index < num_bottoms):
                raise ValueError(
                    f"check_bottom index {index!r} out of range for "
                    f"{num_bottoms} bottom(s)")
        if len(set(indices)) != len(indices):
            raise ValueError(f"check_bottom has duplicates: {indices}")
        return sorted(indices)

    def _forward(self, fn: LayerFn, bottoms: List[Tensor]) -> List[Tensor]:
        # Caffe re-seeds before every Forward so that stochastic layers
        # (dropout, ...) draw the same numbers in every pass.
        torch.manual_seed(self.seed)
        return _as_tops(fn(list(bottoms)))

    def _every_top_element(self, fn: LayerFn, bottoms: List[Tensor]
                           ) -> List[Tuple[Optional[int], Optional[int]]]:
        with torch.no_grad():
            tops = self._forward(fn, bottoms)
        return [(top_id, data_id) for top_id, top in enumerate(tops)
                for data_id in range(top.numel())]

    def _check_single(self, fn: LayerFn, bottoms: List[Tensor],
                      blobs: List[Tuple[str, Tensor]], top_id: Optional[int],
                      top_data_id: Optional[int], element_wise: bool,
                      tally: _Tally) -> None:
        """One CheckGradientSingle: analytic pass, then central differences."""
        tally.num_objectives += 1
        # Analytic gradient: forward, set the top diff, backward.
        with torch.enable_grad():
            tops = self._forward(fn, bottoms)
            self._validate_objective(tops, bottoms, top_id, top_data_id,
                                     element_wise)
            diffs = _top_diffs(tops, top_id, top_data_id)
            live = [(top, diff) for top, diff in zip(tops, diffs)
                    if top.requires_grad]
            blob_tensors = [blob for _, blob in blobs]
            if live:
                grads = torch.autograd.grad(
                    [top for top, _ in live], blob_tensors,
                    grad_outputs=[diff for _, diff in live],
                    allow_unused=True)
            else:  # no top depends on a checked blob: analytic gradient 0
                grads = (None,) * len(blob_tensors)
        analytic = [torch.zeros_like(blob) if grad is None else grad.detach()
                    for grad, blob in zip(grads, blob_tensors)]
        del tops, diffs, live, grads

        # Numeric gradient, element by element.
        with torch.no_grad():
            for (name, blob), computed in zip(blobs, analytic):
                data = blob.detach()  # same storage: in-place perturbation
                for flat_index in range(blob.numel()):
                    index = _unravel(flat_index, blob.shape)
                    original = data[index].clone()
                    estimated = 0.0
                    objective_plus = objective_minus = 0.0
                    if not element_wise or flat_index == top_data_id:
                        try:
                            # Caffe's arithmetic, in the blob's dtype.
                            plus = original + self.stepsize
                            data[index] = plus
                            objective_plus = _objective(
                                self._forward(fn, bottoms), top_id,
                                top_data_id)
                            data[index] = plus - 2.0 * self.stepsize
                            objective_minus = _objective(
                                self._forward(fn, bottoms), top_id,
                                top_data_id)
                        finally:
                            data[index] = original  # exact restore
                        estimated = ((objective_plus - objective_minus)
                                     / self.stepsize / 2.0).item()
                        objective_plus = objective_plus.item()
                        objective_minus = objective_minus.item()
                    self._compare(
                        tally, name, flat_index, index,
                        computed=computed[index].item(), estimated=estimated,
                        feature=original.item(), top_id=top_id,
                        top_data_id=top_data_id,
                        objective_plus=objective_plus,
                        objective_minus=objective_minus)

    @staticmethod
    def _validate_objective(tops: List[Tensor], bottoms: List[Tensor],
                            top_id: Optional[int], top_data_id: Optional[int],
                            element_wise: bool) -> None:
        if top_id is None:
            if top_data_id is not None:
                raise ValueError("top_data_id requires top_id")
            if element_wise:
                raise ValueError(
                    "element-wise mode needs top_id and top_data_id")
            return
        if (not isinstance(top_id, int) or isinstance(top_id, bool)
                or not 0 <= top_id < len(tops)):
            raise ValueError(
                f"top_id {top_id!r} out of range for {len(tops)} top(s)")
        count = tops[top_id].numel()
        if top_data_id is None:
            if element_wise:
                raise ValueError(
                    "element-wise mode needs top_id and top_data_id")
            return
        if (not isinstance(top_data_id, int) or isinstance(top_data_id, bool)
                or not 0 <= top_data_id < count):
            raise ValueError(
                f"top_data_id {top_data_id!r} out of range for top {top_id} "
                f"with {count} element(s)")
        if element_wise:
            for bottom_id, bottom in enumerate(bottoms):
                if bottom.numel() != count:
                    raise ValueError(
                        f"element-wise mode: bottom {bottom_id} has "
                        f"{bottom.numel()} elements but top {top_id} has "
                        f"{count}")

    def _compare(self, tally: _Tally, name: str, flat_index: int,
                 index: Tuple[int, ...], computed: float, estimated: float,
                 feature: float, top_id: Optional[int],
                 top_data_id: Optional[int], objective_plus: float,
                 objective_minus: float) -> None:
        """Caffe's kink rule and scaled-threshold EXPECT_NEAR, in float64."""
        magnitude = abs(feature)
        if (self.kink - self.kink_range <= magnitude
                <= self.kink + self.kink_range):
            tally.num_skipped += 1
            return
        tally.num_checked += 1
        scale = max(abs(computed), abs(estimated), 1.0)
        tolerance = self.threshold * scale
        error = abs(computed - estimated)
        # NaN never satisfies "<=": NaN gradients fail, as in EXPECT_NEAR.
        if not error <= tolerance:
            tally.failures.append(GradientMismatch(
                blob=name, flat_index=flat_index, index=index,
                analytic=computed, numeric=estimated, tolerance=tolerance,
                feature=feature, top_id=top_id, top_data_id=top_data_id,
                objective_plus=objective_plus,
                objective_minus=objective_minus))
            error = math.inf if math.isnan(error) else error
        tally.max_abs_error = max(tally.max_abs_error, error)
        tally.max_scaled_error = max(tally.max_scaled_error, error / scale)


# ---------------------------------------------------------------- functions

def check_gradient(fn: LayerFn, inputs: Inputs, params: Sequence[Tensor] = (),
                   check_bottom: CheckBottom = None, *,
                   stepsize: float = 1e-2, threshold: float = 1e-3,
                   seed: int = 1701, kink: float = 0.0,
                   kink_range: float = -1.0) -> GradientCheckResult:
    """``GradientChecker(...).check_gradient(fn, inputs, params,
    check_bottom)``."""
    checker = GradientChecker(stepsize, threshold, seed, kink, kink_range)
    return checker.check_gradient(fn, inputs, params, check_bottom)


def check_gradient_single(fn: LayerFn, inputs: Inputs,
                          params: Sequence[Tensor] = (),
                          check_bottom: CheckBottom = None,
                          top_id: Optional[int] = None,
                          top_data_id: Optional[int] = None,
                          element_wise: bool = False, *,
                          stepsize: float = 1e-2, threshold: float = 1e-3,
                          seed: int = 1701, kink: float = 0.0,
                          kink_range: float = -1.0) -> GradientCheckResult:
    """``GradientChecker(...).check_gradient_single(...)``."""
    checker = GradientChecker(stepsize, threshold, seed, kink, kink_range)
    return checker.check_gradient_single(fn, inputs, params, check_bottom,
                                         top_id, top_data_id, element_wise)


def check_gradient_exhaustive(fn: LayerFn, inputs: Inputs,
                              params: Sequence[Tensor] = (),
                              check_bottom: CheckBottom = None, *,
                              stepsize: float = 1e-2, threshold: float = 1e-3,
                              seed: int = 1701, kink: float = 0.0,
                              kink_range: float = -1.0) -> GradientCheckResult:
    """``GradientChecker(...).check_gradient_exhaustive(...)``."""
    checker = GradientChecker(stepsize, threshold, seed, kink, kink_range)
    return checker.check_gradient_exhaustive(fn, inputs, params, check_bottom)


def check_gradient_eltwise(fn: LayerFn, inputs: Inputs, *,
                           stepsize: float = 1e-2, threshold: float = 1e-3,
                           seed: int = 1701, kink: float = 0.0,
                           kink_range: float = -1.0) -> GradientCheckResult:
    """``GradientChecker(...).check_gradient_eltwise(fn, inputs)``."""
    checker = GradientChecker(stepsize, threshold, seed, kink, kink_range)
    return checker.check_gradient_eltwise(fn, inputs)
