"""In-memory helpers of the place database: its readers-writer lock and column checks.

The metadata columns themselves are in :mod:`pnpgap_infer._index_metadata`.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import numpy.typing as npt

__all__ = ["ReadWriteLock", "as_column"]


class ReadWriteLock:
    """Many readers or one writer; a waiting writer blocks new readers (no writer starvation).

    Not re-entrant: the database never takes it twice in one call chain.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition(threading.Lock())
        self._readers = 0
        self._writer = False
        self._waiting_writers = 0

    @contextmanager
    def read(self) -> Iterator[None]:
        with self._cond:
            while self._writer or self._waiting_writers:
                self._cond.wait()
            self._readers += 1
        try:
            yield
        finally:
            with self._cond:
                self._readers -= 1
                if not self._readers:
                    self._cond.notify_all()

    @contextmanager
    def write(self) -> Iterator[None]:
        with self._cond:
            self._waiting_writers += 1
            while self._writer or self._readers:
                self._cond.wait()
            self._waiting_writers -= 1
            self._writer = True
        try:
            yield
        finally:
            with self._cond:
                self._writer = False
                self._cond.notify_all()


def as_column(
    values: npt.ArrayLike | None,
    count: int,
    shape: tuple[int, ...],
    dtype: type[np.float64],
    name: str,
    fill: float,
) -> npt.NDArray[np.float64]:
    if values is None:
        return np.full(shape, fill, dtype=dtype)
    array = np.asarray(values, dtype=dtype)
    if array.size == math.prod(shape):
        array = array.reshape(shape)
    if array.shape != shape:
        raise ValueError(f"{name} must have shape {shape} for {count} places, got {array.shape}")
    return array
