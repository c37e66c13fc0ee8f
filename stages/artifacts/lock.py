"""Lock files: at most one process writes a given output at a time.

A batch output (matches.h5, poses.h5, refined.h5) is extended in checkpoints by copying it, appending and
replacing it; two writers of the same file would each drop the other's queries. So a writer first takes
``.<name>.lock`` beside the output with ``flock`` (exclusive, non-blocking) and writes its pid, host and
command into it; a second writer is refused with one line saying who holds it.

The kernel releases an ``flock`` when its process dies, however it dies (SIGKILL included), so a lock file
left behind by a killed writer is recognised as stale by the next writer, which takes it over with a
warning instead of refusing forever. A lock is released by removing the file while still holding it; a
writer that opened the old file just before checks, after locking, that the path still names the file it
locked, and starts again otherwise.
"""
from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import sys
import time
import warnings
from pathlib import Path

from ..errors import InputError


class StaleLockWarning(UserWarning):
    """A lock file of a writer that died without releasing it was taken over."""


def lock_path_for(path: str | Path) -> Path:
    path = Path(path)
    return path.with_name(f".{path.name}.lock")


def _owner_record() -> bytes:
    return json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "since": time.strftime("%Y-%m-%d %H:%M:%S"),
                       "command": " ".join(os.path.basename(a) if i == 0 else a for i, a in enumerate(sys.argv))[:300]}
                      ).encode()


def _read_owner(fd: int) -> dict | None:
    """The record a holder wrote into the lock file (None when empty or unreadable)."""
    with contextlib.suppress(OSError, ValueError):
        os.lseek(fd, 0, os.SEEK_SET)
        data = os.read(fd, 4096)
        rec = json.loads(data) if data.strip() else None
        return rec if isinstance(rec, dict) else None
    return None


def _describe(owner: dict | None) -> str:
    if not owner:
        return "another process"
    return f"process {owner.get('pid')} on {owner.get('host')} since {owner.get('since')} ({owner.get('command', '')})"


class OutputLock:
    """Exclusive writer's lock of ``path`` (a context manager; :meth:`acquire` / :meth:`release` also work)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.lock_path = lock_path_for(self.path)
        self.stale_owner: dict | None = None  # the record of a dead writer whose lock was taken over
        self._fd: int | None = None

    def acquire(self) -> "OutputLock":
        if self._fd is not None:
            return self
        self.lock_path.parent.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                owner = _read_owner(fd)
                os.close(fd)
                raise InputError(f"is being written by {_describe(owner)}; lock file {self.lock_path.name}: wait for "
                                 "it to finish, or write to another output", self.path) from None
            try:
                same = os.fstat(fd).st_ino == os.stat(self.lock_path).st_ino
            except FileNotFoundError:
                same = False
            if not same:  # released (removed) between our open and our flock: lock the new file
                os.close(fd)
                continue
            break
        previous = _read_owner(fd)
        if previous is not None:  # a holder never leaves its record behind unless it died holding the lock
            self.stale_owner = previous
            warnings.warn(f"{self.path}: took over the stale lock of {_describe(previous)}, which ended without "
                          "releasing it (killed?); finished queries are kept", StaleLockWarning, stacklevel=2)
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        os.write(fd, _owner_record())
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is None:
            return
        with contextlib.suppress(OSError):
            os.unlink(self.lock_path)  # while still holding it: see the module docstring
        os.close(self._fd)
        self._fd = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def __enter__(self) -> "OutputLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
