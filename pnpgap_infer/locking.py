"""The writer lock of a place database: one writer at a time, across processes.

The lock is an OS lock on ``map/.index.lock`` (``flock`` on POSIX, ``msvcrt.locking`` on
Windows), held through an open file descriptor: the kernel drops it when the holder closes it,
exits or is killed, so a crashed writer never leaves a stale lock behind. ``flock`` locks belong
to one open file description, so two :class:`DatabaseLock` objects exclude each other also
inside one process (POSIX ``fcntl`` record locks would not). The file itself stays in the
folder (deleting a lock file races with a process waiting on it); it holds the last holder's
process id and host name, for the error message of the next writer.
"""

from __future__ import annotations

import errno
import os
import socket
import sys
import time
import weakref
from contextlib import suppress
from pathlib import Path

from .errors import ConcurrentWriteError

__all__ = ["DEFAULT_SAVE_LOCK_TIMEOUT_S", "DatabaseLock", "lock_path_for"]

DEFAULT_SAVE_LOCK_TIMEOUT_S = 10.0  # a save of 50k places takes ~0.5 s: wait for a few
_POLL_S = 0.02
_BUSY_ERRNOS = {errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK, errno.EDEADLK}


def lock_path_for(manifest_path: Path) -> Path:
    """``map/index.json`` -> ``map/.index.lock``."""
    return manifest_path.with_name(f".{manifest_path.stem}.lock")


def _try_lock(fd: int) -> bool:
    """Take the exclusive lock without waiting; False when another holder has it."""
    try:
        if sys.platform == "win32":
            import msvcrt

            os.lseek(fd, 0, os.SEEK_SET)
            msvcrt.locking(fd, msvcrt.LK_NBLCK, 1)
        else:
            import fcntl

            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as err:
        if err.errno in _BUSY_ERRNOS:
            return False
        raise
    return True


def _unlock(fd: int) -> None:
    if sys.platform == "win32":
        import msvcrt

        os.lseek(fd, 0, os.SEEK_SET)
        msvcrt.locking(fd, msvcrt.LK_UNLCK, 1)
    else:
        import fcntl

        fcntl.flock(fd, fcntl.LOCK_UN)


class DatabaseLock:
    """The exclusive writer lock of the database whose manifest is ``manifest_path``.

    Not re-entrant, and not shared between threads: the database serialises its own saves.
    """

    def __init__(self, manifest_path: Path) -> None:
        self.manifest_path = manifest_path
        self.path = lock_path_for(manifest_path)
        self._fd: int | None = None
        self._finalizer: weakref.finalize[[int], DatabaseLock] | None = None

    @property
    def held(self) -> bool:
        """Whether this object holds the lock now."""
        return self._fd is not None

    def acquire(self, timeout_s: float = 0.0) -> None:
        """Take the lock, waiting up to ``timeout_s`` seconds for another writer to finish.

        Raises:
            ConcurrentWriteError: another writer still holds it after ``timeout_s``; the
                message names the database and that writer's process.
            OSError: the folder is not writable or its file system has no locks.
        """
        if self._fd is not None:
            return
        if not timeout_s >= 0:
            raise ValueError(f"lock timeout must be >= 0 seconds, got {timeout_s}")
        flags = os.O_RDWR | os.O_CREAT | getattr(os, "O_BINARY", 0) | getattr(os, "O_NONBLOCK", 0)
        fd = os.open(self.path, flags, 0o666)
        deadline = time.monotonic() + timeout_s
        try:
            while not self._try(fd):
                left = deadline - time.monotonic()
                if left <= 0:
                    raise ConcurrentWriteError(
                        f"{self.manifest_path}: {self._holder(fd)} is writing this database "
                        f"(lock {self.path}, waited {timeout_s:g} s); let it finish or stop "
                        "it, then try again (readers need no lock)"
                    )
                time.sleep(min(_POLL_S, left))
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd
        self._finalizer = weakref.finalize(self, os.close, fd)
        self._record_holder(fd)

    def release(self) -> None:
        """Drop the lock (a no-op when not held)."""
        fd, self._fd = self._fd, None
        if fd is None:
            return
        if self._finalizer is not None:
            self._finalizer.detach()
            self._finalizer = None
        with suppress(OSError):  # closing the descriptor drops the lock anyway
            _unlock(fd)
        os.close(fd)

    def _try(self, fd: int) -> bool:
        try:
            return _try_lock(fd)
        except OSError as err:
            raise OSError(
                err.errno,
                f"{self.path}: cannot take the database's writer lock ({err.strerror}); the "
                "file system may not support locks (some network file systems)",
            ) from err

    @staticmethod
    def _record_holder(fd: int) -> None:
        if sys.platform == "win32":
            return  # the locked byte cannot be read by the next writer there anyway
        with suppress(OSError):  # the holder's name is a diagnostic only
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()} {socket.gethostname()}\n".encode(), 0)

    @staticmethod
    def _holder(fd: int) -> str:
        try:
            words = os.pread(fd, 256, 0).decode("utf-8", "replace").split()
        except (OSError, AttributeError):
            words = []
        if len(words) >= 2 and words[0].isdigit():
            if int(words[0]) == os.getpid() and words[1] == socket.gethostname():
                return "another PlaceDatabase of this process"
            return f"process {words[0]} on {words[1]}"
        return "another process"
