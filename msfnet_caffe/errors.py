"""The project's user-facing errors: one family, so that a caller (the command line above all) can tell "this
input cannot be used" from a bug.

Every error the project raises about what it was given (a file, a prototxt, an option, a dataset, a device) is
a :class:`MsfnetCaffeError`; ``msfnet-caffe`` prints exactly these (and an OS error about a named file) as one
``msfnet-caffe: error: ...`` line, and lets anything else show its traceback. Most members are also
``ValueError`` s (they were before the family existed, and callers catch ValueError); :class:`MissingFileError`
is also a ``FileNotFoundError``; :class:`~msfnet_caffe.runtime.workers.WorkerError` a ``RuntimeError``.

- :class:`LocatedError`: an error at a place in a text file, ``location`` (a
  :class:`~msfnet_caffe.proto.Location`, whose ``str`` is ``file:line:column``; None when not from text) and
  ``reason``, the message without the place: ``str(error)`` is ``"file:line:column: reason"``. The prototxt
  syntax and schema errors, layer, filler and net errors are LocatedErrors.
- :class:`FileError`: a file whose content cannot be used, ``path: reason`` (the data files'
  :class:`~msfnet_caffe.data.formats.DataError`, a training log without Caffe lines).
- :class:`UsageError`: what was asked cannot be done (options that exclude each other, a value out of range).
- :class:`MissingFileError`: ``path: no such <what> file`` for a file the caller named, wherever it is read.
- :class:`OutOfMemoryError`: an allocation failed during the work (whichever allocator made it); the message
  says where and how much (:func:`allocation_failure` recognises one).

This module imports only the standard library (:mod:`msfnet_caffe.runtime.workers` builds on it).
"""
from __future__ import annotations

import os
import re
from typing import Any

__all__ = ["FileError", "LocatedError", "MissingFileError", "MsfnetCaffeError", "OutOfMemoryError", "UsageError",
           "allocation_failure", "require_file"]


class MsfnetCaffeError(Exception):
    """Base of the project's user-facing errors: ``str(error)`` is the whole message, shown without a traceback."""


class LocatedError(MsfnetCaffeError):
    """An error at ``location`` (``file:line:column`` as its ``str``; None: not from text) with ``reason``, the
    message without the place; ``subject`` (e.g. ``layer 'conv1' (Convolution)``) goes between the two.
    ``str(error)`` is ``"location: subject: reason"`` (the parts that are given)."""

    def __init__(self, location: Any, reason: str, *, subject: str | None = None):
        self.location = location
        self.reason = reason
        self.subject = subject
        text = f"{subject}: {reason}" if subject else reason
        super().__init__(f"{location}: {text}" if location is not None else text)


class FileError(MsfnetCaffeError, ValueError):
    """A file whose content cannot be used: ``path: reason`` (attributes ``path`` and ``reason``)."""

    def __init__(self, path: str | os.PathLike, reason: str):
        super().__init__(f"{os.fspath(path)}: {reason}")
        self.path = os.fspath(path)
        self.reason = reason

    def __reduce__(self):  # picklable, so that it can travel from a worker process
        return type(self), (self.path, self.reason)


class UsageError(MsfnetCaffeError, ValueError):
    """A request that cannot be carried out as given: options that go together or exclude each other, a value
    out of range, a method or device that does not exist."""


class MissingFileError(MsfnetCaffeError, FileNotFoundError):
    """A file the caller named that does not exist (or is not a file): ``path: no such <what> file``.
    ``filename`` is the path, ``what`` the role (``net``, ``weights``, ...)."""

    def __init__(self, path: str | os.PathLike, what: str, reason: str | None = None):
        path = os.fspath(path)
        self.what = what
        self.reason = reason or f"no such {what} file"
        super().__init__(f"{path}: {self.reason}")
        self.filename = path

    def __str__(self) -> str:  # OSError's own str would be "[Errno None] None: 'path'" once filename is set
        return f"{self.filename}: {self.reason}"

    def __reduce__(self):
        return type(self), (self.filename, self.what, self.reason)


class OutOfMemoryError(MsfnetCaffeError, MemoryError):
    """The work needed memory the machine (or the process's limit) could not give: one line that says where
    (the layer and its input, or the pass) and how many bytes the failed allocation asked for."""


# How an allocation failure reads: torch's default CPU allocator ("DefaultCPUAllocator: not enough memory: you
# tried to allocate N bytes"), the project's caching allocator ("cannot map N bytes"), CUDA's ("CUDA out of
# memory. Tried to allocate 1.20 GiB"), numpy's MemoryError.
_ALLOCATION_FAILURE = re.compile(r"not enough memory|cannot map \d+ bytes|can't allocate memory|out of memory",
                                 re.IGNORECASE)
_REQUESTED_BYTES = re.compile(r"(\d+) bytes")


def allocation_failure(error: BaseException) -> int | None:
    """For an exception that is a failed memory allocation: the bytes it asked for (0 when the message does not
    say); else None."""
    if isinstance(error, OutOfMemoryError) or not isinstance(error, (MemoryError, RuntimeError,
                                                                      MsfnetCaffeError)):
        return None
    text = str(error)
    if not isinstance(error, MemoryError) and not _ALLOCATION_FAILURE.search(text):
        return None
    found = _REQUESTED_BYTES.search(text)
    return int(found.group(1)) if found else 0


def require_file(path: str | os.PathLike, what: str) -> str:
    """``path`` as a str when it names an existing file; else a :class:`MissingFileError` (``no such <what>
    file``, or ``not a file`` for a folder)."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise MissingFileError(path, what)
    if not os.path.isfile(path):
        raise MissingFileError(path, what, "not a file")
    return path
