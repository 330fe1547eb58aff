"""``.npy`` scans: one numeric ``(N, 3+)`` array, loaded without pickle."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt

from ..errors import EmptyScanError, ScanFormatError
from ._common import require_file

__all__ = ["read_npy"]


def read_npy(path: str | Path) -> npt.NDArray[np.float32]:
    """Read an ``.npy`` scan.

    Args:
        path: a file written by ``np.save`` holding a real ``(N, 3+)`` array (x, y, z first).

    Returns:
        (N, C) float32, C >= 3.

    Raises:
        ScanFormatError: missing/corrupt file, object arrays (pickle is refused), wrong shape
            or dtype.
        EmptyScanError: N == 0.
    """
    path = require_file(path)
    try:
        array = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as err:
        raise ScanFormatError(
            f"{path}: not a readable .npy array of points ({err}); pickled objects are refused"
        ) from err
    if not isinstance(array, np.ndarray):
        raise ScanFormatError(f"{path}: expected one array (.npy), found {type(array).__name__}")
    if array.dtype.kind not in "fiu":
        raise ScanFormatError(f"{path}: expected a real numeric array, found dtype {array.dtype}")
    if array.ndim != 2 or array.shape[1] < 3:
        raise ScanFormatError(
            f"{path}: expected shape (N, 3+) with x, y, z first, found {array.shape}"
        )
    if array.shape[0] == 0:
        raise EmptyScanError(f"{path}: the array holds no points (shape {array.shape})")
    return np.ascontiguousarray(array, dtype=np.float32)
