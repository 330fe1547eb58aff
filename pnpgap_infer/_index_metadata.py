"""Per-place metadata of the place database: poses (position + orientation), times, segments.

In memory they are growable columns (:class:`MetadataColumns`); on disk one uncompressed NPZ
per generation (:func:`encode_metadata` / :func:`parse_metadata`)::

    positions      (N, 3) float64 metres, NaN rows: no position    (array name "poses")
    orientations   (N, 4) float64 quaternions qx qy qz qw, NaN rows: no orientation
    timestamps     (N,)   float64 seconds, NaN: none
    segments       (N,)   int32, INT32_MIN: none

Databases of format 1 and 2 have no ``orientations`` array: every place reads as "no
orientation". The array of positions keeps its file name ``poses`` so those files still load.
"""

from __future__ import annotations

import io
import math
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from ._index_npz import check_npz
from .errors import IndexMismatchError, PoseError
from .se3 import (
    NO_ORIENTATION,
    matrix_to_position_quaternion,
    unit_quaternions,
)

__all__ = [
    "NO_SEGMENT",
    "ORIENTATIONS_SINCE",
    "MetadataColumns",
    "encode_metadata",
    "grow",
    "parse_metadata",
    "pose_columns",
]

NO_SEGMENT = int(np.iinfo(np.int32).min)
#: The database format whose metadata holds ``orientations``.
ORIENTATIONS_SINCE = 3


class MetadataColumns:
    """Growable per-place metadata arrays (amortised O(1) appends, O(1) views for queries)."""

    def __init__(self, capacity: int = 1024) -> None:
        self.count = 0
        self.positions = np.full((capacity, 3), np.nan, dtype=np.float64)
        self.orientations = np.full((capacity, 4), np.nan, dtype=np.float64)
        self.timestamps = np.full(capacity, np.nan, dtype=np.float64)
        self.segments = np.full(capacity, NO_SEGMENT, dtype=np.int32)

    def append(
        self,
        positions: npt.NDArray[np.float64],
        orientations: npt.NDArray[np.float64],
        timestamps: npt.NDArray[np.float64],
        segments: npt.NDArray[np.int32],
    ) -> None:
        need = self.count + len(timestamps)
        if need > len(self.timestamps):
            capacity = max(need, 2 * len(self.timestamps))
            self.positions = grow(self.positions, capacity, np.nan)
            self.orientations = grow(self.orientations, capacity, np.nan)
            self.timestamps = grow(self.timestamps, capacity, np.nan)
            self.segments = grow(self.segments, capacity, NO_SEGMENT)
        stop = need
        self.positions[self.count : stop] = positions
        self.orientations[self.count : stop] = orientations
        self.timestamps[self.count : stop] = timestamps
        self.segments[self.count : stop] = segments
        self.count = stop

    def pose_matrix(self, row: int) -> npt.NDArray[np.float64] | None:
        """(4, 4) map pose of ``row`` when both its position and orientation are known.

        Stored quaternions are unit length already (checked on add and load), so this is the
        plain formula on Python floats: ~10x faster than the checked array conversion, and
        every returned match pays it.
        """
        tx, ty, tz = self.positions[row].tolist()
        x, y, z, w = self.orientations[row].tolist()
        if not all(math.isfinite(v) for v in (tx, ty, tz, x, y, z, w)):
            return None
        return np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w), tx],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w), ty],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y), tz],
                [0.0, 0.0, 0.0, 1.0],
            ]
        )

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
            offsets = self.positions[:stop] - centre
            with np.errstate(invalid="ignore"):
                near = np.linalg.norm(offsets, axis=1) <= max_distance_m
            mask = near if mask is None else mask & near
        return stop if mask is None else mask


def grow(array: npt.NDArray[Any], capacity: int, fill: float) -> npt.NDArray[Any]:
    grown = np.full((capacity, *array.shape[1:]), fill, dtype=array.dtype)
    grown[: len(array)] = array
    return grown


def pose_columns(
    poses: npt.ArrayLike | None, count: int
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Positions (M, 3) and quaternions (M, 4) of ``count`` places from the poses given.

    Accepted layouts: ``(M, 3)`` positions (no orientation), ``(M, 7)`` ``x y z qx qy qz qw``
    (NaN quaternion: no orientation), ``(M, 4, 4)`` / ``(M, 3, 4)`` pose matrices; for one
    place also ``(3,)``, ``(7,)``, ``(4, 4)`` and ``(3, 4)``. A row with a NaN position has
    no pose at all.

    Raises:
        PoseError: another shape, a matrix that is not a rigid transform or a zero
            quaternion (the row is named).
    """
    positions = np.full((count, 3), np.nan)
    orientations = np.full((count, 4), np.nan)
    if poses is None:
        return positions, orientations
    array = np.asarray(poses, dtype=np.float64)
    if count == 1 and array.shape in ((3,), (7,), (4, 4), (3, 4)):
        array = array[np.newaxis]
    if array.shape in ((count, 4, 4), (count, 3, 4)):
        known = np.asarray(np.isfinite(array).all(axis=(1, 2)))
        # Unknown rows become identity for the conversion, so an error names the caller's row.
        filled = np.where(known[:, None, None], array, np.eye(4)[: array.shape[1]])
        positions, orientations = matrix_to_position_quaternion(filled, what="poses")
        positions[~known] = np.nan
        orientations[~known] = np.nan
        return positions, orientations
    if array.shape == (count, 3) or (array.ndim == 1 and array.size == 3 * count):
        return array.reshape(count, 3).copy(), orientations
    if array.shape == (count, 7):
        positions = array[:, :3].copy()
        quats = array[:, 3:]
        known = np.asarray(np.isfinite(quats).all(axis=1))
        if known.any():
            # Unknown rows become identity for the check, so an error names the caller's row.
            filled = np.where(known[:, None], quats, [0.0, 0.0, 0.0, 1.0])
            orientations[known] = unit_quaternions(filled, what="poses")[known]
        orientations[~np.isfinite(positions).all(axis=1)] = NO_ORIENTATION
        return positions, orientations
    raise PoseError(
        f"poses: expected ({count}, 3) positions, ({count}, 7) x y z qx qy qz qw or "
        f"({count}, 4, 4) / ({count}, 3, 4) pose matrices for {count} places, "
        f"found shape {array.shape}"
    )


def encode_metadata(columns: MetadataColumns) -> bytes:
    """The per-place metadata as an uncompressed NPZ (plain arrays, readable without pickle)."""
    count = columns.count
    buffer = io.BytesIO()
    np.savez(
        buffer,
        poses=columns.positions[:count],
        orientations=columns.orientations[:count],
        timestamps=columns.timestamps[:count],
        segments=columns.segments[:count],
    )
    return buffer.getvalue()


def parse_metadata(path: Path, data: bytes, count: int, format_version: int) -> MetadataColumns:
    """Inverse of :func:`encode_metadata`; formats before 3 have no orientations.

    Raises:
        IndexMismatchError: other arrays, shapes or dtypes than the format's, an unreadable
            archive, segments outside int32 or a stored quaternion that is not unit length.
    """
    expected: dict[str, tuple[str, tuple[int | None, ...]]] = {
        "poses": ("f", (count, 3)),
        "timestamps": ("f", (count,)),
        "segments": ("iu", (count,)),
    }
    if format_version >= ORIENTATIONS_SINCE:
        expected["orientations"] = ("f", (count, 4))
    check_npz(path, data, expected)
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as archive:
            arrays = {name: archive[name] for name in expected}
    except (ValueError, OSError, KeyError, EOFError, zipfile.BadZipFile) as err:
        raise IndexMismatchError(f"{path}: not a readable metadata archive ({err})") from err
    segments = arrays["segments"]
    if segments.size and (
        int(segments.min()) < np.iinfo(np.int32).min or int(segments.max()) > np.iinfo(np.int32).max
    ):
        raise IndexMismatchError(f"{path}: segments do not fit 32-bit integers")
    orientations = arrays.get("orientations")
    if orientations is None:
        orientations = np.full((count, 4), np.nan)
    orientations = orientations.astype(np.float64)
    known = np.isfinite(orientations).all(axis=1)
    partial = np.flatnonzero(~known & ~np.isnan(orientations).all(axis=1))
    if len(partial):
        raise IndexMismatchError(
            f"{path}: orientation of place {int(partial[0])} is "
            f"{orientations[partial[0]].tolist()}; expected four finite numbers or four NaN"
        )
    norms = np.full(count, 1.0)
    norms[known] = np.linalg.norm(orientations[known], axis=1)
    off = np.flatnonzero(np.abs(norms - 1.0) > 1e-6)
    if len(off):
        raise IndexMismatchError(
            f"{path}: orientation of place {int(off[0])} has norm {norms[off[0]]:.6g}; "
            "expected unit quaternions qx qy qz qw (or NaN: none)"
        )
    columns = MetadataColumns(max(count, 1024))
    columns.append(
        arrays["poses"].astype(np.float64),
        orientations,
        arrays["timestamps"].astype(np.float64),
        segments.astype(np.int32),
    )
    return columns
