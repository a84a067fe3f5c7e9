"""Commands run as real subprocesses by the tests: their stderr read line by line, their process trees."""
from __future__ import annotations

import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path


def default_signals() -> None:
    """Popen's preexec_fn: the child starts with SIGINT / SIGTERM / SIGHUP at their defaults even when these tests
    run in a process that ignores them (pytest started in the background, or under nohup), since a signal ignored
    at start stays ignored in training."""
    for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(signum, signal.SIG_DFL)


def limited(file_size: int | None = None):
    """A preexec_fn: :func:`default_signals`, and with ``file_size`` the limit on the size of any file the
    child writes (RLIMIT_FSIZE, as ``prlimit --fsize``: a write past it fails with EFBIG, since Python ignores
    SIGXFSZ)."""
    def start() -> None:
        default_signals()
        if file_size is not None:
            import resource

            resource.setrlimit(resource.RLIMIT_FSIZE, (file_size, file_size))
    return start


class Command:
    """``python -m <args>`` started in ``cwd`` with stderr read by a thread; :meth:`wait_for` waits for a line."""

    def __init__(self, args: list[str], cwd: Path, env: dict | None = None, new_session: bool = False,
                 file_size_limit: int | None = None):
        # new_session: the command leads a process group of its own, which a test may signal as a whole.
        self.process = subprocess.Popen([sys.executable, "-m", *args], cwd=cwd, stderr=subprocess.PIPE,
                                        stdout=subprocess.DEVNULL, text=True,
                                        preexec_fn=limited(file_size_limit), start_new_session=new_session,
                                        env={**os.environ, "OMP_NUM_THREADS": "1", **(env or {})})
        self.lines: queue.Queue = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=lambda: [self.lines.put(line) for line in self.process.stderr], daemon=True).start()

    def wait_for(self, pattern: str, timeout: float = 120) -> re.Match:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=1)
            except queue.Empty:
                if self.process.poll() is not None and self.lines.empty():
                    break
                continue
            self.seen.append(line)
            match = re.search(pattern, line)
            if match:
                return match
        self.process.kill()
        raise AssertionError(f"no line matching {pattern!r}; last lines: {''.join(self.seen[-8:])}")

    def rest(self, timeout: float = 60) -> str:
        """Waits for the process to end; everything it wrote to stderr."""
        self.process.wait(timeout=timeout)
        time.sleep(0.2)  # the reader thread's last lines
        while not self.lines.empty():
            self.seen.append(self.lines.get())
        return "".join(self.seen)

    def __enter__(self) -> "Command":
        return self

    def __exit__(self, *exc) -> None:
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait()


def _parent_and_state(pid: int) -> tuple[int, str] | None:
    try:
        with open(f"/proc/{pid}/stat", "rb") as stat:
            fields = stat.read().rsplit(b")", 1)[1].split()
    except OSError:
        return None
    return int(fields[1]), fields[0].decode()


def descendants(pid: int) -> set[int]:
    """The living (not zombie) processes below ``pid``, from /proc."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            info = _parent_and_state(int(entry))
            if info is not None and info[1] != "Z":
                children.setdefault(info[0], []).append(int(entry))
    found, todo = set(), [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.add(child)
            todo.append(child)
    return found


def still_running(pids: set[int]) -> set[int]:
    """Those of ``pids`` that exist and are not zombies."""
    return {pid for pid in pids if (info := _parent_and_state(pid)) is not None and info[1] != "Z"}


def wait_until_gone(pids: set[int], timeout: float) -> set[int]:
    """Waits up to ``timeout`` seconds for ``pids`` to end; those still running then."""
    deadline = time.monotonic() + timeout
    while (left := still_running(pids)) and time.monotonic() < deadline:
        time.sleep(0.1)
    return left
