"""In-memory parts of the place database: its readers-writer lock and metadata columns."""

from __future__ import annotations

import math
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["NO_SEGMENT", "MetadataColumns", "ReadWriteLock", "as_column", "grow"]

NO_SEGMENT = int(np.iinfo(np.int32).min)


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


class MetadataColumns:
    """Growable per-place metadata arrays (amortised O(1) appends, O(1) views for queries)."""

    def __init__(self, capacity: int = 1024) -> None:
        self.count = 0
        self.poses = np.full((capacity, 3), np.nan, dtype=np.float64)
        self.timestamps = np.full(capacity, np.nan, dtype=np.float64)
        self.segments = np.full(capacity, NO_SEGMENT, dtype=np.int32)

    def append(
        self,
        poses: npt.NDArray[np.float64],
        timestamps: npt.NDArray[np.float64],
        segments: npt.NDArray[np.int32],
    ) -> None:
        need = self.count + len(timestamps)
        if need > len(self.timestamps):
            capacity = max(need, 2 * len(self.timestamps))
            self.poses = grow(self.poses, capacity, np.nan)
            self.timestamps = grow(self.timestamps, capacity, np.nan)
            self.segments = grow(self.segments, capacity, NO_SEGMENT)
        stop = need
        self.poses[self.count : stop] = poses
        self.timestamps[self.count : stop] = timestamps
        self.segments[self.count : stop] = segments
        self.count = stop

    def allowed_rows(
        self,
        exclude_recent: int,
        exclude_recent_s: float | None,
        timestamp: float | None,
        pose: npt.ArrayLike | None,
        max_distance_m: float | None,
    ) -> int | npt.NDArray[np.bool_] | None:
        """Rows a query may return: an int ``stop`` (rows 0..stop-1), a mask, or None (none)."""
        stop = self.count - exclude_recent
        if stop <= 0:
            return None
        mask: npt.NDArray[np.bool_] | None = None
        if exclude_recent_s is not None:
            times = self.timestamps[: self.count]
            missing = int(np.isnan(times).sum())
            if missing:
                raise ValueError(
                    f"exclude_recent_s needs timestamps, but {missing} of {len(times)} places "
                    "have none"
                )
            reference = float(times.max()) if timestamp is None else float(timestamp)
            mask = times[:stop] <= reference - exclude_recent_s
        if max_distance_m is not None:
            centre = np.asarray(pose, dtype=np.float64).reshape(-1)
            if centre.shape != (3,) or not np.isfinite(centre).all():
                raise ValueError(f"pose must be three finite numbers (x, y, z), got {pose!r}")
            offsets = self.poses[:stop] - centre
            with np.errstate(invalid="ignore"):
                near = np.linalg.norm(offsets, axis=1) <= max_distance_m
            mask = near if mask is None else mask & near
        return stop if mask is None else mask


def grow(array: npt.NDArray[Any], capacity: int, fill: float) -> npt.NDArray[Any]:
    grown = np.full((capacity, *array.shape[1:]), fill, dtype=array.dtype)
    grown[: len(array)] = array
    return grown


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
