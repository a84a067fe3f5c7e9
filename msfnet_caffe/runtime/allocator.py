"""The CPU allocator for large activations: :func:`cache_large_blocks` (the command line's choice) and glibc's
settings, :func:`keep_freed_memory`.

MSFNet's activations are tens of megabytes each (a 384 × 768 forward writes blocks of 2 to 75 MB). glibc's
malloc serves a block above its mmap threshold (128 KiB at start, raised dynamically up to 32 MiB on 64-bit as
mapped blocks are freed) with a fresh ``mmap`` and returns it to the kernel on ``free``; the next pass's block of
the same size is fresh memory again, and its first-touch page faults (a zeroed page per 4 KiB) cost as much as
the arithmetic of the cheap layers: the deploy forward at 384 × 768 ran 1.4× (under load) to 2.3× slower than
with the blocks reused on a 2-core AVX2 machine (``benchmarks/bench_net.py`` measures it).

Two remedies, both process-wide:

- :func:`cache_large_blocks` installs the project's caching CPU allocator (``csrc/caching_allocator.h``) as
  torch's CPU allocator, as PyTorch's CUDA allocator caches device memory: each block of at least 1 MiB is mapped
  by it, kept when freed and given to the next request of its size class (sizes rounded up by at most 1/32);
  the bytes it maps are kept within 9/8 of the most ever in use (past that it reuses the head of a larger cached
  block, grows a smaller one with ``mremap``, or unmaps cached blocks first). Training at 384 × 768 then runs as
  fast as with :func:`keep_freed_memory` with about 1 GiB less resident memory (docs/benchmarks.md).
  :func:`caching_allocator_stats` says what it holds, :func:`release_cached_blocks` gives its cache back.
  Tensors allocated before it keep their own deleter; smaller blocks stay with torch's default allocator.
- :func:`keep_freed_memory` raises glibc's mmap and trim thresholds with ``mallopt`` so that such blocks come
  from the heap and stay there after ``free`` for the next pass. The cost: the heap fragments, and the
  resident set after a pass stays near its peak, about 1 GiB above the bytes in use in training at
  384 × 768. It is what the environment settings ``MALLOC_MMAP_THRESHOLD_=4294967296
  MALLOC_TRIM_THRESHOLD_=8589934592`` do, for one process, from inside it. ``mallopt`` takes an ``int``: the
  largest value it can be given is 2 GiB − 1 (``INT_MAX``; glibc 2.36 here accepts it), and older glibc releases
  reject an mmap threshold above ``HEAP_MAX_SIZE / 2`` (32 MiB on 64-bit, ``DEFAULT_MMAP_THRESHOLD_MAX``);
  :func:`keep_freed_memory` tries ``INT_MAX`` first, then 32 MiB, and reports what was accepted (``mallopt``
  returns 1 on success, 0 on refusal). Elsewhere than glibc (musl, macOS, Windows) it does nothing and says why.

The ``msfnet-caffe`` command line calls :func:`cli_tuning` at start-up: :func:`cache_large_blocks`, or
``MSFNET_CAFFE_MALLOC=mallopt`` for :func:`keep_freed_memory`, ``MSFNET_CAFFE_MALLOC=default`` for neither;
an environment that sets glibc's own ``MALLOC_MMAP_THRESHOLD_`` / ``MALLOC_TRIM_THRESHOLD_`` or a
``glibc.malloc`` entry in ``GLIBC_TUNABLES`` is left as it is (the user's explicit settings win). Importing
:mod:`msfnet_caffe` changes nothing: a library user calls one of them where wanted, first thing."""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform
from dataclasses import dataclass, field

__all__ = ["CHOICES", "ENV", "M_MMAP_THRESHOLD", "M_TRIM_THRESHOLD", "CachingAllocatorStats", "Tuning",
           "cache_large_blocks", "caching_allocator_stats", "cli_tuning", "keep_freed_memory",
           "large_blocks_are_mapped", "release_cached_blocks", "set_allocator"]

ENV = "MSFNET_CAFFE_MALLOC"  # the command line's allocator: "cache" (unset), "mallopt" or "default"
CHOICES = ("cache", "mallopt", "default")

# glibc's <malloc.h>
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3

INT_MAX = 2 ** 31 - 1
MMAP_THRESHOLD_MAX_OLD = 32 * 1024 * 1024  # DEFAULT_MMAP_THRESHOLD_MAX on 64-bit: 4 * 1024 * 1024 * sizeof(long)


@dataclass(frozen=True)
class Tuning:
    """What :func:`keep_freed_memory` or :func:`cache_large_blocks` did: ``applied`` is true when it took effect
    (for keep_freed_memory: both settings accepted); ``settings`` maps ``M_MMAP_THRESHOLD`` / ``M_TRIM_THRESHOLD``
    to the value ``mallopt`` accepted, or the caching allocator's smallest cached block; ``reason`` says why
    nothing (or not everything) was done; ``allocator`` names what was set."""

    applied: bool
    settings: dict[str, int] = field(default_factory=dict)
    reason: str = ""
    allocator: str = "glibc malloc"

    def describe(self) -> str:
        if self.applied:
            return f"{self.allocator}: " + ", ".join(f"{k} = {v}" for k, v in self.settings.items())
        return f"glibc malloc defaults ({self.reason})"


def _glibc():
    """The C library as a ctypes handle, or (None, reason) where it is not glibc."""
    libc_name, version = platform.libc_ver()
    if libc_name != "glibc":
        return None, f"not glibc (C library: {libc_name or 'unknown'}, {platform.system()})"
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
        libc.mallopt.restype = ctypes.c_int
    except (OSError, AttributeError) as error:
        return None, f"glibc {version} without a usable mallopt ({error})"
    return libc, ""


def keep_freed_memory() -> Tuning:
    """Raise glibc's mmap and trim thresholds so that freed large blocks are reused (see the module docstring).
    Process-wide and not undone; a no-op, with the reason, where the C library is not glibc."""
    libc, reason = _glibc()
    if libc is None:
        return Tuning(False, {}, reason)
    settings = {}
    for value in (INT_MAX, MMAP_THRESHOLD_MAX_OLD):
        if libc.mallopt(M_MMAP_THRESHOLD, value) == 1:
            settings["M_MMAP_THRESHOLD"] = value
            break
    if libc.mallopt(M_TRIM_THRESHOLD, INT_MAX) == 1:
        settings["M_TRIM_THRESHOLD"] = INT_MAX
    missing = [name for name in ("M_MMAP_THRESHOLD", "M_TRIM_THRESHOLD") if name not in settings]
    return Tuning(not missing, settings, f"mallopt refused {', '.join(missing)}" if missing else "")


def _operators():
    """torch.ops.msfnet_caffe, the operator library loaded (the caching allocator lives in it)."""
    import torch

    from msfnet_caffe.ops import _library

    _library.load_library()
    return torch.ops.msfnet_caffe


def cache_large_blocks() -> Tuning:
    """Installs the caching CPU allocator (see the module docstring) for the rest of the process; ``settings``
    says the smallest block it caches. Calling it again changes nothing."""
    operators = _operators()
    operators.caching_allocator_install()
    return Tuning(True, {"smallest cached block (bytes)": operators.caching_allocator_min_block()}, "",
                  "caching CPU allocator")


@dataclass(frozen=True)
class CachingAllocatorStats:
    """What the caching CPU allocator holds (bytes) and how it served its requests (counts): ``hits`` from a
    cached block of their size class, ``trims`` from the head of a larger one, ``grows`` by a smaller one grown,
    ``misses`` by fresh memory; ``unmapped_bytes`` given back to the kernel in all."""

    installed: bool
    in_use_bytes: int
    cached_bytes: int
    mapped_bytes: int
    peak_in_use_bytes: int
    peak_mapped_bytes: int
    hits: int
    trims: int
    grows: int
    misses: int
    unmapped_bytes: int


def caching_allocator_stats() -> CachingAllocatorStats:
    ops = _operators()
    return CachingAllocatorStats(bool(ops.caching_allocator_installed()), *ops.caching_allocator_stats())


def release_cached_blocks() -> int:
    """Unmaps the caching allocator's free blocks (the next requests map fresh memory); returns the bytes."""
    return int(_operators().caching_allocator_release())


def cli_tuning(environ=None) -> Tuning:
    """The command line's start-up call: :func:`cache_large_blocks`, or what ``MSFNET_CAFFE_MALLOC`` picks
    (``mallopt``: :func:`keep_freed_memory`; ``default``: nothing), unless the environment sets glibc's malloc
    itself. Another value of ``MSFNET_CAFFE_MALLOC`` is a :class:`~msfnet_caffe.errors.UsageError`."""
    from msfnet_caffe.errors import UsageError

    environ = os.environ if environ is None else environ
    choice = environ.get(ENV, "").strip().lower() or "cache"
    if choice not in CHOICES:
        raise UsageError(f"{ENV}={environ[ENV]!r}: expected one of {', '.join(CHOICES)}")
    if choice == "default":
        return Tuning(False, {}, f"{ENV}=default")
    own = [name for name in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_") if name in environ]
    if "glibc.malloc" in environ.get("GLIBC_TUNABLES", ""):
        own.append("GLIBC_TUNABLES")
    if own:
        return Tuning(False, {}, f"the environment sets {', '.join(own)}")
    return set_allocator(choice)


def set_allocator(choice: str) -> Tuning | None:
    """One of :data:`CHOICES`: ``cache`` :func:`cache_large_blocks`, ``mallopt`` :func:`keep_freed_memory`,
    ``default`` nothing (None)."""
    if choice not in CHOICES:
        raise ValueError(f"set_allocator: expected one of {', '.join(CHOICES)}, got {choice!r}")
    return {"cache": cache_large_blocks, "mallopt": keep_freed_memory}.get(choice, lambda: None)()


class _Mallinfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks",
                 "keepcost")]


def large_blocks_are_mapped(nbytes: int = 64 * 1024 * 1024) -> bool | None:
    """Whether a block of ``nbytes`` gets its own mmap now (glibc's defaults) rather than coming from the heap
    (after :func:`keep_freed_memory`): mallocs one, compares ``mallinfo2().hblks`` (glibc 2.33+), frees it.
    None where that cannot be told (not glibc, no mallinfo2)."""
    libc, _ = _glibc()
    if libc is None or not hasattr(libc, "mallinfo2"):
        return None
    libc.mallinfo2.restype = _Mallinfo2
    libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
    libc.free.argtypes = [ctypes.c_void_p]
    before = libc.mallinfo2().hblks
    block = libc.malloc(nbytes)
    if not block:
        return None
    try:
        return libc.mallinfo2().hblks > before
    finally:
        libc.free(block)
