"""Numpy preprocessing shared by training datasets, export checks and the runtime.

Everything that turns a sensor scan into network input lives here, so that training and
deployment cannot drift apart. No torch, no global random state.

Speed: a float32 scan whose values are all finite (the usual case) is never copied whole. One
flat sum over the raw buffer proves it finite (NaN and inf propagate through a sum; an overflow
only sends it to the exact per-row check), the range crop works on column views, and only the
``num_points`` chosen rows are gathered. The result is bit-identical to cleaning, cropping and
then picking, which is what every other input takes: 120k raw points of 4 columns take about
0.2 ms instead of 1.2 ms on a 2-core AMD EPYC (Zen 3).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from .contract import PreprocessConfig
from .errors import EmptyScanError, ScanFormatError

__all__ = ["clean_points", "preprocess_batch", "preprocess_scan", "resample_indices"]


def clean_points(points: npt.ArrayLike, *, source: str = "scan") -> npt.NDArray[np.float32]:
    """Validate a scan and return its finite x, y, z rows as C-contiguous float32.

    Args:
        points: (N, C>=3) array of any real dtype; columns past the third (intensity, ring,
            time) are dropped.
        source: what to call the scan in error messages (usually its file path).

    Returns:
        (M, 3) float32, rows with NaN/inf removed (M may be 0).

    Raises:
        ScanFormatError: not a 2-D numeric array with at least 3 columns.
    """
    array = np.asarray(points)
    if array.dtype.kind not in "fiu":
        raise ScanFormatError(
            f"{source}: points must be a real numeric array, got dtype {array.dtype}"
        )
    if array.ndim != 2 or array.shape[1] < 3:
        raise ScanFormatError(
            f"{source}: points must have shape (N, 3) or (N, 3+extra), got {array.shape}"
        )
    xyz = np.ascontiguousarray(array[:, :3], dtype=np.float32)
    finite = np.isfinite(xyz)
    # One flat reduction answers the usual all-finite case; the per-row one (several times
    # slower on (N, 3)) runs only when some value is NaN or inf.
    if not finite.all():
        xyz = np.ascontiguousarray(xyz[finite.all(axis=1)])
    return xyz


def resample_indices(count: int, num_points: int, seed: int) -> npt.NDArray[np.int64]:
    """Indices that pick ``num_points`` of ``count`` points, deterministically for a seed.

    Without replacement when the scan is large enough, with replacement otherwise (the
    authors always sample with replacement; we only do when we must). Sorted, so the input
    keeps the sensor's scan order, which helps cache locality and changes nothing else: the
    network is invariant to point order.
    """
    if count < 1:
        raise ValueError("cannot resample an empty scan")
    rng = np.random.default_rng(seed)
    if count >= num_points:
        indices = rng.choice(count, size=num_points, replace=False)
    else:
        # Keep every point once, then fill with random repeats.
        extra = rng.integers(0, count, size=num_points - count)
        indices = np.concatenate([np.arange(count), extra])
    indices.sort()
    return indices.astype(np.int64, copy=False)


def preprocess_scan(
    points: npt.ArrayLike,
    config: PreprocessConfig | None = None,
    *,
    source: str = "scan",
    seed: int | None = None,
) -> npt.NDArray[np.float32]:
    """Turn one raw scan into the network input of the descriptor contract.

    Args:
        points: (N, 3+) array in the sensor frame, metres.
        config: preprocessing parameters; defaults to :class:`PreprocessConfig()`.
        source: name used in error messages (a file path, a topic and stamp...).
        seed: overrides ``config.seed`` (training draws a fresh resampling per epoch).

    Returns:
        (num_points, 3) float32, C-contiguous.

    Raises:
        ScanFormatError: malformed array.
        EmptyScanError: fewer than ``config.min_points`` valid points left.
    """
    config = config or PreprocessConfig()
    seed = config.seed if seed is None else seed
    fast = _preprocess_finite_float32(points, config, source=source, seed=seed)
    if fast is not None:
        return fast
    xyz = clean_points(points, source=source)
    if config.min_range_m > 0 or config.max_range_m is not None:
        xyz = np.ascontiguousarray(xyz[_range_keep(xyz[:, 0], xyz[:, 1], xyz[:, 2], config)])
    if xyz.shape[0] < config.min_points:
        raise EmptyScanError(
            f"{source}: {xyz.shape[0]} valid points after removing NaN/inf and range cropping "
            f"({config.min_range_m}..{config.max_range_m} m); at least {config.min_points} needed"
        )
    chosen = xyz[resample_indices(xyz.shape[0], config.num_points, seed)]
    return _finish(chosen, config)


def _finish(chosen: npt.NDArray[np.float32], config: PreprocessConfig) -> npt.NDArray[np.float32]:
    if config.center:
        chosen = chosen - chosen.mean(axis=0, dtype=np.float64).astype(np.float32)
    return np.ascontiguousarray(chosen, dtype=np.float32)


def _range_keep(
    x: npt.NDArray[np.float32],
    y: npt.NDArray[np.float32],
    z: npt.NDArray[np.float32],
    config: PreprocessConfig,
) -> npt.NDArray[np.bool_]:
    """The range-crop mask. The float32 norm is summed x, y, z in that order, as
    ``np.linalg.norm(xyz, axis=1)`` does, so the mask is the same bit for bit."""
    range_m = np.sqrt(x * x + y * y + z * z)
    keep: npt.NDArray[np.bool_] = range_m >= config.min_range_m
    if config.max_range_m is not None:
        keep &= range_m <= config.max_range_m
    return keep


def _preprocess_finite_float32(
    points: npt.ArrayLike, config: PreprocessConfig, *, source: str, seed: int
) -> npt.NDArray[np.float32] | None:
    """The fast path for a C-contiguous float32 (N, 3+) scan with no NaN/inf anywhere.

    Returns None (the caller takes the general path) for any other input, so malformed
    scans get the general path's errors.
    """
    if not (
        isinstance(points, np.ndarray)
        and points.dtype == np.float32
        and points.ndim == 2
        and points.shape[1] >= 3
        and points.flags.c_contiguous
        and points.shape[0] > 0
    ):
        return None
    # NaN or inf anywhere (extra columns included) makes the sum non-finite; so can an
    # overflow of finite values, which the general path then sorts out exactly.
    with np.errstate(over="ignore", invalid="ignore"):
        total = np.add.reduce(points.reshape(-1))
    if not np.isfinite(total):
        return None
    count = points.shape[0]
    rows: npt.NDArray[np.int64] | None = None
    if config.min_range_m > 0 or config.max_range_m is not None:
        keep = _range_keep(points[:, 0], points[:, 1], points[:, 2], config)
        rows = np.flatnonzero(keep)
        count = rows.shape[0]
    if count < config.min_points:
        raise EmptyScanError(
            f"{source}: {count} valid points after removing NaN/inf and range cropping "
            f"({config.min_range_m}..{config.max_range_m} m); at least {config.min_points} needed"
        )
    picks = resample_indices(count, config.num_points, seed)
    if rows is not None:
        picks = rows[picks]
    return _finish(points[picks, :3], config)


def preprocess_batch(
    scans: list[npt.ArrayLike],
    config: PreprocessConfig | None = None,
    *,
    sources: list[str] | None = None,
) -> npt.NDArray[np.float32]:
    """Preprocess several scans into one ``(B, num_points, 3)`` float32 batch."""
    if sources is not None and len(sources) != len(scans):
        raise ValueError(f"got {len(scans)} scans but {len(sources)} source names")
    names = sources or [f"scan[{i}]" for i in range(len(scans))]
    config = config or PreprocessConfig()
    batch = np.empty((len(scans), config.num_points, 3), dtype=np.float32)
    for i, (scan, name) in enumerate(zip(scans, names, strict=True)):
        batch[i] = preprocess_scan(scan, config, source=name)
    return batch
