"""The Solver: Caffe's ``Solver`` / ``SGDSolver`` training loop on a :class:`~msfnet_caffe.net.Net`.

``Solver(spec)`` follows ``Solver::Init``: seed (``random_seed`` ≥ 0: ``torch.manual_seed``; else a
nondeterministic seed), build the train net (phase TRAIN) and the test nets (phase TEST), which share the train
net's parameters by layer name (``ShareTrainedLayersWith``, done once: the tensors are the same objects), and
create the update rule's history. Parameters with ``lr_mult: 0`` get no gradient (Caffe sets their
``param_propagate_down`` false, so their diff stays 0).

One iteration (``Solver::Step``): clear the parameter gradients; test when ``iter % test_interval == 0`` (at 0
only with ``test_initialization``); ``iter_size`` forward/backward passes accumulate gradients, the loss is their
float32 mean, smoothed over ``average_loss`` iterations for the log; ``ApplyUpdate``: rate = GetLearningRate(),
clip (global L2 norm of all diffs > clip_gradients → every diff × clip / norm), then per parameter: diff ×=
1 / iter_size, regularise (L2: diff += local_decay · w; L1: diff += local_decay · sign(w), sign(0) = 0; with
local_decay = weight_decay · decay_mult, skipped when 0), the rule's update with local_rate = rate · lr_mult,
and ``w −= update`` for all (per parameter either in one pass of the fused C++ kernel or by the reference path
of whole-tensor torch operations, with the same bits: see ``fused_update`` in :class:`Solver`); ``iter += 1``;
snapshot when ``iter % snapshot == 0`` or asked to; stop when asked. Beyond Caffe, a loss or parameters that are
not finite stop the run with a :class:`DivergenceError` (``stop_on_nonfinite``). ``solve()`` is
``Solver::Solve``: restore if given, step to ``max_iter``, snapshot after training (unless the last periodic
snapshot was at that iteration), a final forward-only display and test.

Inputs: a net whose blobs are fed from outside (Input layers, net inputs) needs ``train_feed(iteration,
pass_index)`` / ``test_feed(test_net_id, test_iteration)`` returning the tensors by name; DummyData and data
layers produce their own. ``action_request`` (Caffe's action function, e.g. the signal handler) is polled after
every iteration and test batch; ``callbacks`` are called with the solver after every iteration.

Data parallelism (``parallel``: a :class:`~.distributed.DataParallelGroup`; see :mod:`.distributed`): rank r
seeds with ``random_seed + r``; parameters are broadcast from rank 0 after set-up and every weights load or
restore; train-net data layers with ``shard`` are sharded; after the passes the loss and rank 0's action
request are all-reduced (the display shows the mean loss of the ranks, every rank acts on rank 0's request), and
``apply_update`` averages the gradients over the ranks before clipping; rank 0 alone tests (the others wait) and
writes snapshots. ``snapshot``, ``restore``, ``load_weights``, ``step`` and ``solve`` are collective: every rank
calls them at the same point.

Log lines are Caffe's text (``Iteration 20 (12.3 iter/s, 1.62s/20 iters), loss = 0.0123``), numbers printed as
C++'s ``ostream`` prints them (6 significant digits). Output blobs are listed in name order, as Caffe's
``std::set`` of available blobs orders them.
"""
from __future__ import annotations

import enum
import logging
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from msfnet_caffe.files.atomic import FileGroup
from msfnet_caffe.files.caffemodel import SolverState, caffemodel_chunks, encode_solverstate, read_solverstate
from msfnet_caffe.runtime.device import select_device as _select_device
from msfnet_caffe.errors import MsfnetCaffeError, allocation_failure
from msfnet_caffe.net import Net, out_of_memory
from msfnet_caffe.net_io import copy_from, to_caffe_layers
from msfnet_caffe.ops.solver_update import fused_update_applies
from msfnet_caffe.proto import Message, SchemaError, to_text

from .distributed import DataParallelGroup, LaunchEnvironment
from .lr_policy import LearningRateSchedule
from .parameter import NetSource, SolverMode, SolverSpec, read_solver_parameter
from .resume_state import (
    apply_resume_state,
    check_resume_iteration,
    check_snapshot_files,
    encode_resume_state,
    load_resume_state,
    local_resume_state,
    resume_state_path,
)

__all__ = ["DivergenceError", "Feed", "SnapshotFiles", "Solver", "SolverAction", "SolverError", "TestFeed",
           "cpp_float", "select_device"]

log = logging.getLogger("msfnet_caffe.solver")

f32 = np.float32

# train_feed(iteration, pass_index) and test_feed(test_net_id, test_iteration) -> the fed blobs by name.
Feed = Callable[[int, int], Mapping[str, torch.Tensor]]
TestFeed = Callable[[int, int], Mapping[str, torch.Tensor]]


class SolverError(MsfnetCaffeError, ValueError):
    """A solver that cannot be set up or restored (the message names the file, net, layer or blob)."""


class DivergenceError(SolverError):
    """Training produced values that are not finite (a loss or parameters that are inf or NaN); the message
    names the iteration and the first layer where they are."""


class SolverAction(enum.Enum):
    """Caffe's SolverAction: what an action request asks of the solver."""

    NONE = 0
    STOP = 1
    SNAPSHOT = 2


@dataclass(frozen=True)
class SnapshotFiles:
    """The files one snapshot wrote."""

    caffemodel: str
    solverstate: str
    resume_state: str


def _nonfinite_count(what: str, tensor: torch.Tensor) -> str:
    """``parameter 0 has 12 of 27 values non-finite (inf, nan)``."""
    values = tensor.detach()
    nan, inf = int(torch.isnan(values).sum()), int(torch.isinf(values).sum())
    kinds = ", ".join(kind for kind, count in (("inf", inf), ("nan", nan)) if count)
    return f"{what} has {nan + inf} of {values.numel()} values non-finite ({kinds})"


def cpp_float(value) -> str:
    """A number as C++'s ``ostream << float`` prints it (``%g``, 6 significant digits)."""
    return f"{float(value):g}"


def select_device(gpu: str | None, spec: SolverSpec | None = None, *,
                  launch: LaunchEnvironment | None = None) -> torch.device:
    """The device of caffe's ``-gpu`` flag for training (:func:`msfnet_caffe.runtime.device.select_device`): ``None`` →
    the solver's ``solver_mode: GPU`` / ``device_id`` when the file sets solver_mode (caffe.proto's default GPU
    counts only when written, as in ``caffe train``), else the CPU; ``"cpu"``; ``"all"`` (every CUDA device);
    ``"N"`` or ``"N,M"``. One process trains on one device: several ids (or ``all`` with several devices) need
    one process per device, launched by torchrun.

    Under torchrun (``launch``: this process's :class:`LaunchEnvironment`), rank ``local_rank`` of the node uses
    ``cuda:local_rank`` for ``all`` and for the solver's GPU mode (``device_id`` is then not used), and entry
    ``local_rank`` of an id list, which must then hold one id per local rank. CUDA without a CUDA device, an
    unknown id or a list that does not fit are DeviceErrors."""
    default = None
    if spec is not None and spec.params.is_set("solver_mode") and spec.params.solver_mode is not SolverMode.CPU:
        default = (f"{spec.params.location_of('solver_mode')}: solver_mode: GPU (device_id {spec.params.device_id})",
                   [spec.params.device_id])
    return _select_device(gpu, default=default, launch=launch, task="training")


class Solver:
    """Caffe's solver (see the module docstring).

    Args:
        solver: a solver prototxt path, prototxt text, a parsed Message or a :class:`SolverSpec`.
        train_feed / test_feed: see the module docstring (needed only for nets with fed blobs).
        device: where the nets run; default :func:`select_device` of the solver file.
        weights: weights files to initialise from (Caffe's ``LoadNetWeights``; a name may hold several,
            comma-separated); default the solver's own ``weights`` fields.
        parallel: the ranks of a data-parallel run (see the module docstring); None: this process alone. The
            nets must then be on ``parallel.device``.
        fused_update: update each parameter with the fused C++ kernel where it applies (the default), else
            always with the reference path. The rule, per parameter and iteration (:meth:`uses_fused_update`):
            the kernel runs when the update rule has one (all six of Caffe's do) and the parameter, its gradient
            and its history blobs are contiguous float32 CPU tensors of one shape; anything else (CUDA, float64,
            a strided gradient) takes the reference path (the rule's ``reference_update``, whole-tensor torch
            operations). Both give the same bits. What differs is only what a parameter's ``.grad`` holds after
            :meth:`apply_update`: the update value on the fused path (as Caffe's diff does), the regularised
            gradient on the reference path; the update values of the last iteration are in both cases what a
            ``snapshot_diff`` snapshot writes.
        stop_on_nonfinite: beyond Caffe, which trains on from inf and NaN to the end and snapshots them: a loss
            that is not finite (checked before the update) or a learnable parameter that is not finite after it
            raises :class:`DivergenceError`, naming the iteration and the first layer (in forward order) whose
            parameters or tops hold such values, before any snapshot of that state. False: Caffe's behaviour.
            The parameter check costs one read-only pass over the parameters per iteration (their sums; see
            ``_check_finite_parameters``).

    Attributes: ``spec``, ``net``, ``test_nets``, ``iter`` (updates done), ``current_step``, ``history`` (the
    rule's history blobs, Caffe's order), ``smoothed_loss``, ``test_scores`` (the last test's mean scores per
    test net: a list of (output name, value)), ``requested_early_exit``, ``parallel``, ``fused_update`` and
    ``stop_on_nonfinite`` (both may be switched between iterations).
    """

    def __init__(self, solver: str | os.PathLike | Message | SolverSpec, *, train_feed: Feed | None = None,
                 test_feed: TestFeed | None = None, device: torch.device | str | None = None,
                 weights: Sequence[str] | None = None, parallel: DataParallelGroup | None = None,
                 fused_update: bool = True, stop_on_nonfinite: bool = True):
        self.spec = solver if isinstance(solver, SolverSpec) else read_solver_parameter(solver)
        p = self.spec.params
        self.parallel = parallel
        self.fused_update = fused_update
        self.stop_on_nonfinite = stop_on_nonfinite
        log.info("Initializing solver from parameters: \n%s", to_text(self.spec.message).rstrip("\n"))
        self._on_main(self._check_snapshot_prefix)  # only rank 0 writes snapshots
        self.device = torch.device(device) if device is not None else select_device(None, self.spec)
        if parallel is not None and self.device != parallel.device:
            raise SolverError(f"rank {parallel.rank}: the solver's device {self.device} is not its process "
                              f"group's device {parallel.device}")
        if p.random_seed >= 0:
            # Caffe's Solver::Init: Caffe::set_random_seed(random_seed + solver_rank).
            torch.manual_seed(p.random_seed + (parallel.rank if parallel is not None else 0))
        else:
            torch.seed()
        seed = torch.initial_seed()
        train = self.spec.train_net
        self.net = self._build_net(train, seed, f"Creating training net from {train.description}" if train.path
                                   else f"Creating training net specified in {train.description}.")
        self.test_nets: list[Net] = []
        for i, source in enumerate(self.spec.test_nets):
            net = self._build_net(source, (seed + 1 + i) % 2**64,
                                  f"Creating test net (#{i}) specified by {source.description}")
            self._share_trained_layers(net)
            self.test_nets.append(net)
        self.train_feed = train_feed
        self.test_feed = test_feed
        self._check_feeds()
        if parallel is not None:
            self._shard_data_layers()
        self.learnable = self.net.learnable_params()
        for info in self.learnable:
            if info.lr_mult == 0:
                info.parameter.requires_grad_(False)
        self.rule = self.spec.update_rule(p, [info.parameter.detach() for info in self.learnable])
        self.schedule = LearningRateSchedule(p, self.spec.lr_policy)
        self.iter = 0
        self.smoothed_loss = f32(0)
        self._losses: list[f32] = []
        self._iterations_last = 0
        self._diffs: list[torch.Tensor] | None = None
        self._rate = 0.0  # the last update's
        self.test_scores: list[list[tuple[str, float]]] = [[] for _ in self.test_nets]
        self.requested_early_exit = False
        self._snapshot_requested_in_test = False
        self.action_request: Callable[[], SolverAction] | None = None
        self.callbacks: list[Callable[[Solver], None]] = []
        self.load_weights(list(p.weights) if weights is None else weights)
        log.info("Solver scaffolding done.")

    # --- set-up ---------------------------------------------------------------------------------------------

    def _check_snapshot_prefix(self) -> None:
        """Caffe's CheckSnapshotWritePermissions, also when only the final snapshot will be written."""
        p = self.spec.params
        if not (p.snapshot > 0 or p.snapshot_after_train):
            return
        folder = os.path.dirname(self.spec.snapshot_prefix) or "."
        if not os.path.isdir(folder) or not os.access(folder, os.W_OK):
            raise SchemaError(p.location_of("snapshot_prefix"), f"Cannot write to snapshot prefix "
                                                                f"'{self.spec.snapshot_prefix}'. Make sure that the "
                                                                f"directory exists and is writeable.")

    def _build_net(self, source: NetSource, seed: int, announcement: str) -> Net:
        message = source.load()
        phase, level, stages = source.net_state(message)
        log.info("%s", announcement)
        net = Net(message, phase, level=level, stages=stages, seed=seed)
        return net.to(self.device)

    def _share_trained_layers(self, test_net: Net) -> None:
        """Caffe's ShareTrainedLayersWith: a test layer named like a train layer uses its parameter tensors."""
        train_layers = dict(zip(self.net.layer_names, self.net.layers))
        for name, layer in zip(test_net.layer_names, test_net.layers):
            source = train_layers.get(name)
            if source is None or (not len(source.blobs) and not len(layer.blobs)):
                continue
            if len(source.blobs) != len(layer.blobs):
                raise SolverError(f"cannot share the parameters of layer '{name}': the train net's layer has "
                                  f"{len(source.blobs)} blobs, the test net's {len(layer.blobs)}")
            for j, (blob, target) in enumerate(zip(source.blobs, layer.blobs)):
                if blob.shape != target.shape:
                    raise SolverError(f"Cannot share param {j} weights from layer '{name}'; shape mismatch. Source "
                                      f"param shape is {list(blob.shape)}; target param shape is "
                                      f"{list(target.shape)}")
                layer.blobs[j] = blob

    def _check_feeds(self) -> None:
        for net, feed, what in [(self.net, self.train_feed, "train_feed")] + [
                (net, self.test_feed, "test_feed") for net in self.test_nets]:
            if net.fed_blobs and feed is None:
                raise SolverError(f"net '{net.name}' ({net.phase.name}) has blobs fed from outside "
                                  f"({', '.join(net.fed_blobs)}: Input layers or net inputs), which the solver "
                                  f"cannot fill: pass {what}= to Solver (Python API) or produce them with DummyData "
                                  f"or data layers")

    def _shard_data_layers(self) -> None:
        """Each train-net layer with ``shard(rank, world_size)`` (StereoData) reads this rank's share of every
        global batch. Test nets are not sharded: rank 0 alone tests, on the whole test data (Caffe's root
        solver)."""
        for layer in self.net.layers:
            if callable(getattr(layer, "shard", None)):
                layer.shard(self.parallel.rank, self.parallel.world_size)

    def _on_main(self, work: Callable[[], object]):
        """``work()`` here alone, or on rank 0 alone with its failure raised on every rank."""
        return work() if self.parallel is None else self.parallel.run_on_main(work)

    def _all_parameters(self) -> list[torch.Tensor]:
        """Every parameter tensor of the train and test nets once (shared ones once), in the same order on
        every rank."""
        seen: set[int] = set()
        found = []
        for net in [self.net, *self.test_nets]:
            for layer in net.layers:
                for blob in layer.blobs:
                    if id(blob) not in seen:
                        seen.add(id(blob))
                        found.append(blob)
        return found

    def load_weights(self, names: Sequence[str]) -> None:
        """Caffe's LoadNetWeights / CopyLayers: each file (names may be comma-separated) is copied into the
        train net and every test net by layer name (a shape mismatch is a CaffeWeightsError). Data-parallel:
        rank 0 reads the files, then every parameter is broadcast from it (also with no files: the ranks'
        random initialisations differ)."""
        def copy_files() -> None:
            for name in (part for entry in names for part in entry.split(",") if part):
                log.info("Finetuning from %s", name)
                for net in [self.net, *self.test_nets]:
                    copy_from(net, name)

        self._on_main(copy_files)
        if self.parallel is not None:
            self.parallel.broadcast_tensors(self._all_parameters())

    # --- state ----------------------------------------------------------------------------------------------

    @property
    def current_step(self) -> int:
        return self.schedule.current_step

    @property
    def history(self) -> list[torch.Tensor]:
        return self.rule.history

    def learning_rate(self) -> float:
        """GetLearningRate at the current iteration (advances ``current_step`` as Caffe does)."""
        return self.schedule.rate(self.iter)

    def _requested_action(self) -> SolverAction:
        return self.action_request() if self.action_request is not None else SolverAction.NONE

    # --- running --------------------------------------------------------------------------------------------

    def _run(self, net: Net, feed, *feed_args) -> None:
        feeds = {}
        if net.fed_blobs:
            feeds = {name: tensor.to(self.device) for name, tensor in feed(*feed_args).items()}
        net(**feeds)

    def _forward_backward(self, pass_index: int) -> f32:
        self._run(self.net, self.train_feed, self.iter, pass_index)
        if not self.net.loss_weights:
            return f32(0)
        loss = self.net.loss()
        if loss.requires_grad:
            try:
                loss.backward()
            except (RuntimeError, MemoryError) as error:
                requested = allocation_failure(error)
                if requested is None:
                    raise
                raise out_of_memory(f"in the backward pass of iteration {self.iter} of net '{self.net.name}'",
                                    requested) from None
        return f32(loss.item())

    def _update_smoothed_loss(self, loss: f32, start_iter: int) -> None:
        """Caffe's UpdateSmoothedLoss, in float32."""
        average_loss = self.spec.params.average_loss
        if len(self._losses) < average_loss:
            self._losses.append(loss)
            size = len(self._losses)
            self.smoothed_loss = f32(f32(self.smoothed_loss * f32(size - 1) + loss) / f32(size))
        else:
            index = (self.iter - start_iter) % average_loss
            self.smoothed_loss = f32(self.smoothed_loss + f32(loss - self._losses[index]) / f32(average_loss))
            self._losses[index] = loss

    def close(self) -> None:
        """:meth:`Net.close` on the training net and every test net (their data layers' workers)."""
        for net in [self.net, *self.test_nets]:
            net.close()

    def step(self, iters: int) -> None:
        """Caffe's Solver::Step: ``iters`` iterations (fewer when stopped)."""
        p = self.spec.params
        start_iter = self.iter
        stop_iter = self.iter + iters
        self._losses = []
        self.smoothed_loss = f32(0)
        # Caffe leaves iterations_last_ at 0 after a restore, which inflates the first iter/s; start it here.
        self._iterations_last = self.iter
        timer = time.perf_counter()
        while self.iter < stop_iter:
            self._clear_param_diffs()
            if p.test_interval and self.iter % p.test_interval == 0 and (self.iter > 0 or p.test_initialization):
                self._test_all_ranks()
                if self.requested_early_exit:
                    break
            display = p.display and self.iter % p.display == 0
            loss = f32(0)
            for pass_index in range(p.iter_size):
                loss = f32(loss + self._forward_backward(pass_index))
            loss = f32(loss / f32(p.iter_size))
            if self.parallel is not None:
                # Rank 0's action request is polled before the update here, so that it travels with the loss.
                request_value = self._requested_action().value if self.parallel.is_main else 0
                loss, request_value = self.parallel.average_loss_and_action(loss, request_value)
            self._update_smoothed_loss(loss, start_iter)
            if display:
                lapse = f32(time.perf_counter() - timer)
                per_s = f32(f32(self.iter - self._iterations_last) / (lapse if lapse else f32(1)))
                log.info("Iteration %d (%s iter/s, %ss/%d iters), loss = %s", self.iter, cpp_float(per_s),
                         cpp_float(lapse), p.display, cpp_float(self.smoothed_loss))
                timer = time.perf_counter()
                self._iterations_last = self.iter
                self._log_outputs(self.net, "Train", self._train_output_values())
            if self.stop_on_nonfinite and not np.isfinite(loss):
                raise DivergenceError(self._nonfinite_forward(loss))
            self.apply_update()
            if self.stop_on_nonfinite:
                self._check_finite_parameters()
            self.iter += 1
            request = self._requested_action() if self.parallel is None else SolverAction(request_value)
            if (p.snapshot and self.iter % p.snapshot == 0) or request is SolverAction.SNAPSHOT:
                self.snapshot()
            for callback in self.callbacks:
                callback(self)
            if request is SolverAction.STOP:
                self.requested_early_exit = True
                break

    def solve(self, resume_file: str | os.PathLike | None = None) -> None:
        """Caffe's Solver::Solve (see the module docstring)."""
        p = self.spec.params
        log.info("Solving %s", self.net.name)
        log.info("Learning Rate Policy: %s", self.spec.lr_policy.value)
        self.requested_early_exit = False
        if resume_file is not None:
            log.info("Restoring previous solver status from %s", os.fspath(resume_file))
            self.restore(resume_file)
        start_iter = self.iter
        self.step(p.max_iter - self.iter)
        if p.snapshot_after_train and (not p.snapshot or self.iter % p.snapshot != 0):
            self.snapshot()
        if self.requested_early_exit:
            log.info("Optimization stopped early.")
            return
        if p.display and self.iter % p.display == 0:
            with torch.no_grad():
                self._run(self.net, self.train_feed, self.iter, 0)
                loss = f32(self.net.loss().item()) if self.net.loss_weights else f32(0)
            if self.parallel is not None:
                loss, _ = self.parallel.average_loss_and_action(loss, 0)
            self._update_smoothed_loss(loss, start_iter)
            log.info("Iteration %d, loss = %s", self.iter, cpp_float(self.smoothed_loss))
        if p.test_interval and self.iter % p.test_interval == 0:
            self._test_all_ranks()
        log.info("Optimization Done.")

    # --- the update -----------------------------------------------------------------------------------------

    def _clear_param_diffs(self) -> None:
        for info in self.learnable:
            info.parameter.grad = None
        self._diffs = None

    def apply_update(self) -> None:
        """Caffe's SGDSolver::ApplyUpdate on the gradients of the last forward/backward passes (data-parallel:
        first averaged over the ranks, as Caffe's on_gradients_ready)."""
        p = self.spec.params
        if self.parallel is not None:
            self.parallel.average_gradients([info.parameter for info in self.learnable
                                             if info.parameter.requires_grad])
        rate = self._rate = self.learning_rate()
        if p.display and self.iter % p.display == 0:
            log.info("Iteration %d, lr = %s", self.iter, cpp_float(rate))
        with torch.no_grad():
            diffs = [info.parameter.grad if info.parameter.grad is not None else torch.zeros_like(info.parameter)
                     for info in self.learnable]
            self._clip_gradients(diffs)
            local_rates = [float(f32(rate) * f32(info.lr_mult)) for info in self.learnable]
            local_decays = [float(f32(p.weight_decay) * f32(info.decay_mult)) for info in self.learnable]
            shared = {"iteration": self.iter, "diff_scale": float(f32(1) / f32(p.iter_size)),
                      "regularization": self.spec.regularization.value}
            # Each parameter's update depends on nothing but its own tensors, so the order in which they are
            # done, and which ones go together into the fused kernel's one call, does not change any bit.
            fused = [index for index, diff in enumerate(diffs) if self.uses_fused_update(index, diff)]
            if fused:
                # Net::Update included; the update values are left in the diffs, as in Caffe.
                self.rule.fused_update(fused, [self.learnable[i].parameter for i in fused], [diffs[i] for i in fused],
                                       local_rates=[local_rates[i] for i in fused],
                                       local_decays=[local_decays[i] for i in fused], **shared)
            updates = list(diffs)
            on_fused_path = set(fused)
            for index, (info, diff) in enumerate(zip(self.learnable, diffs)):
                if index not in on_fused_path:
                    updates[index] = self.rule.reference_update(index, info.parameter, diff,
                                                                local_rate=local_rates[index],
                                                                local_decay=local_decays[index], **shared)
            for index, info in enumerate(self.learnable):
                if index not in on_fused_path:
                    info.parameter.sub_(updates[index])  # Net::Update: data -= diff
        self._diffs = updates

    _NONFINITE_ADVICE = ("the run is stopped without a snapshot of this state (earlier snapshots are kept); a lower "
                         "base_lr or clip_gradients may help; --nonfinite_effect none trains on, as Caffe does")

    def _nonfinite_forward(self, loss: f32) -> str:
        """The message of a non-finite loss at this iteration: the first layer (in forward order) with a
        non-finite parameter or top, from the last forward pass's blobs."""
        where = "no layer's top or parameters hold non-finite values after the last pass"
        for name, layer in zip(self.net.layer_names, self.net.layers):
            found = self._nonfinite_parameter(name, layer)
            for top in layer.spec.tops if found is None else ():
                blob = self.net.blobs.get(top)
                if (isinstance(blob, torch.Tensor) and blob.is_floating_point()
                        and not bool(torch.isfinite(blob).all())):
                    found = (f"the first layer with non-finite values is '{name}' ({layer.spec.type}): "
                             f"{_nonfinite_count(f'top {top!r}', blob)}")
                    break
            if found is not None:
                where = found
                break
        return f"iteration {self.iter}: the loss is {cpp_float(loss)}; {where}; {self._NONFINITE_ADVICE}"

    @staticmethod
    def _nonfinite_parameter(name: str, layer) -> str | None:
        for index, blob in enumerate(layer.blobs):
            if blob.is_floating_point() and not bool(torch.isfinite(blob).all()):
                return (f"the first layer with non-finite values is '{name}' ({layer.spec.type}): "
                        f"{_nonfinite_count(f'parameter {index}', blob)}")
        return None

    def _check_finite_parameters(self) -> None:
        """After the update: every learnable parameter finite, else a DivergenceError naming the first layer
        whose parameters are not. The sum of every parameter's sum is finite only if every value is (an inf or
        a NaN carries through a sum), and it is one read-only pass (9x faster than ``isfinite``, which writes a
        mask: ``benchmarks/bench_update.py``) with one device round trip; only a sum that is not finite (a NaN,
        an inf, or finite values whose sum overflows) is followed by the exact check, blob by blob."""
        checked = [info.parameter for info in self.learnable if info.parameter.requires_grad]
        if not checked or bool(torch.isfinite(torch.stack([p.detach().sum() for p in checked]).sum())):
            return
        for name, layer in zip(self.net.layer_names, self.net.layers):
            found = self._nonfinite_parameter(name, layer)
            if found is not None:
                raise DivergenceError(f"iteration {self.iter}: after the update (rate {cpp_float(self._rate)}), "
                                      f"{found}; {self._NONFINITE_ADVICE}")

    def uses_fused_update(self, index: int, diff: torch.Tensor) -> bool:
        """Whether learnable parameter ``index``, with gradient ``diff``, is updated by the fused C++ kernel (see
        the class docstring): ``fused_update`` is on, the rule has a kernel and the parameter, its gradient and
        its history blobs are contiguous float32 CPU tensors of one shape."""
        return (self.fused_update and self.rule.fused
                and fused_update_applies(self.learnable[index].parameter, diff, *self.rule.histories_of(index)))

    def _clip_gradients(self, diffs: list[torch.Tensor]) -> None:
        clip = f32(self.spec.params.clip_gradients)
        if clip < 0:
            return
        sumsq = f32(0)
        for diff in diffs:
            flat = diff.reshape(-1)
            sumsq = f32(sumsq + f32(torch.dot(flat, flat).item()))
        l2norm = f32(np.sqrt(sumsq))
        if l2norm > clip:
            scale = f32(clip / l2norm)
            log.info("Gradient clipping: scaling down gradients (L2 norm %s > %s) by scale factor %s",
                     cpp_float(l2norm), cpp_float(clip), cpp_float(scale))
            for diff in diffs:
                diff.mul_(float(scale))

    # --- outputs and testing --------------------------------------------------------------------------------

    @staticmethod
    def _output_values(net: Net) -> list[tuple[str, np.ndarray]]:
        """Each output blob's values (float32, flattened), in Caffe's order (the blob names sorted)."""
        return [(name, net.blobs[name].detach().to("cpu", torch.float32).reshape(-1).numpy())
                for name in sorted(net.outputs)]

    def _train_output_values(self) -> list[tuple[str, np.ndarray]]:
        """The train net's output values; data-parallel: each value's mean over the ranks (the global batch's
        loss for a per-sample mean, as the displayed loss)."""
        outputs = self._output_values(self.net)
        if self.parallel is None or not outputs:
            return outputs
        sizes = [values.size for _, values in outputs]
        means = self.parallel.average_values(np.concatenate([values for _, values in outputs]))
        pieces = np.split(means.astype(np.float32), np.cumsum(sizes)[:-1])
        return [(name, piece) for (name, _), piece in zip(outputs, pieces)]

    @staticmethod
    def _log_outputs(net: Net, kind: str, outputs: list[tuple[str, np.ndarray]]) -> None:
        index = 0
        for name, values in outputs:
            weight = f32(net.loss_weights.get(name, 0.0))
            for value in values:
                loss = f" (* {cpp_float(weight)} = {cpp_float(weight * f32(value))} loss)" if weight else ""
                log.info("    %s net output #%d: %s = %s%s", kind, index, name, cpp_float(value), loss)
                index += 1

    def _test_all_ranks(self) -> None:
        """TestAll on rank 0 alone (Caffe's root solver), while the others wait; then every rank learns whether a
        stop or a snapshot was requested during the test, and a snapshot requested then is taken (by all)."""
        if self.parallel is None:
            self.test_all()
            return
        if self.parallel.is_main:
            self.test_all()
        stop, snapshot = self.parallel.broadcast_object((self.requested_early_exit, self._snapshot_requested_in_test))
        self.requested_early_exit, self._snapshot_requested_in_test = stop, False
        if snapshot:
            self.snapshot()

    def test_all(self) -> None:
        """Caffe's TestAll: every test net, unless a stop was requested."""
        for test_net_id in range(len(self.test_nets)):
            if self.requested_early_exit:
                break
            self.test(test_net_id)

    def test(self, test_net_id: int) -> None:
        """Caffe's Solver::Test: ``test_iter`` forward passes; mean of every output value, logged."""
        p = self.spec.params
        log.info("Iteration %d, Testing net (#%d)", self.iter, test_net_id)
        net = self.test_nets[test_net_id]
        iterations = p.test_iter[test_net_id]
        scores: list[tuple[str, np.ndarray]] | None = None
        loss = f32(0)
        for i in range(iterations):
            request = self._requested_action()
            while request is not SolverAction.NONE:
                if request is SolverAction.SNAPSHOT and self.parallel is not None:
                    self._snapshot_requested_in_test = True  # a snapshot is collective: taken after the test
                elif request is SolverAction.SNAPSHOT:
                    self.snapshot()
                elif request is SolverAction.STOP:
                    self.requested_early_exit = True
                request = self._requested_action()
            if self.requested_early_exit:
                break
            with torch.no_grad():
                self._run(net, self.test_feed, test_net_id, i)
                iteration_loss = f32(net.loss().item()) if net.loss_weights else f32(0)
            if p.test_compute_loss:
                loss = f32(loss + iteration_loss)
            values = self._output_values(net)
            scores = values if scores is None else [(name, total + value) for (name, total), (_, value) in
                                                     zip(scores, values)]
        if self.requested_early_exit:
            log.info("Test interrupted.")
            return
        if p.test_compute_loss:
            log.info("Test loss: %s", cpp_float(f32(loss / f32(iterations))))
        means = [(name, (total / f32(iterations)).astype(np.float32)) for name, total in scores or []]
        self._log_outputs(net, "Test", means)
        self.test_scores[test_net_id] = [(name, float(v)) for name, values in means for v in values]

    # --- snapshots ------------------------------------------------------------------------------------------

    def _snapshot_filename(self, extension: str) -> str:
        return f"{self.spec.snapshot_prefix}_iter_{self.iter}{extension}"

    def snapshot(self) -> SnapshotFiles | None:
        """Caffe's Snapshot: ``<prefix>_iter_<iter>.caffemodel`` (weights, plus the diffs with
        ``snapshot_diff``), the side file and ``.solverstate``, each written atomically. Data-parallel: rank 0
        gathers every rank's random and data state and writes the files; the other ranks return None."""
        rank_states = None if self.parallel is None else self.parallel.gather_objects(local_resume_state(self))
        return self._on_main(lambda: self._write_snapshot(rank_states))

    def _write_snapshot(self, rank_states: list[dict] | None) -> SnapshotFiles:
        """The three files, written as one :class:`~msfnet_caffe.files.atomic.FileGroup`: every file is written and
        flushed before any is renamed into place, the ``.solverstate`` (what a resume names) last, so a failed
        write leaves no file of this iteration and every earlier snapshot as it was."""
        model_filename = self._snapshot_filename(".caffemodel")
        state_filename = self._snapshot_filename(".solverstate")
        side_filename = resume_state_path(state_filename)
        try:
            with FileGroup() as files:
                log.info("Snapshotting to binary proto file %s", model_filename)
                layers = to_caffe_layers(self.net)
                write_diff = self.spec.params.snapshot_diff
                if write_diff:
                    self._attach_diffs(layers)
                model = files.add(model_filename, caffemodel_chunks(layers, name=self.net.name or None,
                                                                    write_diff=write_diff))
                log.info("Snapshotting solver state to binary proto file %s", state_filename)
                history = [h.detach().to("cpu", torch.float32) for h in self.history]
                state = files.add(state_filename, encode_solverstate(SolverState(
                    iter=self.iter, learned_net=model_filename, history=history, current_step=self.current_step)),
                    rename_last=True)
                files.add(side_filename, encode_resume_state(side_filename, self, model_filename,
                                                             {"caffemodel": model, "solverstate": state},
                                                             rank_states))
        except OSError as error:
            raise SolverError(f"{error.filename}: cannot write the snapshot of iteration {self.iter}: "
                              f"{error.strerror or error}; none of its files was written, earlier snapshots are "
                              f"as they were") from None
        return SnapshotFiles(model_filename, state_filename, side_filename)

    def _attach_diffs(self, layers) -> None:
        """Caffe's diffs at snapshot time: the last update values (ApplyUpdate leaves them there), or zeros."""
        diffs = {id(info.parameter): diff for info, diff in zip(self.learnable, self._diffs or [])}
        for layer, net_layer in zip(layers, self.net.layers):
            layer.diffs = [diffs[id(blob)].detach().cpu().float().numpy() if id(blob) in diffs
                           else np.zeros(tuple(blob.shape), np.float32) for blob in net_layer.blobs]

    def restore(self, state_file: str | os.PathLike) -> None:
        """Caffe's Restore of a ``.solverstate`` (written by Caffe or by this solver): iteration, weights
        (``learned_net``, resolved against the current directory as Caffe does; every layer with parameters
        must be in it), ``current_step``, history; then the side file when there is one, whose record of the
        two files is checked before they are read (see :meth:`_restore_from_files`). Data-parallel: rank 0 reads
        the files (they need to exist only there) and every rank gets the same iteration, weights and history,
        and its own part of the side file."""
        path = os.fspath(state_file)
        side = self._on_main(lambda: self._restore_from_files(path))
        rank, world_size = 0, 1
        if self.parallel is not None:
            rank, world_size = self.parallel.rank, self.parallel.world_size
            self.iter, self.schedule.current_step, side = self.parallel.broadcast_object(
                (self.iter, self.schedule.current_step, side))
            self.parallel.broadcast_tensors(self._all_parameters() + list(self.history))
        if side is not None:
            side_path, state = side
            apply_resume_state(side_path, state, self, rank, world_size)
            log.info("Restored the random-number and data-layer state from %s", side_path)

    def _restore_from_files(self, path: str) -> tuple[str, dict] | None:
        """Restores the ``.solverstate`` here; returns (path, contents) of its side file, None without one.

        Beyond Caffe: the side file's record of the snapshot's files is checked first (a changed file is an
        error naming it), the weights file must hold every layer of the net that has parameters, and a file
        that ends early says so."""
        if path.endswith(".h5"):
            raise SolverError(f"{path}: HDF5 solver states are not supported (only BINARYPROTO .solverstate)")
        side_path = resume_state_path(path)
        side = load_resume_state(side_path) if os.path.isfile(side_path) else None
        if side is not None:
            files = {"solverstate": path}
            learned_net = side.get("learned_net")
            if isinstance(learned_net, str) and os.path.isfile(learned_net):
                files["caffemodel"] = learned_net
            check_snapshot_files(side_path, side, files)
        state = read_solverstate(path)
        if side is not None:
            check_resume_iteration(side_path, side, state.iter)
        if len(state.history) != len(self.history):
            if state.size == 0:
                raise SolverError(f"{path}: the file is empty (0 bytes): not a solver state, or one whose writing "
                                  f"was cut off")
            if not state.current_step_present and len(state.history) < len(self.history):
                raise SolverError(f"{path}: the file is truncated: it ends after {len(state.history)} of the "
                                  f"{len(self.history)} history blobs the {self.spec.type_name} solver of net "
                                  f"'{self.net.name}' keeps, without the current_step field that Caffe writes last")
            raise SolverError(f"{path}: Incorrect length of history blobs: the file has {len(state.history)}, the "
                              f"{self.spec.type_name} solver of net '{self.net.name}' keeps {len(self.history)} "
                              f"({self.rule.histories} per learnable parameter, {len(self.learnable)} parameters)")
        for i, (history, saved) in enumerate(zip(self.history, state.history)):
            info = self.learnable[i % len(self.learnable)]
            shape = tuple(history.shape)
            if saved.shape != shape and saved.shape != (1,) * (4 - len(shape)) + shape:
                raise SolverError(f"{path}: history blob {i} has the shape {list(saved.shape)}, but parameter "
                                  f"{info.index} of layer '{info.layer}' has the shape {list(shape)}")
        if state.learned_net:
            if not os.path.isfile(state.learned_net):
                raise SolverError(f"{path}: its learned_net '{state.learned_net}' does not exist (Caffe resolves it "
                                  f"against the current directory, {os.getcwd()})")
            copy_from(self.net, state.learned_net,
                      complete=f"{path} is a snapshot of this net, which has them all: was it written for another "
                               f"net, or was the weights file cut or replaced?")
        self.iter = state.iter
        self.schedule.current_step = state.current_step
        if not state.current_step_present:
            self.schedule.current_step = self.schedule.step_reached(self.iter)
            log.warning("%s has no current_step (written by a Caffe before 2015, or cut just before its last field): "
                        "the learning-rate step is taken from the schedule at iteration %d: %d", path, self.iter,
                        self.schedule.current_step)
        log.info("SGDSolver: restoring history")
        with torch.no_grad():
            for history, saved in zip(self.history, state.history):
                history.copy_(torch.from_numpy(np.ascontiguousarray(saved)).reshape(history.shape))
        if side is not None:
            return side_path, side
        log.info("%s has no %s: random numbers and data layers start afresh (as in Caffe)", path, side_path)
        return None
