"""Atomic file writes: the one implementation every writer of pnpgap uses.

A crash mid-write must never leave a half-written model, database, checkpoint or figure, so
every file is written to a temporary name in the same folder, flushed to disk, and renamed
over the target with ``os.replace`` (atomic on POSIX and Windows).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["atomic_path", "publish_mode", "write_bytes_atomic", "write_text_atomic"]


def publish_mode(path: str | Path) -> None:
    """Give a temporary file the permissions a plain ``open()`` would (0666 minus the umask).

    ``tempfile.mkstemp`` creates files readable by their owner only; a model, database or
    figure must stay readable by the robot's other users and services once renamed.
    """
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, 0o666 & ~umask)


@contextmanager
def atomic_path(path: str | Path, *, suffix: str = ".tmp") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path``, else it is removed.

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
