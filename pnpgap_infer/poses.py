"""Robot positions for a map: one "x y z" line per scan, the HORTO-3DLM ``positions.txt`` format.

The runtime reads them when it builds a database with ``--poses``; the dataset loaders use the
same reader, so a map and its training data cannot disagree on the format.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt

from .errors import DatasetError

__all__ = ["read_positions", "read_text_lines"]


def read_text_lines(path: Path, what: str) -> list[str]:
    try:
        return path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError as err:
        raise DatasetError(f"{path}: file not found (expected {what})") from err
    except (OSError, UnicodeDecodeError) as err:
        raise DatasetError(f"{path}: cannot read {what}: {err}") from err


def read_positions(path: str | Path) -> npt.NDArray[np.float64]:
    """Read ``positions.txt``: one whitespace-separated "x y z" line per scan.

    Like the authors' loader, only the first three values count and missing ones become 0.
    Blank lines are skipped.

    Returns:
        (N, 3) float64 positions in metres.

    Raises:
        DatasetError: missing file or a line that does not hold numbers (the line number is named).
    """
    path = Path(path)
    rows: list[list[float]] = []
    for number, line in enumerate(read_text_lines(path, "'x y z' per line"), start=1):
        fields = line.replace(",", " ").split()
        if not fields:
            continue
        try:
            values = [float(v) for v in fields[:3]]
        except ValueError as err:
            raise DatasetError(
                f"{path}, line {number}: expected numbers 'x y z', found {line.strip()[:60]!r}"
            ) from err
        rows.append(values + [0.0] * (3 - len(values)))
    positions = np.asarray(rows, dtype=np.float64).reshape(-1, 3)
    if not np.isfinite(positions).all():
        bad = int(np.flatnonzero(~np.isfinite(positions).all(axis=1))[0])
        raise DatasetError(f"{path}: position {bad} is not finite: {positions[bad].tolist()}")
    return positions
