"""One scan out of a file, a bag or a pcap, named as a map names it: ``pnpgap query``.

The ids a map stores can be fed back: a scan file's path, ``<bag>#<topic>#<index>`` for a bag
message, ``<bag>#<index>`` (ids of one-topic bags from earlier versions) and
``<pcap>#<frame>`` for an Ouster frame. ``topic``/``index`` arguments do the same for a plain
bag or pcap path.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt

from ..errors import ScanFormatError
from . import is_bag, read_scan
from .ouster import is_pcap, iter_pcap_frames
from .rosbag import iter_bag_messages

__all__ = ["parse_scan_ref", "read_recorded_scan"]


def parse_scan_ref(ref: str | Path) -> tuple[Path, str | None, int | None]:
    """Split ``path[#topic]#index`` into ``(path, topic, index)``; a plain path gives Nones.

    The path is the longest prefix that exists, so a ``#`` inside a file name still works.

    Raises:
        ScanFormatError: the reference names no existing file, or its index is not a number.
    """
    text = str(ref)
    if Path(text).exists() or "#" not in text:
        return Path(text), None, None
    for parts in (text.rsplit("#", 2), text.rsplit("#", 1)):
        if len(parts) >= 2 and Path(parts[0]).exists():
            *middle, last = parts[1:]
            try:
                index = int(last)
            except ValueError as err:
                raise ScanFormatError(
                    f"{text}: expected <bag>#<topic>#<index> or <file>#<index> with a numeric "
                    f"index, found {last!r}"
                ) from err
            return Path(parts[0]), (middle[0] if middle else None), index
    raise ScanFormatError(f"{text}: no such scan file, bag or pcap")


def read_recorded_scan(
    ref: str | Path,
    *,
    format: str | None = None,
    topic: str | None = None,
    index: int | None = None,
    metadata: str | Path | None = None,
) -> tuple[npt.NDArray[np.float32], str]:
    """Read the scan ``ref`` names; returns ``(points, source)`` (source names it in messages).

    Args:
        ref: a scan file, a bag or pcap path, or a map id ``<bag>#<topic>#<index>``,
            ``<bag>#<index>``, ``<pcap>#<frame>``.
        format: reader overriding a scan file's extension.
        topic: a bag's PointCloud2 topic (overrides none given in ``ref``).
        index: the message (bag) or frame (pcap) index, 0-based.
        metadata: an Ouster pcap's sensor ``.json``.

    Raises:
        ScanFormatError: missing file, unknown topic (the PointCloud2 topics are listed), an
            index past the end (the count is named), a bag or pcap without an index, a
            topic and index given both in ``ref`` and as arguments but different.
    """
    path, ref_topic, ref_index = parse_scan_ref(ref)
    for name, given, inside in (("topic", topic, ref_topic), ("index", index, ref_index)):
        if given is not None and inside is not None and given != inside:
            raise ScanFormatError(f"{ref}: names {name} {inside!r}, but --{name} is {given!r}")
    topic = topic if topic is not None else ref_topic
    index = index if index is not None else ref_index
    if index is not None and index < 0:
        raise ScanFormatError(f"{ref}: index must be >= 0, got {index}")
    if is_pcap(path):
        if index is None:
            raise ScanFormatError(f"{path}: a pcap holds many frames; give --index or <pcap>#<n>")
        count = 0
        for frame in iter_pcap_frames(path, metadata):
            if frame.index == index:
                return frame.points, f"{path}#{index:06d}"
            count += 1
        raise ScanFormatError(f"{path}: frame {index} requested, the pcap holds {count} frames")
    if is_bag(path):
        if index is None:
            raise ScanFormatError(
                f"{path}: a bag holds many scans; give --index (and --topic) or "
                "<bag>#<topic>#<index>"
            )
        count, name = 0, (topic or "")
        for message in iter_bag_messages(path, topic):
            name = message.topic
            if message.index == index:
                if message.points is None:
                    raise message.error or ScanFormatError(f"{path}: message {index} is empty")
                return message.points, f"{path}#{message.topic}#{index:06d}"
            count += 1
        raise ScanFormatError(
            f"{path}: message {index} requested, topic {name or topic!r} holds {count} messages"
        )
    if topic is not None or index is not None:
        raise ScanFormatError(f"{path}: --topic/--index apply to bags and pcaps, not scan files")
    return read_scan(path, format), str(path)
