"""The memory a net's work needs, known from the shapes before the work, and the memory this machine has free.

:meth:`msfnet_caffe.net.Net.memory_estimate` gives a :class:`MemoryEstimate` (bytes, from the blob shapes alone:
nothing is allocated): the parameters, the peak of a forward without gradients (the blobs alive at once, as the
Net lets go of each after its last reader, plus the running layer's workspace) and the peak of a forward and
backward (every blob of the pass, which autograd and ``Net.blobs`` keep, plus the gradients alive at once during
the backward and the parameters' gradients). :func:`available_bytes` is what the machine can give now: the
kernel's MemAvailable, and the room left under the cgroup's memory limit when the process has one (a container,
a systemd slice). The commands call :func:`require_fits` before any work, so that a pair or a batch that cannot
fit stops in one line that says what it needs, what there is and what to do, instead of failing (or swapping)
part-way. The process's own address-space limit (``ulimit -v``) is not counted: virtual reservations make it a
poor measure of what an allocation needs, and a failure under it is reported where it happens
(:func:`msfnet_caffe.net.out_of_memory`)."""
from __future__ import annotations

import os
from dataclasses import dataclass

from msfnet_caffe.errors import OutOfMemoryError

__all__ = ["CHECK_ENV", "MemoryEstimate", "available_bytes", "check_enabled", "gib", "human_bytes", "mapped_bytes",
           "require_fits"]

# MSFNET_CAFFE_MEMORY_CHECK=off skips the check before the work (where swap or overcommit is meant to be used, or
# to let an allocation fail where it happens); "on" or unset: check.
CHECK_ENV = "MSFNET_CAFFE_MEMORY_CHECK"

# The cgroup v2 files of the process's own group (v1: memory.limit_in_bytes / memory.usage_in_bytes).
_CGROUP_ROOT = "/sys/fs/cgroup"


def gib(nbytes: int) -> str:
    """``1.23 GiB``."""
    return f"{nbytes / 2 ** 30:.2f} GiB"


def human_bytes(nbytes: int) -> str:
    """``1.23 GiB``, ``45.6 MiB`` or ``7.8 KiB``, whichever unit keeps the figure at 1 or more."""
    if nbytes >= 2 ** 30:
        return gib(nbytes)
    if nbytes >= 2 ** 20:
        return f"{nbytes / 2 ** 20:.1f} MiB"
    return f"{nbytes / 2 ** 10:.1f} KiB"


@dataclass(frozen=True)
class MemoryEstimate:
    """Bytes a net needs for the given input shapes: ``parameters`` (its learnable blobs, each shared one once),
    ``forward`` (the peak of a forward without gradients beyond the parameters, the fed blobs included) and
    ``training`` (the peak of a forward and backward beyond the parameters, the parameters' gradients
    included; a solver's history, one or two copies of the parameters, comes on top)."""

    parameters: int
    forward: int
    training: int

    def describe(self) -> str:
        return (f"parameters {human_bytes(self.parameters)}, forward {human_bytes(self.forward)}, forward + "
                f"backward {human_bytes(self.training)}")


def _read_int(path: str) -> int | None:
    try:
        with open(path) as handle:
            text = handle.read().strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None


def _mem_available() -> int | None:
    try:
        with open("/proc/meminfo") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _cgroup_room() -> int | None:
    """Bytes left under this process's cgroup memory limit (None: no limit, or not Linux)."""
    try:
        with open("/proc/self/cgroup") as handle:
            lines = handle.read().splitlines()
    except OSError:
        return None
    for line in lines:
        hierarchy, controllers, path = line.split(":", 2)
        if hierarchy == "0" and controllers == "":  # cgroup v2
            folder = os.path.join(_CGROUP_ROOT, path.lstrip("/"))
            limit, usage = _read_int(os.path.join(folder, "memory.max")), \
                _read_int(os.path.join(folder, "memory.current"))
        elif "memory" in controllers.split(","):  # cgroup v1
            folder = os.path.join(_CGROUP_ROOT, "memory", path.lstrip("/"))
            limit, usage = _read_int(os.path.join(folder, "memory.limit_in_bytes")), \
                _read_int(os.path.join(folder, "memory.usage_in_bytes"))
        else:
            continue
        if limit is not None and usage is not None and limit < 2 ** 60:  # v1 writes "no limit" as a huge number
            return max(limit - usage, 0)
    return None


def available_bytes(device=None) -> tuple[int | None, str]:
    """What the machine can give this process now, and where the figure comes from: on a CUDA ``device`` its
    free memory (``torch.cuda.mem_get_info``); else the smaller of MemAvailable and the room under the cgroup's
    limit (None when neither can be read)."""
    if device is not None and getattr(device, "type", str(device).split(":")[0]) == "cuda":
        import torch

        return int(torch.cuda.mem_get_info(device)[0]), f"free on {device}"
    figures = [(value, name) for value, name in ((_mem_available(), "MemAvailable"),
                                                  (_cgroup_room(), "the cgroup's limit"))
               if value is not None]
    if not figures:
        return None, "unknown"
    return min(figures)


def check_enabled(environ=None) -> bool:
    """Whether the commands compare their estimate with the free memory before the work (:data:`CHECK_ENV`)."""
    from msfnet_caffe.errors import UsageError

    environ = os.environ if environ is None else environ
    value = environ.get(CHECK_ENV, "").strip().lower() or "on"
    if value not in ("on", "off"):
        raise UsageError(f"{CHECK_ENV}={environ[CHECK_ENV]!r}: expected on or off")
    return value == "on"


def mapped_bytes(need: int, device=None) -> int:
    """The memory a peak of ``need`` bytes in use takes from the machine: with the project's caching CPU allocator
    installed (the command line's default) up to 9/8 of it, the most that allocator keeps mapped over the bytes
    ever in use (:mod:`msfnet_caffe.runtime.allocator`); else ``need``."""
    if device is not None and getattr(device, "type", str(device).split(":")[0]) != "cpu":
        return need
    from msfnet_caffe.runtime.allocator import caching_allocator_stats

    return need * 9 // 8 if caching_allocator_stats().installed else need


def require_fits(need: int, what: str, remedy: str, device=None) -> None:
    """An OutOfMemoryError (one line: ``what`` needs ``need``, what there is, ``remedy``) when ``need`` bytes
    (:func:`mapped_bytes`: what the allocator maps for them) exceed what :func:`available_bytes` says is free;
    nothing when it fits, cannot be told, or the check is off (:func:`check_enabled`)."""
    if not check_enabled():
        return
    need = mapped_bytes(need, device)
    available, source = available_bytes(device)
    if available is not None and need > available:
        raise OutOfMemoryError(f"{what} needs about {gib(need)} of memory, and {gib(available)} is free ({source}): "
                               f"{remedy}")
