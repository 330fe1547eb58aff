"""Turn command-line scan arguments (files, folders, globs, bags) into an ordered scan stream.

Scan ids are stable across runs, which is what makes ``pnpgap index build --append``
resumable: a file's id is its resolved absolute path (POSIX form), so ``./scans`` and
``/data/scans`` name the same scans; a bag message's id is ``<resolved bag>#<topic>#<index in
topic>``, so two LiDAR topics of one bag are different places. :attr:`ScanItem.aliases` holds
the ids earlier versions gave (the path as typed; ``<bag>#<index>`` for one-topic bags), so
databases built before keep resuming without duplicates.
"""

from __future__ import annotations

import glob
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from ..errors import ScanFormatError
from . import READERS, inspect_bag, is_bag, read_scan, reader_for
from .rosbag import iter_bag_messages, pointcloud_topics

__all__ = ["ScanItem", "count_scans", "expand_sources", "iter_scans"]

_GLOB_CHARS = frozenset("*?[")


@dataclass(frozen=True)
class ScanItem:
    """One scan of a stream; ``load()`` reads it (files are read only when needed).

    ``load()`` raises the scan's own error (a bad file, a bad bag message), so a caller can skip
    that one scan and go on. ``aliases`` are ids earlier pnpgap versions gave the same scan.
    ``span`` is how many of :func:`count_scans`' scans the item stands for: 1, or the unread
    rest of a bag whose storage failed, so the n-th line of a pose file stays the n-th scan's.
    """

    scan_id: str
    timestamp: float | None
    load: Callable[[], npt.NDArray[np.float32]]
    aliases: tuple[str, ...] = ()
    span: int = 1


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
    """Yield every scan of ``paths`` (from :func:`expand_sources`) in order.

    A bag whose storage fails part-way yields one last item whose ``load()`` raises that error,
    so the scans of the other sources still come.
    """
    for path in paths:
        if is_bag(path):
            yield from _bag_items(path, topic)
        else:
            given = path.as_posix()
            scan_id = _resolved(path)
            yield ScanItem(
                scan_id=scan_id,
                timestamp=None,
                load=_reader(path, format),
                aliases=(given,) if given != scan_id else (),
            )


def _bag_items(path: Path, topic: str | None) -> Iterator[ScanItem]:
    bag = _resolved(path)
    # Ids before the topic was part of them were <bag as given>#<index>; only a one-topic bag
    # can be matched to them without mistaking a second topic's scans for the first's.
    topics = pointcloud_topics(path)
    legacy = len(topics) == 1
    messages = iter_bag_messages(path, topic)
    index, name = -1, topic
    while True:
        try:
            message = next(messages)
        except StopIteration:
            return
        except ScanFormatError as err:
            if index < 0:
                raise  # nothing read: an unreadable bag or a topic problem
            yield ScanItem(
                scan_id=f"{bag}#{name}#rest-after-{index:06d}",
                timestamp=None,
                load=_raiser(err),
                span=max(topics.get(name or "", 0) - index - 1, 0),
            )
            return
        index, name = message.index, message.topic
        load = _constant(message.points) if message.points is not None else _raiser(message.error)
        yield ScanItem(
            scan_id=f"{bag}#{message.topic}#{message.index:06d}",
            timestamp=message.stamp_ns / 1e9,
            load=load,
            aliases=(f"{path.as_posix()}#{message.index:06d}",) if legacy else (),
        )


def _resolved(path: Path) -> str:
    """Absolute path with symlinks and ``..`` resolved, POSIX form: one id however it is spelt."""
    try:
        return path.resolve().as_posix()
    except (OSError, RuntimeError):  # a symlink loop: keep the absolute spelling
        return path.absolute().as_posix()


def _constant(points: npt.NDArray[np.float32]) -> Callable[[], npt.NDArray[np.float32]]:
    return lambda: points


def _raiser(error: ScanFormatError | None) -> Callable[[], npt.NDArray[np.float32]]:
    def load() -> npt.NDArray[np.float32]:
        raise error or ScanFormatError("a bag message without points or error")

    return load


def _reader(path: Path, format: str | None) -> Callable[[], npt.NDArray[np.float32]]:
    return lambda: read_scan(path, format)
