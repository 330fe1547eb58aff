"""PCL ``.pcd`` scans (ASCII, binary and binary_compressed) via the maintained ``pypcd4``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt

from ..errors import ScanFormatError
from ..hints import needs
from ._common import as_points, require_file

__all__ = ["read_pcd"]

_EXTRA_FIELDS = ("intensity",)


def read_pcd(path: str | Path) -> npt.NDArray[np.float32]:
    """Read a ``.pcd`` scan.

    Args:
        path: a PCD v0.7 file with fields x, y, z (intensity is kept when present).

    Returns:
        (N, 3) or (N, 4) float32: x, y, z[, intensity].

    Raises:
        ImportError: ``pypcd4`` is not installed (``pip install -e '.[pcd]'`` in the repository).
        ScanFormatError: missing file, bad header, no x/y/z fields, truncated data.
        EmptyScanError: the file holds no points.
    """
    path = require_file(path)
    try:
        from pypcd4.pypcd4 import PointCloud
    except ImportError as err:
        raise ImportError(needs("reading .pcd scans", "pypcd4", extras=["pcd"])) from err
    try:
        cloud = PointCloud.from_path(path)
        fields = tuple(cloud.fields)
        expected = int(cloud.points)
        data = cloud.pc_data
    except (ValueError, RuntimeError, KeyError, TypeError, IndexError) as err:
        # pypcd4 signals bad headers (pydantic), bad encodings and short buffers this way.
        raise ScanFormatError(
            f"{path}: not a readable PCD file ({type(err).__name__}: {err})"
        ) from err
    missing = [name for name in ("x", "y", "z") if name not in fields]
    if missing:
        raise ScanFormatError(
            f"{path}: PCD fields {list(fields)} lack {missing}; expected at least x, y, z"
        )
    if len(data) != expected:
        raise ScanFormatError(
            f"{path}: header says {expected} points but the data holds {len(data)} (truncated?)"
        )
    names = ["x", "y", "z", *[name for name in _EXTRA_FIELDS if name in fields]]
    columns = [np.asarray(data[name]).reshape(len(data), -1)[:, 0] for name in names]
    return as_points(columns, path)
