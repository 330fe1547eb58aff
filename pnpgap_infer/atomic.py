"""Atomic file writes: the one implementation every writer of pnpgap uses.

A crash mid-write must never leave a half-written model, database, checkpoint or figure, so
every file is written to a temporary name in the same folder, flushed to disk, renamed over
the target with ``os.replace`` (atomic on POSIX and Windows), and then the folder itself is
synced so that the rename survives a power cut (on POSIX a rename lives in the directory entry,
which ``fsync`` of the file alone does not write).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = [
    "atomic_path",
    "fsync_directory",
    "publish_mode",
    "write_bytes_atomic",
    "write_text_atomic",
]


def publish_mode(path: str | Path) -> None:
    """Give a temporary file the permissions a plain ``open()`` would (0666 minus the umask).

    ``tempfile.mkstemp`` creates files readable by their owner only; a model, database or
    figure must stay readable by the robot's other users and services once renamed.
    """
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, 0o666 & ~umask)


def fsync_directory(path: str | Path) -> None:
    """Flush a folder's entries (renames, new files) to disk; a no-op where folders cannot be
    opened (Windows, some network file systems)."""
    if os.name == "nt":
        return
    try:
        handle = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(handle)
    except OSError:
        pass
    finally:
        os.close(handle)


@contextmanager
def atomic_path(path: str | Path, *, suffix: str = ".tmp") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path``, else it is removed.

    On success the temporary file is fsynced, given :func:`publish_mode` permissions, renamed
    over ``path`` and the folder is fsynced (:func:`fsync_directory`).

    For writers that want a file name (``torch.save``, ``faiss.write_index``, ``savefig``).
    ``suffix`` lets libraries that infer the format from the extension see the right one.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    handle, temp_name = tempfile.mkstemp(
        prefix=f".{target.name}.", suffix=suffix, dir=target.parent
    )
    os.close(handle)
    temp = Path(temp_name)
    try:
        yield temp
        with open(temp, "rb") as written:
            os.fsync(written.fileno())
        publish_mode(temp)
        os.replace(temp, target)
        fsync_directory(target.parent)
    finally:
        temp.unlink(missing_ok=True)


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    target = Path(path)
    with atomic_path(target) as temp:
        temp.write_bytes(data)
    return target


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically; returns the path."""
    return write_bytes_atomic(path, text.encode("utf-8"))
