"""Build (or extend) a place database from scan files and bags: ``pnpgap index build``.

Resumable by design: scans whose id is already in the database are skipped without being
read, and the database is saved (atomically) every ``save_every`` new scans and when an error
stops the job, so rerunning the same command with ``append=True`` continues where it stopped.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from .errors import DatasetError, IndexMismatchError, ScanFormatError
from .index import IndexSpec, manifest_path_for
from .io.sources import count_scans, expand_sources, iter_scans
from .poses import read_positions
from .preprocess import preprocess_scan
from .progress import track
from .recognizer import PlaceRecognizer
from .verify.store import PlaceSignature, VerificationSpec

__all__ = ["BuildSummary", "build_database"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class BuildSummary:
    """What a build did.

    Attributes:
        manifest_path: the database manifest written (``index.json``).
        total: scans in the sources.
        added: scans described and added now.
        skipped_existing: scans already in the database (resumed/appended runs).
        skipped_bad: unreadable or empty scans skipped (only with ``skip_bad``).
        count: places in the database afterwards.
        seconds: wall time of the build.
    """

    manifest_path: Path
    total: int
    added: int
    skipped_existing: int
    skipped_bad: int
    count: int
    seconds: float


@dataclass
class _Pending:
    scans: list[npt.NDArray[np.float32]]
    signatures: list[PlaceSignature | None]
    ids: list[str]
    poses: list[npt.NDArray[np.float64]]
    times: list[float]


def build_database(
    sources: Sequence[str | Path],
    db_path: str | Path,
    *,
    model: str | Path | None = None,
    poses: str | Path | None = None,
    format: str | None = None,
    topic: str | None = None,
    index_spec: IndexSpec | None = None,
    verification: VerificationSpec | bool = True,
    append: bool = False,
    save_every: int = 100,
    batch_size: int = 8,
    skip_bad: bool = False,
    show_progress: bool = False,
    providers: Sequence[str] | None = None,
    threads: int | None = None,
) -> BuildSummary:
    """Describe every scan of ``sources`` and store it in the database at ``db_path``.

    Args:
        sources: scan files, folders, glob patterns and bags, in order.
        db_path: the database (``index.faiss``; its manifest is ``index.json``).
        model: the ONNX model; default the one the database remembers (when appending) or
            the shipped default model.
        poses: ``positions.txt`` with one "x y z" line per scan of ``sources``, in order.
        format: reader name overriding file extensions (``bin``, ``npy``, ``pcd``, ``ply``).
        topic: the bags' PointCloud2 topic (default: the only one).
        index_spec: FAISS index of a new database (default exact flat).
        verification: stage-2 data of a new database (see :class:`PlaceRecognizer`).
        append: add to an existing database (and skip scan ids it already has).
        save_every: save after this many new scans.
        batch_size: scans per model call.
        skip_bad: log and skip unreadable/empty scans instead of stopping.
        show_progress: draw a progress bar on stderr.
        providers, threads: onnxruntime settings.

    Returns:
        A :class:`BuildSummary`.

    Raises:
        FileExistsError: the database exists and ``append`` is False.
        DatasetError: the poses file does not have one line per scan.
        ScanFormatError, EmptyScanError: a bad scan (unless ``skip_bad``); progress is saved.
        IndexMismatchError, ModelFileError: database/model problems.
    """
    if save_every < 1 or batch_size < 1:
        raise ValueError(f"save_every and batch_size must be >= 1, got {save_every}, {batch_size}")
    started = time.perf_counter()
    db_path = Path(db_path)
    paths = expand_sources(sources, format=format)  # bad arguments fail before any model loads
    recognizer = _open(db_path, model, index_spec, verification, append, providers, threads)
    total = count_scans(paths, topic=topic)
    positions = _positions(poses, total)
    database = recognizer.database
    pending = _Pending([], [], [], [], [])
    added = skipped_existing = skipped_bad = unsaved = 0

    def flush() -> None:
        nonlocal added, unsaved
        if not pending.ids:
            return
        recognizer.add_descriptors(
            recognizer.model.embed(np.stack(pending.scans)),
            poses=np.stack(pending.poses),
            timestamps=np.asarray(pending.times, dtype=np.float64),
            scan_ids=list(pending.ids),
            signatures=list(pending.signatures) if recognizer.verifies else None,
        )
        added += len(pending.ids)
        unsaved += len(pending.ids)
        pending.scans.clear()
        pending.signatures.clear()
        pending.ids.clear()
        pending.poses.clear()
        pending.times.clear()
        if unsaved >= save_every:
            recognizer.save(db_path)
            unsaved = 0

    config = recognizer.model.preprocess
    items = iter_scans(paths, format=format, topic=topic)
    try:
        for number, item in enumerate(
            track(items, description="indexing", total=total, show_progress=show_progress)
        ):
            if item.scan_id in database or item.scan_id in pending.ids:
                skipped_existing += 1
                continue
            try:
                # Preprocess now, so a bad scan is caught (or skipped) on its own, not mid-batch.
                points = item.load()
                network_input = preprocess_scan(points, config, source=item.scan_id)
                signature = recognizer.signature(points, source=item.scan_id)
            except ScanFormatError as err:  # EmptyScanError included
                if not skip_bad:
                    raise
                logger.warning("skipping %s: %s", item.scan_id, err)
                skipped_bad += 1
                continue
            pending.scans.append(network_input)
            pending.signatures.append(signature)
            pending.ids.append(item.scan_id)
            pending.poses.append(positions[number] if positions is not None else np.full(3, np.nan))
            pending.times.append(np.nan if item.timestamp is None else item.timestamp)
            if len(pending.ids) >= batch_size:
                flush()
    finally:
        # Keep what was done, also when a bad scan or Ctrl-C stops the job: rerunning with
        # append=True resumes from here.
        try:
            flush()
        finally:
            if unsaved:
                recognizer.save(db_path)
                unsaved = 0
    if not manifest_path_for(db_path).exists():
        recognizer.save(db_path)
    summary = BuildSummary(
        manifest_path=manifest_path_for(db_path),
        total=total,
        added=added,
        skipped_existing=skipped_existing,
        skipped_bad=skipped_bad,
        count=len(database),
        seconds=time.perf_counter() - started,
    )
    logger.info("indexed %d new scans into %s (%d places)", added, db_path, summary.count)
    return summary


def _open(
    db_path: Path,
    model: str | Path | None,
    index_spec: IndexSpec | None,
    verification: VerificationSpec | bool,
    append: bool,
    providers: Sequence[str] | None,
    threads: int | None,
) -> PlaceRecognizer:
    manifest = manifest_path_for(db_path)
    if not manifest.exists():
        return PlaceRecognizer(
            model,
            providers=providers,
            threads=threads,
            index_spec=index_spec,
            verification=verification,
        )
    if not append:
        raise FileExistsError(
            f"{db_path}: a database is already there ({manifest}); pass --append to add to it "
            "or resume an interrupted build, or choose another --db"
        )
    recognizer = PlaceRecognizer(model, db_path, providers=providers, threads=threads)
    stored = recognizer.database.spec
    if index_spec is not None and index_spec.index_type != stored.index_type:
        raise IndexMismatchError(
            f"{manifest}: database uses index type {stored.index_type!r}, not "
            f"{index_spec.index_type!r}; rebuild it to change the type"
        )
    return recognizer


def _positions(poses: str | Path | None, total: int) -> npt.NDArray[np.float64] | None:
    if poses is None:
        return None
    positions = read_positions(poses)
    if len(positions) != total:
        raise DatasetError(
            f"{poses}: {len(positions)} positions, but the sources hold {total} scans; "
            "expected one 'x y z' line per scan, in order"
        )
    return positions
