"""Helpers shared by the scan readers: existence checks and the final array conversion."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt

from ..errors import EmptyScanError, ScanFormatError

__all__ = ["as_points", "require_file"]


def require_file(path: str | Path) -> Path:
    """Return ``path`` as a Path, or raise ScanFormatError naming it when it is not a file."""
    path = Path(path)
    if not path.exists():
        raise ScanFormatError(f"{path}: scan file not found")
    if not path.is_file():
        raise ScanFormatError(f"{path}: expected a scan file, found a directory or special file")
    return path


def as_points(columns: list[npt.NDArray[np.generic]], path: Path) -> npt.NDArray[np.float32]:
    """Stack x, y, z (+ extras) columns into a C-contiguous ``(N, C)`` float32 array.

    Raises:
        EmptyScanError: the file holds no points at all.
    """
    count = len(columns[0]) if columns else 0
    if count == 0:
        raise EmptyScanError(f"{path}: the file holds no points")
    return np.ascontiguousarray(np.stack(columns, axis=1), dtype=np.float32)
