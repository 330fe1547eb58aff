"""On-disk cache of preprocessed scans, so training epochs never re-read or re-sample raw scans.

One float32 ``.npy`` per sequence, shape (N, R, num_points, 3): R resamplings of each scan made by
the shared contract (:func:`pnpgap_infer.preprocess.preprocess_scan`), resampling ``r`` with seed
``preprocess.seed + r``. Resampling 0 is exactly what the runtime feeds the model, so validation
sees deployment input; training picks a random resampling per scan and epoch (a cheap stand-in
for the authors' fresh random subsampling). The file name carries a hash of the scan files
(paths, sizes, mtimes) and the preprocessing, so a changed dataset or setting never reuses a
stale cache. Files are written to a temp name and renamed, so an interrupted build leaves nothing.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from pnpgap_infer.atomic import publish_mode
from pnpgap_infer.contract import PreprocessConfig
from pnpgap_infer.errors import DatasetError
from pnpgap_infer.preprocess import preprocess_scan

__all__ = ["CACHE_VERSION", "ScanCache", "build_scan_cache"]

logger = logging.getLogger(__name__)

CACHE_VERSION = 1
ScanReader = Callable[[Path], npt.NDArray[np.float32]]


def _default_reader(path: Path) -> npt.NDArray[np.float32]:
    from pnpgap_infer.io import read_scan

    return read_scan(path)


def _cache_key(scan_paths: Sequence[Path], preprocess: PreprocessConfig, resamplings: int) -> str:
    digest = hashlib.sha256()
    header = {"version": CACHE_VERSION, "preprocess": preprocess.to_dict(), "r": resamplings}
    digest.update(json.dumps(header, sort_keys=True).encode())
    for path in scan_paths:
        try:
            stat = path.stat()
        except OSError as err:
            raise DatasetError(f"{path}: scan file listed by the sequence is missing") from err
        digest.update(f"{path.resolve()}|{stat.st_size}|{stat.st_mtime_ns}\n".encode())
    return digest.hexdigest()[:16]


@dataclass(frozen=True)
class ScanCache:
    """Preprocessed scans of one sequence, memory-mapped read-only.

    Attributes:
        path: the ``.npy`` file.
        points: (N, R, num_points, 3) float32 memmap.
    """

    path: Path
    points: npt.NDArray[np.float32]

    def __len__(self) -> int:
        return int(self.points.shape[0])

    @property
    def resamplings(self) -> int:
        return int(self.points.shape[1])

    @property
    def num_points(self) -> int:
        return int(self.points.shape[2])

    def take(
        self, scan_indices: npt.ArrayLike, resampling: npt.ArrayLike | int = 0
    ) -> npt.NDArray[np.float32]:
        """Scans ``scan_indices`` (B,) at resampling(s) ``resampling`` -> (B, num_points, 3)."""
        scans = np.asarray(scan_indices, dtype=np.int64)
        picks = np.broadcast_to(np.asarray(resampling, dtype=np.int64), scans.shape)
        return np.ascontiguousarray(self.points[scans, picks], dtype=np.float32)


def build_scan_cache(
    scan_paths: Sequence[Path],
    preprocess: PreprocessConfig,
    cache_dir: str | Path,
    *,
    name: str,
    resamplings: int = 1,
    reader: ScanReader | None = None,
    show_progress: bool = False,
) -> ScanCache:
    """Open the cache of a sequence, building it first when absent or stale.

    Args:
        scan_paths: the sequence's scan files in index order.
        preprocess: the preprocessing contract (num_points, range crop, centring, seed).
        cache_dir: folder for the cache files (created).
        name: readable part of the file name (the sequence name).
        resamplings: R random resamplings stored per scan (>= 1).
        reader: scan reader (default :func:`pnpgap_infer.io.read_scan`).
        show_progress: draw a tqdm bar while building.

    Returns:
        The opened cache.

    Raises:
        DatasetError: a listed scan is missing; reader/preprocess errors propagate (path named).
    """
    if resamplings < 1:
        raise ValueError(f"resamplings must be >= 1, got {resamplings}")
    paths = [Path(p) for p in scan_paths]
    if not paths:
        raise DatasetError(f"sequence {name!r} has no scans to cache")
    cache_dir = Path(cache_dir)
    cache_dir.mkdir(parents=True, exist_ok=True)
    safe_name = "".join(c if c.isalnum() or c in "-_." else "_" for c in name)
    key = _cache_key(paths, preprocess, resamplings)
    path = cache_dir / f"{safe_name}-{preprocess.num_points}p-r{resamplings}-{key}.npy"
    if path.is_file():
        points = np.load(path, mmap_mode="r", allow_pickle=False)
        expected = (len(paths), resamplings, preprocess.num_points, 3)
        if points.shape == expected and points.dtype == np.float32:
            logger.debug("using scan cache %s", path)
            return ScanCache(path, points)
        logger.warning("%s: shape %s, expected %s; rebuilding", path, points.shape, expected)
    read = reader or _default_reader
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=cache_dir)
    os.close(fd)
    try:
        array = np.lib.format.open_memmap(
            tmp_name,
            mode="w+",
            dtype=np.float32,
            shape=(len(paths), resamplings, preprocess.num_points, 3),
        )
        iterator: Sequence[Path] = paths
        if show_progress:
            from tqdm import tqdm

            iterator = tqdm(paths, desc=f"caching {name}", unit="scan")
        for index, scan_path in enumerate(iterator):
            raw = read(scan_path)
            for r in range(resamplings):
                array[index, r] = preprocess_scan(
                    raw, preprocess, source=str(scan_path), seed=preprocess.seed + r
                )
        array.flush()
        del array
        publish_mode(tmp_name)
        os.replace(tmp_name, path)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise
    logger.info("cached %d scans of %s (%d resamplings) in %s", len(paths), name, resamplings, path)
    return ScanCache(path, np.load(path, mmap_mode="r", allow_pickle=False))
