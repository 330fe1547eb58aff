"""``.ply`` scans (ASCII and binary, either endianness) via the maintained ``plyfile``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt

from ..errors import ScanFormatError
from ..hints import needs
from ._common import as_points, require_file

__all__ = ["read_ply"]

_INTENSITY_NAMES = ("intensity", "scalar_intensity", "reflectance")


def read_ply(path: str | Path) -> npt.NDArray[np.float32]:
    """Read the ``vertex`` element of a ``.ply`` file as a scan.

    Args:
        path: a PLY file whose ``vertex`` element has x, y, z (intensity kept when present).

    Returns:
        (N, 3) or (N, 4) float32: x, y, z[, intensity].

    Raises:
        ImportError: ``plyfile`` is not installed (``pip install -e '.[ply]'`` in the repository).
        ScanFormatError: missing file, bad header, no vertex x/y/z, truncated data.
        EmptyScanError: no vertices.
    """
    path = require_file(path)
    try:
        from plyfile import PlyData, PlyParseError
    except ImportError as err:
        raise ImportError(needs("reading .ply scans", "plyfile", extras=["ply"])) from err
    try:
        ply = PlyData.read(str(path))
        vertex = ply["vertex"].data
    except KeyError as err:
        raise ScanFormatError(f"{path}: PLY file has no 'vertex' element") from err
    except (PlyParseError, ValueError, EOFError, IndexError, TypeError) as err:
        raise ScanFormatError(
            f"{path}: not a readable PLY file ({type(err).__name__}: {err})"
        ) from err
    names = tuple(vertex.dtype.names or ())
    missing = [name for name in ("x", "y", "z") if name not in names]
    if missing:
        raise ScanFormatError(
            f"{path}: PLY vertex properties {list(names)} lack {missing}; expected x, y, z"
        )
    extra = [name for name in _INTENSITY_NAMES if name in names][:1]
    columns = [np.asarray(vertex[name]) for name in ("x", "y", "z", *extra)]
    return as_points(columns, path)
