"""Turn command-line scan arguments (files, folders, globs, bags) into an ordered scan stream.

Scan ids are stable across runs of the same command, which is what makes ``pnpgap index build
--append`` resumable: a file's id is its path as given (POSIX form), a bag message's id is
``<bag>#<index in topic>``.
"""

from __future__ import annotations

import glob
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from ..errors import ScanFormatError
from . import READERS, inspect_bag, is_bag, iter_bag_scans, read_scan, reader_for

__all__ = ["ScanItem", "count_scans", "expand_sources", "iter_scans"]

_GLOB_CHARS = frozenset("*?[")


@dataclass(frozen=True)
class ScanItem:
    """One scan of a stream; ``load()`` reads it (files are read only when needed)."""

    scan_id: str
    timestamp: float | None
    load: Callable[[], npt.NDArray[np.float32]]


def expand_sources(sources: Sequence[str | Path], *, format: str | None = None) -> list[Path]:
    """Expand arguments into scan files and bags, in order.

    A folder gives its scan files sorted by name (or is itself a ROS2 bag); a pattern with
    ``*``, ``?`` or ``[`` is a (recursive ``**``) glob, sorted; a file is taken as it is.

    Raises:
        ScanFormatError: an argument matches nothing, or a folder holds no scan files.
    """
    suffixes = set(READERS) if format is None else {"." + format.lower().lstrip(".")}
    if format is not None:
        reader_for(f"scan.{format}", format)  # unknown format: fail before touching files
    paths: list[Path] = []
    for source in sources:
        path = Path(source)
        if path.is_dir() and not is_bag(path):
            found = sorted(
                p for p in path.iterdir() if p.is_file() and p.suffix.lower() in suffixes
            )
            if not found:
                raise ScanFormatError(
                    f"{path}: folder holds no scan files ({', '.join(sorted(suffixes))})"
                )
            paths.extend(found)
        elif path.exists():
            paths.append(path)
        elif _GLOB_CHARS & set(str(source)):
            matches = sorted(Path(p) for p in glob.glob(str(source), recursive=True))
            files = [p for p in matches if p.is_file() or is_bag(p)]
            if not files:
                raise ScanFormatError(f"{source}: the pattern matches no files")
            paths.extend(files)
        else:
            raise ScanFormatError(f"{path}: no such scan file, folder, bag or glob pattern")
    return paths


def count_scans(paths: Sequence[Path], *, topic: str | None = None) -> int:
    """Number of scans the stream will yield (bags are counted from their index)."""
    return sum(inspect_bag(p, topic).count if is_bag(p) else 1 for p in paths)


def iter_scans(
    paths: Sequence[Path], *, format: str | None = None, topic: str | None = None
) -> Iterator[ScanItem]:
    """Yield every scan of ``paths`` (from :func:`expand_sources`) in order."""
    for path in paths:
        if is_bag(path):
            for index, (stamp_ns, points) in enumerate(iter_bag_scans(path, topic)):
                yield ScanItem(
                    scan_id=f"{path.as_posix()}#{index:06d}",
                    timestamp=stamp_ns / 1e9,
                    load=_constant(points),
                )
        else:
            yield ScanItem(scan_id=path.as_posix(), timestamp=None, load=_reader(path, format))


def _constant(points: npt.NDArray[np.float32]) -> Callable[[], npt.NDArray[np.float32]]:
    return lambda: points


def _reader(path: Path, format: str | None) -> Callable[[], npt.NDArray[np.float32]]:
    return lambda: read_scan(path, format)
