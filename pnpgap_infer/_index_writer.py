"""The writer lock a place database holds, and the in-process mutex that orders its saves.

One :class:`WriterLockSlot` per :class:`~pnpgap_infer.index.PlaceDatabase`: a writer session
(``load(lock=True)``, ``acquire_writer_lock``) keeps one OS lock (:mod:`pnpgap_infer.locking`)
here, and a save either runs under that lock when it is the same database or takes the lock of
its target for the save alone. The mutex makes threads of one process save one at a time and
keeps the held lock from changing under a save.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path

from ._index_save import same_file
from .locking import DatabaseLock

__all__ = ["WriterLockSlot"]


class WriterLockSlot:
    """At most one held writer lock, and the mutex every save and lock change takes."""

    def __init__(self) -> None:
        self._mutex = threading.Lock()
        self._held: DatabaseLock | None = None

    @property
    def held(self) -> bool:
        """Whether a writer lock is held."""
        return self._held is not None

    def adopt(self, lock: DatabaseLock | None) -> None:
        """Keep ``lock``, taken before this database existed (a locked load)."""
        with self._mutex:
            self._held = lock

    def acquire(self, manifest_path: Path, timeout_s: float) -> None:
        """Hold the writer lock of ``manifest_path``, giving up one held for another database
        only once the new one is held.

        Raises:
            ConcurrentWriteError: another writer holds it after ``timeout_s`` seconds.
        """
        with self._mutex:
            held = self._held
            if held is not None and same_file(held.manifest_path, manifest_path):
                return
            lock = DatabaseLock(manifest_path)
            manifest_path.parent.mkdir(parents=True, exist_ok=True)
            lock.acquire(timeout_s)
            if held is not None:
                held.release()
            self._held = lock

    def release(self) -> None:
        """Give up the held lock (a no-op when none is held)."""
        with self._mutex:
            lock, self._held = self._held, None
        if lock is not None:
            lock.release()

    def run_holding(
        self, manifest_path: Path, timeout_s: float, action: Callable[[], None]
    ) -> None:
        """Run ``action`` under the writer lock of ``manifest_path``: the one held already, or
        one taken (waiting up to ``timeout_s``) for this call only.

        Raises:
            ConcurrentWriteError: another writer holds it after ``timeout_s`` seconds.
        """
        with self._mutex:
            held = self._held
            if held is not None and same_file(held.manifest_path, manifest_path):
                action()
                return
            lock = DatabaseLock(manifest_path)
            lock.acquire(timeout_s)
            try:
                action()
            finally:
                lock.release()
