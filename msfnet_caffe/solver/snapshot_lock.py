"""One training run per snapshot prefix.

Two runs writing ``<prefix>_iter_<N>.*`` at once would mix their snapshots: iteration N's ``.caffemodel`` from
one run and its ``.solverstate`` from the other, a state of neither. :class:`SnapshotPrefixLock` holds an
advisory ``flock`` on ``<prefix>.lock`` for the whole run (``msfnet-caffe train`` takes it before iteration 0);
a second run with the same prefix stops at its start with one line naming the process that holds it. The kernel
releases the lock when its process ends, however it ends (``kill -9`` included), so a lock is never stale; the
file itself stays (removing it would let a third run lock a new file while the second still holds the old one)
and holds the last holder's description, for the message.

Holding the lock also makes the prefix's temporary files (``.<prefix>_iter_N.*.tmp``, what a writer killed in
the middle of a snapshot leaves) safe to remove: no other run can be writing them
(:func:`remove_stale_temporaries`).
"""
from __future__ import annotations

import datetime
import errno
import fcntl
import logging
import os
import socket
import sys
from pathlib import Path

from msfnet_caffe.files.atomic import temporary_files
from msfnet_caffe.errors import MsfnetCaffeError

__all__ = ["SnapshotPrefixInUse", "SnapshotPrefixLock", "lock_path", "remove_stale_temporaries"]

log = logging.getLogger("msfnet_caffe.solver")


class SnapshotPrefixInUse(MsfnetCaffeError, RuntimeError):
    """Another process holds the snapshot prefix's lock (the message names it)."""


def lock_path(prefix: str) -> str:
    """The lock file of snapshot prefix ``prefix``: ``<prefix>.lock``."""
    return f"{prefix}.lock"


def _describe_this_process() -> str:
    started = datetime.datetime.now().isoformat(sep=" ", timespec="seconds")
    command = " ".join(sys.argv) if sys.argv and sys.argv[0] else sys.executable
    return f"pid {os.getpid()} on {socket.gethostname()}, since {started}: {command}"


class SnapshotPrefixLock:
    """The lock of one snapshot prefix (see the module docstring), as a context manager or with
    :meth:`acquire` / :meth:`release`. Where the lock file cannot be created or locked (a folder that is not
    writable, a file system without locks), a warning says the prefix is not guarded and the run goes on: the
    snapshots' own checks then report what they must."""

    def __init__(self, prefix: str):
        self.prefix = prefix
        self.path = lock_path(prefix)
        self._descriptor: int | None = None

    @property
    def held(self) -> bool:
        return self._descriptor is not None

    def acquire(self) -> "SnapshotPrefixLock":
        try:
            descriptor = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
        except OSError as error:
            log.warning("cannot create the lock file %s (%s): this run does not guard snapshot prefix '%s' "
                        "against another run", self.path, error.strerror or error, self.prefix)
            return self
        try:
            fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as error:
            holder = self._holder(descriptor)
            os.close(descriptor)
            if error.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise SnapshotPrefixInUse(
                    f"{self.path}: another training run writes snapshot prefix '{self.prefix}' ({holder}); two "
                    f"runs with one prefix would mix their snapshots: wait for it to end, or give this run another "
                    f"snapshot_prefix") from None
            log.warning("cannot lock %s (%s): this run does not guard snapshot prefix '%s' against another run",
                        self.path, error.strerror or error, self.prefix)
            return self
        os.ftruncate(descriptor, 0)
        os.pwrite(descriptor, (_describe_this_process() + "\n").encode("utf-8", "replace"), 0)
        self._descriptor = descriptor
        return self

    @staticmethod
    def _holder(descriptor: int) -> str:
        try:
            text = os.pread(descriptor, 4096, 0).decode("utf-8", "replace").strip()
        except OSError:
            text = ""
        return text or "a process that has just started"

    def release(self) -> None:
        descriptor, self._descriptor = self._descriptor, None
        if descriptor is not None:
            os.close(descriptor)  # closing the only descriptor of the open file releases its flock

    def __enter__(self) -> "SnapshotPrefixLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def remove_stale_temporaries(prefix: str) -> list[Path]:
    """Removes the temporary snapshot files of ``prefix`` (``.<prefix>_iter_*.tmp``) that killed writers left
    behind, and logs them; call it only while holding the prefix's lock. Returns what it removed."""
    removed = []
    for path in temporary_files(f"{prefix}_iter_*"):
        try:
            size = path.stat().st_size
            path.unlink()
        except FileNotFoundError:
            continue
        except OSError as error:
            log.warning("cannot remove the stale temporary file %s: %s", path, error.strerror or error)
            continue
        log.info("Removed %s (%d bytes), left by a snapshot whose writing was cut off", path, size)
        removed.append(path)
    return removed
