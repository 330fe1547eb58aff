"""Ouster ``.pcap`` recordings via ``ouster-sdk`` (optional extra ``[ouster]``).

A pcap holds UDP packets only; the sensor's intrinsics are in a ``.json`` metadata file that
the driver saved beside it, so a pcap without one is refused instead of guessed. Each frame
keeps per-point time, ring (beam row) and intensity for readers that want them
(:class:`OusterFrame`); the descriptor contract uses x, y, z only. Returns with range 0 (no
echo) are dropped.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from ..errors import ScanFormatError
from ..hints import needs
from ._common import MAX_SCAN_BYTES, MAX_SCAN_POINTS

__all__ = [
    "PCAP_SUFFIXES",
    "OusterFrame",
    "count_pcap_frames",
    "is_pcap",
    "iter_pcap_frames",
    "pcap_metadata",
]

logger = logging.getLogger(__name__)

PCAP_SUFFIXES = (".pcap",)
# Field holding the return strength, by preference (sensor profiles differ in what they send).
_INTENSITY_FIELDS = ("SIGNAL", "REFLECTIVITY", "NEAR_IR")


@dataclass(frozen=True)
class OusterFrame:
    """One full rotation of an Ouster sensor.

    Attributes:
        index: the frame's position in the pcap (0-based).
        stamp_ns: time of the frame's first valid column, nanoseconds (sensor clock).
        points: (N, 4) float32 x, y, z (metres, sensor frame) and intensity.
        time_ns: (N,) int64 per-point column time in nanoseconds.
        ring: (N,) uint16 beam row of each point (0 = top beam).
    """

    index: int
    stamp_ns: int
    points: npt.NDArray[np.float32]
    time_ns: npt.NDArray[np.int64]
    ring: npt.NDArray[np.uint16]


def is_pcap(path: str | Path) -> bool:
    """True for a ``.pcap`` file name."""
    return Path(path).suffix.lower() in PCAP_SUFFIXES


def pcap_metadata(path: str | Path, metadata: str | Path | None = None) -> Path:
    """The sensor metadata of a pcap: ``metadata`` or the ``.json`` beside it.

    Raises:
        ScanFormatError: the pcap or its metadata is missing (both paths named).
    """
    path = Path(path)
    if not path.is_file():
        raise ScanFormatError(f"{path}: pcap file not found")
    found = Path(metadata) if metadata is not None else path.with_suffix(".json")
    if not found.is_file():
        raise ScanFormatError(
            f"{path}: an Ouster pcap needs its sensor metadata; expected {found} "
            "(the .json the driver saved with the recording; pass it with --metadata)"
        )
    if found.stat().st_size > MAX_SCAN_BYTES:
        raise ScanFormatError(f"{found}: {found.stat().st_size} bytes is too large for metadata")
    return found


def _sdk() -> tuple[Any, Any]:
    try:
        from ouster.sdk import pcap
    except ImportError as err:
        raise ImportError(needs("reading Ouster pcaps", "ouster-sdk", extras=["ouster"])) from err
    try:
        from ouster.sdk import core
    except ImportError:  # ouster-sdk < 0.14 keeps XYZLut in ``client``
        from ouster.sdk import client as core
    return pcap, core


def _open(path: Path, meta: Path) -> Any:
    pcap, _ = _sdk()
    source_type = getattr(pcap, "PcapFrameSetSource", None) or pcap.PcapScanSource
    try:
        return source_type(str(path), meta=[str(meta)])
    except (RuntimeError, ValueError, OSError, KeyError) as err:
        raise ScanFormatError(
            f"{path}: cannot open the pcap with metadata {meta} ({type(err).__name__}: {err})"
        ) from err


def _frames(source: Any) -> Iterator[Any]:
    for item in source:
        # A frame set (or an older SDK's list of scans) holds one frame per sensor.
        frame = item if hasattr(item, "timestamp") else item[0]
        if frame is not None:
            yield frame


def count_pcap_frames(path: str | Path, metadata: str | Path | None = None) -> int:
    """Number of frames :func:`iter_pcap_frames` yields (reads the packets once)."""
    path = Path(path)
    meta = pcap_metadata(path, metadata)
    source = _open(path, meta)
    try:
        return sum(1 for _ in _frames(source))
    finally:
        source.close()


def iter_pcap_frames(path: str | Path, metadata: str | Path | None = None) -> Iterator[OusterFrame]:
    """Yield every frame of an Ouster pcap with x, y, z, intensity, per-point time and ring.

    Args:
        path: the ``.pcap``.
        metadata: the sensor ``.json``; default the file of the same stem beside the pcap.

    Raises:
        ImportError: ``ouster-sdk`` is not installed (the extra is named).
        ScanFormatError: missing pcap or metadata, metadata the SDK refuses, or a frame
            larger than :data:`MAX_SCAN_POINTS`.
    """
    path = Path(path)
    meta = pcap_metadata(path, metadata)
    _, core = _sdk()
    source = _open(path, meta)
    try:
        info = source.sensor_info[0]
        lut = core.XYZLut(info, use_extrinsics=False)
        rows = int(info.format.pixels_per_column)
        columns = int(info.format.columns_per_frame)
        if rows * columns > MAX_SCAN_POINTS:
            raise ScanFormatError(
                f"{meta}: {rows} x {columns} points per frame exceed the {MAX_SCAN_POINTS} "
                "points a scan may hold"
            )
        ring = np.repeat(np.arange(rows, dtype=np.uint16)[:, None], columns, axis=1)
        for index, frame in enumerate(_frames(source)):
            yield _frame(index, frame, lut, ring)
    finally:
        source.close()


def _frame(index: int, frame: Any, lut: Any, ring: npt.NDArray[np.uint16]) -> OusterFrame:
    fields = set(frame.fields)
    range_mm = np.asarray(frame.field("RANGE"))
    xyz = np.asarray(lut(range_mm), dtype=np.float64)
    name = next((f for f in _INTENSITY_FIELDS if f in fields), None)
    intensity = (
        np.asarray(frame.field(name), dtype=np.float32)
        if name is not None
        else np.zeros(range_mm.shape, np.float32)
    )
    stamps = np.asarray(frame.timestamp, dtype=np.int64)
    time_ns = np.broadcast_to(stamps[None, :], range_mm.shape)
    valid = range_mm > 0
    points = np.concatenate([xyz[valid], intensity[valid][:, None]], axis=1).astype(np.float32)
    live = stamps[stamps > 0]
    return OusterFrame(
        index=index,
        stamp_ns=int(live[0]) if len(live) else 0,
        points=np.ascontiguousarray(points),
        time_ns=np.ascontiguousarray(time_ns[valid]),
        ring=np.ascontiguousarray(ring[valid]),
    )
