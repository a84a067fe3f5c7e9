"""Files that appear whole or not at all: written under a temporary name in the destination folder, flushed
to disk, then renamed over the destination (``os.replace``, atomic on POSIX). A killed writer leaves the
previous file intact and at most a ``.NAME.*.tmp`` file behind (:func:`temporary_files` finds them).

:class:`FileGroup` does the same for files that belong together (a snapshot's three): every one is written and
flushed before any is renamed, so a failed write (a full disk) leaves none of the group.

The new file gets the mode the old one had, or the one a plain ``open`` would give (0o666 less the umask;
``mkstemp`` alone would make it private, 0o600).
"""
from __future__ import annotations

import contextlib
import hashlib
import os
import tempfile
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

__all__ = ["FileGroup", "FileRecord", "atomic_path", "file_record", "temporary_files", "write_atomically"]

TEMPORARY_SUFFIX = ".tmp"


def _file_mode(path: Path) -> int:
    try:
        return path.stat().st_mode & 0o7777
    except FileNotFoundError:
        pass
    umask = None
    try:  # read the umask without changing it, where Linux tells it
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("Umask:"):
                    umask = int(line.split()[1], 8)
                    break
    except OSError:
        pass
    if umask is None:
        umask = os.umask(0o022)
        os.umask(umask)
    return 0o666 & ~umask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = TEMPORARY_SUFFIX) -> Iterator[Path]:
    """Yields a temporary path next to ``path`` for the caller to write (e.g. a library that takes a file
    name); on success it is synced and renamed over ``path``, on an exception removed."""
    path = Path(path)
    descriptor, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(descriptor)
    temporary = Path(temporary)
    try:
        yield temporary
        with open(temporary, "rb+") as handle:
            os.fsync(handle.fileno())
        os.chmod(temporary, _file_mode(path))
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


def write_atomically(path: str | os.PathLike, data: bytes | Iterable[bytes], *, parents: bool = False) -> None:
    """Writes ``data`` (bytes, or an iterable of byte chunks written in order) to ``path`` atomically; with
    ``parents``, creates the missing folders above it first."""
    if parents:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as temporary:
        with open(temporary, "wb") as handle:
            if isinstance(data, (bytes, bytearray, memoryview)):
                handle.write(data)
            else:
                for chunk in data:
                    handle.write(chunk)


def temporary_files(path: str | os.PathLike) -> list[Path]:
    """The temporary files that writers of ``path`` (a name, whose folder is searched; it may hold ``*``
    wildcards) left behind when they were killed, sorted."""
    path = Path(path)
    return sorted(path.parent.glob(f".{path.name}.*{TEMPORARY_SUFFIX}"))


@dataclass(frozen=True)
class FileRecord:
    """What :meth:`FileGroup.add` wrote: the destination, its size in bytes and its SHA-256 (hex)."""

    path: str
    size: int
    sha256: str


def _as_chunks(data: bytes | bytearray | memoryview | Iterable[bytes]) -> Iterable[bytes]:
    return [data] if isinstance(data, (bytes, bytearray, memoryview)) else data


class FileGroup:
    """Files written together, as one: :meth:`add` writes each to a temporary file beside its destination and
    flushes it to disk; :meth:`commit` then renames them into place in the order they were added. Used as a
    context manager it commits when the block succeeds and otherwise removes every temporary file, so an error
    (a full disk, a file-size limit) leaves no file of the group and every earlier file as it was. A kill
    between two renames leaves the first ones renamed: add last the file whose presence says the group is
    whole."""

    def __init__(self) -> None:
        self._pending: list[tuple[Path, Path]] = []  # (temporary, destination), in the order of renaming
        self._last: list[tuple[Path, Path]] = []

    def add(self, path: str | os.PathLike, data: bytes | Iterable[bytes], *, rename_last: bool = False) -> FileRecord:
        """Writes ``data`` (bytes or byte chunks) to a temporary file for ``path``; its size and digest. With
        ``rename_last`` it is renamed after every file added without. An OSError of the writing names ``path``."""
        path = Path(path)
        try:
            descriptor, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=TEMPORARY_SUFFIX,
                                                     dir=path.parent)
        except OSError as error:
            raise OSError(error.errno, error.strerror, str(path)) from None
        (self._last if rename_last else self._pending).append((Path(temporary), path))
        digest, size = hashlib.sha256(), 0
        try:
            with open(descriptor, "wb") as handle:
                for chunk in _as_chunks(data):
                    handle.write(chunk)
                    digest.update(chunk)
                    size += len(chunk)
                handle.flush()
                os.fsync(handle.fileno())
        except OSError as error:
            raise OSError(error.errno, error.strerror, str(path)) from None
        return FileRecord(str(path), size, digest.hexdigest())

    def commit(self) -> None:
        """Renames every file written into place, in the order of :meth:`add` (those added ``rename_last``
        after the others)."""
        pending, self._pending, self._last = self._pending + self._last, [], []
        try:
            while pending:
                temporary, path = pending[0]
                os.chmod(temporary, _file_mode(path))
                os.replace(temporary, path)
                pending.pop(0)
        except OSError as error:
            self._pending = pending
            raise OSError(error.errno, error.strerror, str(pending[0][1])) from None

    def discard(self) -> None:
        """Removes the temporary files not yet renamed."""
        pending, self._pending, self._last = self._pending + self._last, [], []
        for temporary, _ in pending:
            temporary.unlink(missing_ok=True)

    def __enter__(self) -> "FileGroup":
        return self

    def __exit__(self, kind, error, trace) -> None:
        try:
            if kind is None:
                self.commit()
        finally:
            self.discard()


def file_record(path: str | os.PathLike) -> FileRecord:
    """The :class:`FileRecord` of a file as it is now (read in 1 MiB pieces)."""
    digest, size = hashlib.sha256(), 0
    with open(path, "rb") as handle:
        while chunk := handle.read(1 << 20):
            digest.update(chunk)
            size += len(chunk)
    return FileRecord(os.fspath(path), size, digest.hexdigest())
