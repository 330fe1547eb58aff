"""Input checks of the place database: descriptors, new place ids, segments, search arguments.

Every check runs before the database takes its lock, so a bad call fails with one line that
names the argument and leaves the database as it was; kept here so
:mod:`pnpgap_infer.index` reads as what it does, not how it guards it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt

from ._index_metadata import NO_SEGMENT
from .errors import IndexMismatchError, ModelContractError
from .verify.store import PlaceSignature, SignatureStore

__all__ = [
    "UNIT_NORM_TOLERANCE",
    "check_descriptors",
    "check_new_ids",
    "check_place_arguments",
    "check_search_arguments",
    "new_ids",
    "require_signatures",
    "segment_column",
]

UNIT_NORM_TOLERANCE = 1e-3  # fp16 models give norms within ~1e-4; anything further is a bug


def check_descriptors(
    descriptors: npt.ArrayLike, dim: int, *, owner: str = "this database"
) -> npt.NDArray[np.float32]:
    """Validate descriptors: (M, D) or (D,), finite, unit norm. Returns (M, D) float32.

    ``owner`` names the place database in the shape error (a fleet map gives its URI).

    Raises:
        ModelContractError: wrong shape/dimension, non-finite values or norm far from 1.
    """
    array = np.asarray(descriptors)
    if array.dtype.kind not in "fiu":
        raise ModelContractError(f"descriptors must be real numbers, got dtype {array.dtype}")
    if array.ndim == 1:
        array = array[np.newaxis]
    if array.ndim != 2 or array.shape[1] != dim:
        raise ModelContractError(
            f"descriptors must have shape (M, {dim}) or ({dim},) for {owner}, "
            f"got {np.asarray(descriptors).shape}"
        )
    vectors = np.ascontiguousarray(array, dtype=np.float32)
    if not np.isfinite(vectors).all():
        raise ModelContractError("descriptors contain NaN or inf")
    norms = np.linalg.norm(vectors, axis=1)
    bad = np.flatnonzero(np.abs(norms - 1.0) > UNIT_NORM_TOLERANCE)
    if bad.size:
        raise ModelContractError(
            f"descriptors must have unit L2 norm (within {UNIT_NORM_TOLERANCE}); row "
            f"{int(bad[0])} has norm {float(norms[bad[0]]):.6f}"
        )
    return vectors


def segment_column(segments: npt.ArrayLike | None, count: int) -> npt.NDArray[np.int32]:
    """(count,) int32 segment labels; ``NO_SEGMENT`` everywhere when none are given.

    Raises:
        ValueError: not ``count`` integers.
    """
    if segments is None:
        return np.full(count, NO_SEGMENT, dtype=np.int32)
    segment_array = np.asarray(segments).reshape(-1)
    if segment_array.shape != (count,) or segment_array.dtype.kind not in "iu":
        raise ValueError(f"segments must be {count} integers, got {segment_array!r}")
    return segment_array.astype(np.int32)


def check_place_arguments(
    count: int,
    scan_ids: Sequence[str | None] | None,
    signatures: Sequence[PlaceSignature | None] | None,
    store: SignatureStore | None,
    path: Path | None,
) -> None:
    """Refuse ids or stage-2 signatures that do not pair one to one with ``count`` descriptors,
    and signatures for a database (at ``path``) that keeps no stage-2 data.

    Raises:
        ValueError: names the counts found, or the database.
    """
    if scan_ids is not None and len(scan_ids) != count:
        raise ValueError(f"got {count} descriptors but {len(scan_ids)} scan ids")
    if signatures is not None:
        if store is None:
            raise ValueError(f"{path or 'this database'} keeps no stage-2 data (verification=None)")
        if len(signatures) != count:
            raise ValueError(f"got {count} descriptors but {len(signatures)} signatures")


def new_ids(start: int, count: int, scan_ids: Sequence[str | None] | None) -> list[str]:
    """The ids of ``count`` places added at row ``start``: a missing id is its row number."""
    return [
        str(start + i) if scan_ids is None or scan_ids[i] is None else str(scan_ids[i])
        for i in range(count)
    ]


def check_new_ids(ids: list[str], rows: Mapping[str, int]) -> None:
    """Refuse empty, multi-line or duplicate ids (within ``ids`` or against stored ``rows``),
    since ``index.ids`` holds one id per line and a row must be found by its id.

    Raises:
        ValueError: names the id and, for a stored one, its row.
    """
    seen: set[str] = set()
    for scan_id in ids:
        if not scan_id or "\n" in scan_id or "\r" in scan_id:
            raise ValueError(f"scan id {scan_id!r} must be non-empty and on one line")
        if scan_id in rows or scan_id in seen:
            row = rows.get(scan_id)
            where = f" (row {row})" if row is not None else " (twice in this batch)"
            raise ValueError(f"scan id {scan_id!r} is already in the database{where}")
        seen.add(scan_id)


def check_search_arguments(
    query: npt.NDArray[np.float32],
    k: int,
    exclude_recent: int,
    exclude_recent_s: float | None,
    pose: npt.ArrayLike | None,
    max_distance_m: float | None,
) -> None:
    """Refuse a search that could only return nonsense (several queries, k < 1, negative
    exclusions, a distance filter without the query's pose).

    Raises:
        ValueError: names the argument and the value found.
    """
    if query.shape[0] != 1:
        raise ValueError(f"search takes one descriptor, got {query.shape[0]}")
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if exclude_recent < 0:
        raise ValueError(f"exclude_recent must be >= 0 frames, got {exclude_recent}")
    if exclude_recent_s is not None and not (
        math.isfinite(exclude_recent_s) and exclude_recent_s >= 0
    ):
        raise ValueError(f"exclude_recent_s must be >= 0 seconds, got {exclude_recent_s}")
    if max_distance_m is not None and pose is None:
        raise ValueError("max_distance_m needs the query's pose (pose=(x, y, z))")


def require_signatures(store: SignatureStore | None, path: Path | None) -> SignatureStore:
    """The stage-2 store of a database, which a database of descriptors only lacks.

    Raises:
        IndexMismatchError: names the database and what to do instead.
    """
    if store is None:
        where = path if path is not None else "this database"
        raise IndexMismatchError(
            f"{where}: holds descriptors only (no stage-2 data), so it cannot verify "
            "matches; query it with verify=False, or rebuild it with this pnpgap "
            "(pnpgap index build) to store Scan Contexts"
        )
    return store
