"""KITTI / HORTO-3DLM ``.bin`` scans: raw little-endian float32 records (x, y, z, intensity)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt

from ..errors import EmptyScanError, ScanFormatError
from ._common import MAX_SCAN_POINTS, read_file_bytes

__all__ = ["read_kitti_bin"]

_RECORD_BYTES = 16  # 4 x float32


def read_kitti_bin(path: str | Path) -> npt.NDArray[np.float32]:
    """Read a KITTI/HORTO ``.bin`` scan.

    Args:
        path: the ``.bin`` file.

    Returns:
        (N, 4) float32 x, y, z, intensity (sensor frame, metres).

    Raises:
        ScanFormatError: missing/unreadable file, a size that is not a multiple of 16 bytes,
            or more than ``MAX_SCAN_POINTS`` records.
        EmptyScanError: a 0-byte file.
    """
    data = read_file_bytes(path)
    path = Path(path)
    size = len(data)
    if size == 0:
        raise EmptyScanError(f"{path}: 0 bytes; KITTI .bin holds float32 x, y, z, i records")
    if size % _RECORD_BYTES:
        raise ScanFormatError(
            f"{path}: {size} bytes is not a multiple of 16; KITTI .bin holds float32 x, y, z, i"
        )
    if size // _RECORD_BYTES > MAX_SCAN_POINTS:
        raise ScanFormatError(
            f"{path}: {size // _RECORD_BYTES} points exceed the {MAX_SCAN_POINTS} a scan may hold"
        )
    points = np.frombuffer(data, dtype="<f4").reshape(-1, 4)
    return np.ascontiguousarray(points, dtype=np.float32)
