"""``caffe time`` for msfnet-caffe nets: per-iteration forward-backward times and every layer's forward and
backward time, as Caffe's ``time`` command measures and prints them.

Caffe times each layer's ``Forward`` in net order and each layer's ``Backward`` in reverse order, one layer at
a time. :func:`time_net` does the same on a PyTorch graph:

* forward: the Net's ordinary forward, with a timer around every layer call (module hooks), so a layer's
  forward time is exactly its own call;
* backward: layer by layer in reverse order, ``torch.autograd.grad`` from the layer's tops to its bottoms and
  parameters, with the tops' gradients the ones the later layers produced (a loss top's gradient is its loss
  weight, as Caffe's; a net with ``force_backward`` and no loss gets ones on its outputs). ``autograd.grad``
  runs only the graph between those tops and bottoms, so a layer's backward time is its own backward, as in
  Caffe, and the chain gives the same gradients as one ``loss.backward()`` (``tests/test_timing.py`` checks
  this).

Input blobs (Input layers, net inputs) are fed random values of their declared shapes: uniform [0, 255) for
3-channel blobs (images), [0, 32) for the others (disparities, labels). Generator layers (DummyData, data
layers) produce their own. Timings use ``time.perf_counter``; a layer without tops needing a gradient reports
0 backward time.

A time means little without its machine: :func:`describe_machine` gives the CPU model, its widest vector
instruction set (``/proc/cpuinfo``'s flags) and the kernels' (``msfnet_caffe.ops.cpu_isa()``), and the float32
matmul rate measured now (:func:`measure_matmul`, the practical compute peak). Every benchmark prints it in its
header and the demo in its announcement. :func:`measure_copy` gives the other practical peak, the float32 copy
bandwidth; the benchmarks' floors (roofline: max(FLOPs / matmul rate, bytes / copy bandwidth)) use both.
"""
from __future__ import annotations

import os
import platform
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

__all__ = ["CopyRate", "LayerTime", "Machine", "MatmulRate", "TimingReport", "cpu_instruction_set", "cpu_model",
           "describe_machine", "format_report", "measure_copy", "measure_matmul", "random_feeds", "time_net"]

MS = 1e3


@dataclass
class LayerTime:
    name: str
    type: str
    forward_s: list[float] = field(default_factory=list)
    backward_s: list[float] = field(default_factory=list)

    @property
    def forward_ms(self) -> float:
        return sum(self.forward_s) / max(len(self.forward_s), 1) * MS

    @property
    def backward_ms(self) -> float:
        return sum(self.backward_s) / max(len(self.backward_s), 1) * MS


@dataclass
class TimingReport:
    iterations: int
    initial_loss: float | None
    iteration_s: list[float]
    forward_s: list[float]
    backward_s: list[float]
    layers: list[LayerTime]
    total_s: float


def random_feeds(net, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random values for the net's fed blobs (see the module docstring)."""
    generator = torch.Generator().manual_seed(seed)
    feeds = {}
    for name, shape in net.fed_blobs.items():
        scale = 255.0 if len(shape) >= 2 and shape[1] == 3 else 32.0
        feeds[name] = torch.rand(shape, generator=generator) * scale
    return feeds


def _producers(net) -> dict[tuple[int, int], tuple[int, int]]:
    """(layer, bottom index) -> (layer, top index) of the value it reads (names rebind at in-place layers)."""
    current: dict[str, tuple[int, int]] = {}
    producers = {}
    for index, layer in enumerate(net.layers):
        for i, name in enumerate(layer.spec.bottoms):
            if name in current:
                producers[(index, i)] = current[name]
        for j, name in enumerate(layer.spec.tops):
            current[name] = (index, j)
    return producers


class _Recorder:
    """Module hooks that time each layer's forward and keep its bottoms and tops for the backward pass."""

    def __init__(self, net):
        self.net = net
        self.calls: dict[int, tuple[tuple[torch.Tensor, ...], tuple[torch.Tensor, ...], float]] = {}
        self._started: dict[int, float] = {}
        self._handles = []
        for index, layer in enumerate(net.layers):
            self._handles.append(layer.register_forward_pre_hook(self._before(index)))
            self._handles.append(layer.register_forward_hook(self._after(index)))

    def _before(self, index: int) -> Callable:
        def hook(module, bottoms):
            self._started[index] = time.perf_counter()
        return hook

    def _after(self, index: int) -> Callable:
        def hook(module, bottoms, tops):
            elapsed = time.perf_counter() - self._started[index]
            self.calls[index] = (tuple(bottoms), tuple(tops) if isinstance(tops, tuple) else (tops,), elapsed)
        return hook

    def remove(self) -> None:
        for handle in self._handles:
            handle.remove()


def _layer_backward(net, calls, timings: list[LayerTime], producers) -> float:
    """Backpropagates layer by layer in reverse order; returns the total time. Leaves parameter gradients in
    ``.grad`` (accumulated, as ``loss.backward()`` would)."""
    grads: dict[tuple[int, int], torch.Tensor] = {}
    total = 0.0
    for index in range(len(net.layers) - 1, -1, -1):
        if index not in calls:
            continue
        layer = net.layers[index]
        bottoms, tops, _ = calls[index]
        outputs, top_grads = [], []
        for j, (name, top) in enumerate(zip(layer.spec.tops, tops)):
            grad = grads.pop((index, j), None)
            weight = net.loss_weights.get(name)
            if weight is None and not net.loss_weights and net.force_backward and name in net.outputs:
                weight = 1.0  # force_backward without a loss: Caffe backpropagates whatever the top diffs hold
            if weight is not None and net.blobs.get(name) is top:  # Net.loss() weighs the last value
                grad = torch.full_like(top, weight) if grad is None else grad + weight
            if grad is not None and top.requires_grad:
                outputs.append(top)
                top_grads.append(grad)
        wanted = [i for i, b in enumerate(bottoms) if b.requires_grad]
        params = [p for p in layer.blobs if p.requires_grad]
        if not outputs or not (wanted or params):
            timings[index].backward_s.append(0.0)
            continue
        start = time.perf_counter()
        results = torch.autograd.grad(outputs, [bottoms[i] for i in wanted] + params, top_grads, allow_unused=True)
        elapsed = time.perf_counter() - start
        total += elapsed
        timings[index].backward_s.append(elapsed)
        for i, grad in zip(wanted, results[:len(wanted)]):
            source = producers.get((index, i))
            if grad is not None and source is not None:
                grads[source] = grad if source not in grads else grads[source] + grad
        for param, grad in zip(params, results[len(wanted):]):
            if grad is not None:
                param.grad = grad if param.grad is None else param.grad + grad
    return total


def time_net(net, iterations: int = 50, feeds: dict[str, torch.Tensor] | None = None,
             log: Callable[[str], None] | None = None) -> TimingReport:
    """Caffe's ``time``: one warm-up forward-backward (its loss is the initial loss), then ``iterations`` timed
    forward-backward passes. ``log`` receives Caffe's lines up to the per-iteration ones, as they happen
    (``Performing Forward``, ``Initial loss: L``, ``Performing Backward``, ``*** Benchmark begins ***``,
    ``Testing for N iterations.``, ``Iteration: i forward-backward time: t ms.``); :func:`format_report` gives
    the rest."""
    if iterations < 1:
        raise ValueError(f"iterations must be at least 1, got {iterations}")
    log = log or (lambda line: None)
    feeds = random_feeds(net) if feeds is None else feeds
    timings = [LayerTime(name, layer.spec.type) for name, layer in zip(net.layer_names, net.layers)]
    producers = _producers(net)
    recorder = _Recorder(net)
    # Each reader of a shared blob gets its own alias node (the Net's split views), so one layer's
    # autograd.grad never runs into another reader's part of the graph.
    keep_history, net.keep_history = net.keep_history, True
    try:
        log("Performing Forward")
        net.zero_grad(set_to_none=True)
        net(**feeds)
        initial = float(net.loss().detach()) if net.loss_weights else None
        if initial is not None:
            log(f"Initial loss: {initial:.6g}")
        log("Performing Backward")
        _layer_backward(net, recorder.calls, [LayerTime(t.name, t.type) for t in timings], producers)
        log("*** Benchmark begins ***")
        log(f"Testing for {iterations} iterations.")
        iteration_s, forward_s, backward_s = [], [], []
        begin = time.perf_counter()
        for i in range(1, iterations + 1):
            net.zero_grad(set_to_none=True)
            recorder.calls.clear()
            start = time.perf_counter()
            net(**feeds)
            forward = time.perf_counter() - start
            for index, (_, _, elapsed) in recorder.calls.items():
                timings[index].forward_s.append(elapsed)
            backward = _layer_backward(net, recorder.calls, timings, producers)
            iteration_s.append(time.perf_counter() - start)
            forward_s.append(forward)
            backward_s.append(backward)
            log(f"Iteration: {i} forward-backward time: {iteration_s[-1] * MS:.5g} ms.")
        total = time.perf_counter() - begin
    finally:
        net.keep_history = keep_history
        recorder.remove()
        recorder.calls.clear()
    return TimingReport(iterations, initial, iteration_s, forward_s, backward_s, timings, total)


def format_report(report: TimingReport, sort: str = "time") -> list[str]:
    """Caffe's ``time`` output after the per-iteration lines: the per-layer averages (sorted by forward +
    backward time, or in net order with ``sort="net"``), then the averages of the passes and the total."""
    layers = list(report.layers)
    if sort == "time":
        layers.sort(key=lambda t: t.forward_ms + t.backward_ms, reverse=True)
    elif sort != "net":
        raise ValueError(f"sort must be 'time' or 'net', got {sort!r}")
    width = max([10] + [len(t.name) for t in layers])
    lines = ["Average time per layer: "]
    for t in layers:
        lines.append(f"{t.name:>{width}}\tforward: {t.forward_ms:.5g} ms.")
        lines.append(f"{t.name:>{width}}\tbackward: {t.backward_ms:.5g} ms.")
    n = report.iterations
    lines.append(f"Average Forward pass: {sum(report.forward_s) / n * MS:.5g} ms.")
    lines.append(f"Average Backward pass: {sum(report.backward_s) / n * MS:.5g} ms.")
    lines.append(f"Average Forward-Backward: {sum(report.iteration_s) / n * MS:.5g} ms.")
    lines.append(f"Total Time: {report.total_s * MS:.5g} ms.")
    lines.append("*** Benchmark ends ***")
    return lines


# --- the machine ---------------------------------------------------------------------------------------------

class _TimedRuns:
    """``min_s`` / ``median_s`` of a measurement's ``times_s``."""

    times_s: tuple[float, ...]

    @property
    def min_s(self) -> float:
        return min(self.times_s)

    @property
    def median_s(self) -> float:
        return statistics.median(self.times_s)


def _timed(operation: Callable[[], object], repeats: int) -> tuple[float, ...]:
    """One warm-up call of ``operation``, then the seconds of ``repeats`` timed ones."""
    if repeats < 1:
        raise ValueError(f"repeats must be at least 1, got {repeats}")
    operation()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        operation()
        times.append(time.perf_counter() - start)
    return tuple(times)


@dataclass(frozen=True)
class MatmulRate(_TimedRuns):
    """Timed float32 ``n × n @ n × n`` products on the CPU; the rate is 2·n³ FLOPs over the fastest one."""

    n: int
    times_s: tuple[float, ...]

    @property
    def flops(self) -> int:
        return 2 * self.n ** 3

    @property
    def gflops(self) -> float:
        return self.flops / self.min_s / 1e9


def measure_matmul(repeats: int = 5, n: int = 2048) -> MatmulRate:
    """One warm-up product, then ``repeats`` timed ones, with torch's current thread count."""
    generator = torch.Generator().manual_seed(0)
    a, b = torch.randn(n, n, generator=generator), torch.randn(n, n, generator=generator)
    c = torch.empty(n, n)
    return MatmulRate(n, _timed(lambda: torch.mm(a, b, out=c), repeats))


@dataclass(frozen=True)
class CopyRate(_TimedRuns):
    """Timed float32 ``dst.copy_(src)`` of ``mbytes`` MiB; bytes moved = 2 × the buffer (read + write), the
    rate is that over the fastest copy (the practical memory-bandwidth peak)."""

    mbytes: int
    times_s: tuple[float, ...]

    @property
    def bytes_moved(self) -> int:
        return 2 * self.mbytes * 1024 * 1024

    @property
    def gbytes_per_s(self) -> float:
        return self.bytes_moved / self.min_s / 1e9


def measure_copy(repeats: int = 5, mbytes: int = 256) -> CopyRate:
    """One warm-up copy, then ``repeats`` timed ones, with torch's current thread count."""
    src = torch.randn(mbytes * 1024 * 1024 // 4, generator=torch.Generator().manual_seed(0))
    dst = torch.empty_like(src)
    return CopyRate(mbytes, _timed(lambda: dst.copy_(src), repeats))


def _cpuinfo_field(name: str) -> str | None:
    """The first ``name : value`` of /proc/cpuinfo (None where there is no such file or field)."""
    try:
        with open("/proc/cpuinfo") as info:
            for line in info:
                key, _, value = line.partition(":")
                if key.strip().lower() == name:
                    return value.strip()
    except OSError:
        pass
    return None


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo; elsewhere what ``platform`` knows)."""
    return _cpuinfo_field("model name") or platform.processor() or platform.machine() or "unknown CPU"


# The vector instruction sets that decide the matmul and kernel speed, widest first, with the flags they need.
_INSTRUCTION_SETS = (("AVX-512", {"avx512f"}), ("AVX2", {"avx2", "fma"}), ("AVX", {"avx"}), ("SSE4.2", {"sse4_2"}))
_KERNEL_ISA_NAMES = {"avx512": "AVX-512", "avx2": "AVX2", "generic": "baseline"}


def cpu_instruction_set(flags: str | None = None) -> str:
    """The widest of AVX-512, AVX2 (with FMA), AVX, SSE4.2 that the CPU's flags (/proc/cpuinfo's ``flags``
    line, or ``flags``) list; without a flags line, the widest the kernels found (``ops.cpu_isa()``)."""
    flags = flags if flags is not None else _cpuinfo_field("flags")
    if flags is None:
        from msfnet_caffe.ops import cpu_isa

        return _KERNEL_ISA_NAMES.get(cpu_isa(), cpu_isa())
    present = set(flags.split())
    return next((name for name, needed in _INSTRUCTION_SETS if needed <= present), "baseline")


@dataclass(frozen=True)
class Machine:
    """What a timing was measured on (see the module docstring)."""

    cpu_model: str
    instruction_set: str
    kernel_isa: str
    cpus: int
    threads: int
    matmul: MatmulRate
    load_average: float | None  # the 1-minute one, when the matmul was measured: other work slows everything

    def describe(self) -> str:
        """``AMD EPYC, AVX2 (kernels: avx2), 2 CPUs, 2 threads; float32 matmul 125 GFLOP/s (2048², best of 5);
        load average 0.31``."""
        load = f"; load average {self.load_average:.2f}" if self.load_average is not None else ""
        return (f"{self.cpu_model}, {self.instruction_set} (kernels: {self.kernel_isa}), {self.cpus} CPUs, "
                f"{self.threads} threads; float32 matmul {self.matmul.gflops:.0f} GFLOP/s ({self.matmul.n}², best "
                f"of {len(self.matmul.times_s)}){load}")

    def as_dict(self) -> dict:
        return {"cpu_model": self.cpu_model, "instruction_set": self.instruction_set, "kernel_isa": self.kernel_isa,
                "cpus": self.cpus, "threads": self.threads, "matmul_n": self.matmul.n,
                "matmul_times_s": list(self.matmul.times_s), "matmul_gflops": self.matmul.gflops,
                "load_average": self.load_average}


def describe_machine(matmul_repeats: int = 5) -> Machine:
    """This machine, with its matmul rate measured now (one to a few seconds on 2 cores)."""
    from msfnet_caffe.ops import cpu_isa

    try:
        load = os.getloadavg()[0]
    except (AttributeError, OSError):  # not on every platform
        load = None
    return Machine(cpu_model(), cpu_instruction_set(), cpu_isa(), os.cpu_count() or 1, torch.get_num_threads(),
                   measure_matmul(matmul_repeats), load)
