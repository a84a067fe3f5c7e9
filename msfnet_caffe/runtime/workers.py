"""Worker processes that end with their owner, start from the owner's own package, and report their failures.

Every process pool of the project (the data loaders' workers, the synthetic generator, the CRL filter) goes
through this module, for three rules:

- **They import the package their owner runs.** Workers start from a fork server (``forkserver``; ``spawn``
  where there is none), never a plain ``fork`` of a process whose thread pools (OpenCV's, torch's) would hang
  the child. CPython starts its fork server with ``python -c``, so its first ``sys.path`` entry is the current
  directory, and it preloads modules before it would apply the owner's ``sys.path``: run from a source checkout,
  it would import that checkout's ``msfnet_caffe`` (without a built ``_C``) even when the owner runs the
  installed package. :func:`worker_context` therefore starts the server from the folder that holds the very
  ``msfnet_caffe`` this process imported; each worker then changes to the owner's directory as usual.
- **They end with their owner, however it ends** (SIGKILL included): :func:`watch_parent`, called first in every
  worker, ends the worker within about a second of its owner's end. A fork server's children are not the
  owner's children (``PR_SET_PDEATHSIG`` would watch the server, and the server stays alive as long as its
  children do), so the worker watches the owner's process itself (a pidfd where Linux has one). Nor does an
  owner wait for them when it exits with a loader still open (an error ended its run before the loader's
  ``close()``): :func:`end_workers_at_exit` kills them first, since they ignore the SIGTERM that multiprocessing
  would stop them with.
- **A worker that fails reports why.** :class:`Deferred` objects are what workers receive instead of the
  project's own functions and objects: this module imports nothing but the standard library, so a worker can
  always unpickle them, and the import of the real code happens inside the call, where a failure (a broken
  installation, a missing extension) becomes a :class:`WorkerError` carrying the worker's own error and
  traceback, raised in the owner within seconds. :func:`parallel_map` is the pool of the one-off jobs.

This module imports only the standard library (see the third rule) and :mod:`msfnet_caffe.errors`, which does
too (WorkerError is one of the project's errors); keep it so.
"""
from __future__ import annotations

import atexit
import concurrent.futures
import importlib
import multiprocessing
import os
import pickle
import select
import signal
import sys
import threading
import time
import traceback
from collections.abc import Iterable, Iterator
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

from msfnet_caffe.errors import MsfnetCaffeError

__all__ = ["Deferred", "WorkerError", "end_workers_at_exit", "parallel_map", "start_worker", "watch_parent",
           "worker_context"]

# Modules the fork server imports once: the first leaves SIGTERM / SIGHUP to the owner (see there), the other
# saves each worker from importing torch and OpenCV again.
FORKSERVER_PRELOAD = ["msfnet_caffe.runtime._forkserver_preload", "msfnet_caffe.data.stream"]

# The folder holding the msfnet_caffe package this process runs (site-packages, or a source checkout).
_PACKAGE_PARENT = str(Path(__file__).resolve().parents[2])
_FORKSERVER_LOCK = threading.Lock()
_EXIT_HANDLER_REGISTERED = False


class WorkerError(MsfnetCaffeError, RuntimeError):
    """A worker process failed. The message (one line) names the job and carries the worker's own error, its
    type and text, or says how the worker died when it could not report; ``worker_traceback`` is the worker's
    traceback when it had one."""

    def __init__(self, message: str, worker_traceback: str = ""):
        super().__init__(message, worker_traceback)  # both in args: the error crosses processes as a pickle

    @property
    def worker_traceback(self) -> str:
        return self.args[1]

    def __str__(self) -> str:
        return self.args[0]


def worker_context() -> multiprocessing.context.BaseContext:
    """The start method of every worker (see the module docstring); starts the fork server if it is not running.

    The server is started with the current directory set, for the few milliseconds of its start, to the folder
    holding this process's ``msfnet_caffe``, so that the modules it preloads are this process's own."""
    _register_exit_handler()
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(FORKSERVER_PRELOAD)
    from multiprocessing import forkserver

    with _FORKSERVER_LOCK:
        previous = os.getcwd()
        os.chdir(_PACKAGE_PARENT)
        try:
            forkserver.ensure_running()
        finally:
            os.chdir(previous)
    return context


def _register_exit_handler() -> None:
    """Registers :func:`end_workers_at_exit` once, at the first :func:`worker_context`: after
    ``multiprocessing.util`` registered its own exit handler, so that ours runs first (atexit runs in reverse
    order of registration)."""
    global _EXIT_HANDLER_REGISTERED
    with _FORKSERVER_LOCK:
        if not _EXIT_HANDLER_REGISTERED:
            import multiprocessing.util  # noqa: F401  (its handler first, so that ours runs before it)

            atexit.register(end_workers_at_exit)
            _EXIT_HANDLER_REGISTERED = True


def end_workers_at_exit(timeout: float = 5.0) -> None:
    """Kills (SIGKILL) this process's daemonic children that are still alive, and reaps them.

    Run at interpreter exit, before multiprocessing's own handler, which would stop them with SIGTERM and then
    join them without a limit: the workers ignore SIGTERM (:func:`start_worker`), so a data loader left open
    (an error ended the training before its ``close()``) would hold the exit for ever. The only daemonic
    children of the project's processes are data workers, whose owner is ending anyway."""
    for child in multiprocessing.active_children():
        if child.daemon:
            child.kill()
    deadline = time.monotonic() + timeout
    for child in multiprocessing.active_children():
        if child.daemon:
            child.join(max(0.0, deadline - time.monotonic()))


def _alive(pid: int) -> bool:
    """Whether process ``pid`` exists and has not ended (a zombie has ended)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/stat", "rb") as stat:
            return stat.read().rsplit(b")", 1)[1].split()[0] != b"Z"
    except (OSError, IndexError):
        return True  # no /proc: os.kill's answer stands


def watch_parent(pid: int, *, poll_interval: float = 0.5) -> None:
    """Ends this process (``os._exit(0)``) as soon as process ``pid`` ends, from a daemon thread: at once with a
    pidfd (Linux ≥ 5.3), else within ``poll_interval`` seconds. A process that has already ended ends this one
    now. Called first in every worker with its owner's pid."""
    try:
        handle = os.pidfd_open(pid) if hasattr(os, "pidfd_open") else None
    except ProcessLookupError:
        os._exit(0)
    except OSError:
        handle = None  # e.g. seccomp forbids pidfd_open: poll
    if handle is None and not _alive(pid):
        os._exit(0)

    def wait_for_owner() -> None:
        if handle is not None:
            select.select([handle], [], [])  # a pidfd becomes readable when its process ends
        else:
            while _alive(pid):
                time.sleep(poll_interval)
        os._exit(0)

    threading.Thread(target=wait_for_owner, name=f"watch-owner-{pid}", daemon=True).start()


def start_worker(owner_pid: int, worker_id: int | None = None) -> None:
    """A worker's first call (a pool's initializer; with ``worker_id``, a DataLoader's ``worker_init_fn``):
    SIGINT, SIGTERM and SIGHUP ignored, and :func:`watch_parent` on ``owner_pid``.

    The signals are the owner's to act on: Ctrl-C reaches the whole foreground process group, torchrun sends
    SIGTERM to each rank's group, and a worker that died of them would turn the owner's snapshot-and-stop into a
    data error. A worker ends when its owner shuts it down or ends."""
    for name in ("SIGINT", "SIGTERM", "SIGHUP"):
        if hasattr(signal, name):
            signal.signal(getattr(signal, name), signal.SIG_IGN)
    watch_parent(owner_pid)


def _failure(what: str) -> WorkerError:
    """The WorkerError of the exception being handled."""
    error = sys.exc_info()[1]
    text = "".join(traceback.format_exception_only(type(error), error)).strip()
    return WorkerError(f"{what} failed in worker process {os.getpid()}: {text}", traceback.format_exc())


class Deferred:
    """``module:name`` (a function or class of the project), bound to ``args``, resolved in the worker on first
    use; or, with :meth:`of_object`, an object sent as its pickle. Either way a worker can receive it without
    importing the project (see the module docstring); a failure to import or unpickle raises
    :class:`WorkerError` with the worker's traceback.

    Calling it calls ``name(*args, *call_args)``; indexing (``deferred[i]``, as a DataLoader's dataset) indexes
    the object, and with ``failure_key`` a failure to resolve gives the item ``{failure_key: the WorkerError}``
    instead of raising (so the error reaches the owner as it is, not re-wrapped by the DataLoader)."""

    def __init__(self, module: str, name: str, *args: Any):
        self.module, self.name, self.args = module, name, args
        self.failure_key: str | None = None
        self._pickled: bytes | None = None
        self._target: Any = None

    @classmethod
    def of_object(cls, value: Any, *, failure_key: str | None = None) -> "Deferred":
        deferred = cls(type(value).__module__, type(value).__qualname__)
        deferred._pickled = pickle.dumps(value)
        deferred.failure_key = failure_key
        return deferred

    def __getstate__(self) -> dict:
        return {"module": self.module, "name": self.name, "args": self.args, "failure_key": self.failure_key,
                "_pickled": self._pickled}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state, _target=None)

    def resolve(self) -> Any:
        if self._target is None:
            what = f"loading {self.module}.{self.name}"
            try:
                if self._pickled is not None:
                    self._target = pickle.loads(self._pickled)
                else:
                    self._target = getattr(importlib.import_module(self.module), self.name)
            except Exception:
                raise _failure(what) from None
        return self._target

    def __call__(self, *call_args: Any) -> Any:
        return self.resolve()(*self.args, *call_args)

    def __getitem__(self, item: Any) -> Any:
        if self.failure_key is None:
            return self.resolve()[item]
        try:
            target = self.resolve()
        except WorkerError as error:
            return {self.failure_key: error}
        return target[item]

    def __len__(self) -> int:
        return len(self.resolve())

    def __repr__(self) -> str:
        return f"Deferred({self.module}.{self.name})"


def parallel_map(function: tuple[str, str], tasks: Iterable[Any], *, processes: int, job: str,
                 chunksize: int = 1) -> Iterator[Any]:
    """``function(task)`` for each task, in order, in ``processes`` worker processes (in this process when
    ``processes`` ≤ 1). ``function`` is ``(module, name)``, imported in each worker. The workers end with this
    process; an error in a worker (its import included) is raised here as it was raised there, or as a
    :class:`WorkerError` naming ``job`` and carrying the worker's traceback; a worker that dies without a word
    (killed, crashed) is a WorkerError too. Leaving the iteration early cancels the tasks not yet started."""
    module, name = function
    if processes <= 1:
        target = getattr(importlib.import_module(module), name)
        yield from map(target, tasks)
        return
    executor = concurrent.futures.ProcessPoolExecutor(
        processes, mp_context=worker_context(), initializer=start_worker, initargs=(os.getpid(),))
    try:
        try:
            yield from executor.map(Deferred(module, name), tasks, chunksize=chunksize)
        except BrokenProcessPool as error:
            raise WorkerError(f"{job}: a worker process died without reporting an error ({error}); anything it "
                              f"printed is above") from None
        except WorkerError as error:
            raise WorkerError(f"{job}: {error}", error.worker_traceback) from None
    finally:
        executor.shutdown(wait=True, cancel_futures=True)
