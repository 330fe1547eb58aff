"""The paper's place-recognition protocol, as the authors' evaluation code runs it.

Reference notes, section e: positions are planar (z zeroed); the database of query q holds the
scans [0, q - W) (the query and the W most recent frames are excluded, W in frames); a query
counts in the denominator when its geographically nearest database scan is within r (<= r); it is
a true positive at k when any of its top-k retrieved scans is within r and in the query's segment;
a query none of whose K nearest database scans shares its segment is skipped. Retrieval is
exhaustive (numpy), by Euclidean distance between descriptors (== inner product for unit norm).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from pnpgap.training.ground_truth import EvalGroundTruth

__all__ = [
    "RetrievalResult",
    "authors_one_percent_k",
    "eval_window_problem",
    "evaluate_place_recognition",
    "evaluate_ranked_lists",
    "one_percent_k",
    "ranking_depth",
]

logger = logging.getLogger(__name__)

_CHUNK_QUERIES = 128
AUTHORS_MIN_K = 25


def one_percent_k(num_scans: int) -> int:
    """k of the true Recall@1%: 1% of the sequence's scans, rounded, at least 1.

    We take 1% of the whole sequence (what the authors call 1%) rather than of each query's
    growing database, so one k holds for every query and Recall@1% is a point of the curve.
    Rounding is Python's ``round`` (half to even), as in the authors' code.
    """
    return max(1, round(num_scans / 100))


def authors_one_percent_k(num_scans: int) -> int:
    """k the authors' ``train_knn.py`` reports as "Recall@1%": max(25, round(N / 100))."""
    return max(AUTHORS_MIN_K, round(num_scans / 100))


def eval_window_problem(
    positions: npt.ArrayLike, window_frames: int, radius_m: float = 10.0
) -> str | None:
    """Why an evaluation window W does not suit a sequence, or None when it does.

    W is counted in frames, so one value cannot suit every scan rate: the authors use 600 for
    their 10 Hz sequences and 100 for GTJ23 (661 scans). Two failures are caught:

    * W >= N / 2: every query's database loses at least half of the sequence, and only scans
      after frame W can be queries (600 on GTJ23 leaves 61);
    * the last W frames span less than ``radius_m`` of travel (median planar step x W): the
      database then still holds the query's own pass, so Recall@1 measures the trajectory.

    Args:
        positions: (N, 2+) scan positions in metres, in scan order.
        window_frames: W.
        radius_m: the protocol's true-positive radius.
    """
    pos = np.asarray(positions, dtype=np.float64)
    count = len(pos)
    if count == 0:
        return None
    if window_frames >= count / 2:
        return (
            f"the evaluation window of {window_frames} frames is at least half of the "
            f"{count} scans: only scans after frame {window_frames} can be queries"
        )
    if count < 2:
        return None
    steps = np.linalg.norm(np.diff(pos[:, :2], axis=0), axis=1)
    moving = steps[steps > 1e-6]
    if len(moving) == 0:
        return None
    step_m = float(np.median(moving))
    span_m = step_m * window_frames
    if span_m < radius_m:
        return (
            f"the evaluation window of {window_frames} frames spans about {span_m:.1f} m of "
            f"travel (median step {step_m:.3g} m), less than the {radius_m:g} m radius: "
            "queries can match their own pass; use a window of at least "
            f"{int(np.ceil(radius_m / step_m - 1e-6))} frames"
        )
    return None


@dataclass(frozen=True)
class RetrievalResult:
    """Recall figures of one sequence, plus the per-query top-1 matches for plots.

    Attributes:
        recall_at_1: Recall@1 (fraction in [0, 1]; 0.0 when no query counts).
        recall_at_1pct: true Recall@1% (k = ``recall_at_1pct_k``, see :func:`one_percent_k`).
        recall_at_1pct_k: the k used for ``recall_at_1pct``.
        recall_at_authors_1pct: the authors' "Recall@1%", really Recall@max(25, 1%).
        authors_1pct_k: the k used for ``recall_at_authors_1pct``.
        recall_curve: (top_k,) Recall@k for k = 1..top_k, non-decreasing.
        per_segment_recall_at_1: Recall@1 of the counted queries of each segment label.
        num_queries: queries given.
        num_counted: queries in the denominator (nearest database scan within the radius).
        num_skipped: queries dropped (empty database, or the authors' segment skip rule).
        query_indices: (C,) scan indices of the counted queries.
        top1_indices: (C,) the top-1 retrieved scan of each counted query (-1: the method
            returned no place, see :func:`evaluate_ranked_lists`).
        top1_is_true: (C,) whether that top-1 is a true positive.
        num_scans: scans in the sequence.
        radius_m, window_frames, top_k, use_segments: the protocol settings used.
    """

    recall_at_1: float
    recall_at_1pct: float
    recall_at_1pct_k: int
    recall_at_authors_1pct: float
    authors_1pct_k: int
    recall_curve: npt.NDArray[np.float64]
    per_segment_recall_at_1: dict[int, float]
    num_queries: int
    num_counted: int
    num_skipped: int
    query_indices: npt.NDArray[np.int64]
    top1_indices: npt.NDArray[np.int64]
    top1_is_true: npt.NDArray[np.bool_]
    num_scans: int
    radius_m: float
    window_frames: int
    top_k: int
    use_segments: bool
    segment_counts: dict[int, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.recall_curve.shape != (self.top_k,):
            raise ValueError(f"recall_curve must have shape ({self.top_k},)")
        sizes = {len(self.query_indices), len(self.top1_indices), len(self.top1_is_true)}
        if len(sizes) != 1 or sizes.pop() not in (0, self.num_counted):
            raise ValueError(
                "query_indices/top1_indices/top1_is_true must have num_counted rows (or none)"
            )

    def to_dict(self, *, include_matches: bool = True) -> dict[str, Any]:
        """JSON-ready dict (plain floats/ints/lists); ``include_matches`` adds per-query arrays."""
        values: dict[str, Any] = {
            "recall_at_1": float(self.recall_at_1),
            "recall_at_1pct": float(self.recall_at_1pct),
            "recall_at_1pct_k": int(self.recall_at_1pct_k),
            "recall_at_authors_1pct": float(self.recall_at_authors_1pct),
            "authors_1pct_k": int(self.authors_1pct_k),
            "recall_curve": [float(v) for v in self.recall_curve],
            "per_segment_recall_at_1": {
                str(k): float(v) for k, v in self.per_segment_recall_at_1.items()
            },
            "segment_counts": {str(k): int(v) for k, v in self.segment_counts.items()},
            "num_queries": int(self.num_queries),
            "num_counted": int(self.num_counted),
            "num_skipped": int(self.num_skipped),
            "num_scans": int(self.num_scans),
            "radius_m": float(self.radius_m),
            "window_frames": int(self.window_frames),
            "top_k": int(self.top_k),
            "use_segments": bool(self.use_segments),
        }
        if include_matches:
            values["query_indices"] = [int(v) for v in self.query_indices]
            values["top1_indices"] = [int(v) for v in self.top1_indices]
            values["top1_is_true"] = [bool(v) for v in self.top1_is_true]
        return values

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> RetrievalResult:
        """Inverse of :meth:`to_dict` (without matches the per-query arrays come back empty)."""
        return cls(
            recall_at_1=float(values["recall_at_1"]),
            recall_at_1pct=float(values["recall_at_1pct"]),
            recall_at_1pct_k=int(values["recall_at_1pct_k"]),
            recall_at_authors_1pct=float(values["recall_at_authors_1pct"]),
            authors_1pct_k=int(values["authors_1pct_k"]),
            recall_curve=np.asarray(values["recall_curve"], dtype=np.float64),
            per_segment_recall_at_1={
                int(k): float(v) for k, v in values["per_segment_recall_at_1"].items()
            },
            segment_counts={int(k): int(v) for k, v in values.get("segment_counts", {}).items()},
            num_queries=int(values["num_queries"]),
            num_counted=int(values["num_counted"]),
            num_skipped=int(values["num_skipped"]),
            query_indices=np.asarray(values.get("query_indices", []), dtype=np.int64),
            top1_indices=np.asarray(values.get("top1_indices", []), dtype=np.int64),
            top1_is_true=np.asarray(values.get("top1_is_true", []), dtype=bool),
            num_scans=int(values["num_scans"]),
            radius_m=float(values["radius_m"]),
            window_frames=int(values["window_frames"]),
            top_k=int(values["top_k"]),
            use_segments=bool(values["use_segments"]),
        )


def _query_indices(queries: EvalGroundTruth | npt.ArrayLike, count: int) -> npt.NDArray[np.int64]:
    raw = queries.anchors if isinstance(queries, EvalGroundTruth) else queries
    array = np.asarray(raw)
    if array.size == 0:
        return np.zeros(0, dtype=np.int64)
    if array.dtype.kind not in "iu" or array.ndim != 1:
        raise ValueError(
            f"queries must be a 1-D array of scan indices, got {array.dtype} {array.shape}"
        )
    if array.min() < 0 or array.max() >= count:
        raise ValueError(
            f"queries must be scan indices in [0, {count}), found {array.min()}..{array.max()}"
        )
    return array.astype(np.int64)


def _top_k_by_score(scores: npt.NDArray[np.float64], k: int) -> npt.NDArray[np.int64]:
    """(Q, k) column indices of the k smallest scores per row, ordered by (score, index)."""
    if k >= scores.shape[1]:
        return np.argsort(scores, axis=1, kind="stable").astype(np.int64)
    part = np.argpartition(scores, k - 1, axis=1)[:, :k]
    part_scores = np.take_along_axis(scores, part, axis=1)
    order = np.lexsort((part, part_scores), axis=1)
    return np.take_along_axis(part, order, axis=1).astype(np.int64)


def ranking_depth(num_scans: int, top_k: int) -> int:
    """How many ranked places per query the protocol reads: enough for Recall@top_k, the true
    Recall@1% and the authors' Recall@max(25, 1%)."""
    k = max(top_k, one_percent_k(num_scans), authors_one_percent_k(num_scans))
    return max(1, min(num_scans, k))


Retrieve = Callable[[npt.NDArray[np.int64], npt.NDArray[np.bool_], int], npt.NDArray[np.int64]]


def _descriptor_retrieve(descriptors: npt.NDArray[np.float64]) -> Retrieve:
    """Exhaustive Euclidean ranking (== inner product for unit descriptors)."""
    squared_norms = np.einsum("ij,ij->i", descriptors, descriptors)

    def retrieve(
        rows: npt.NDArray[np.int64], in_database: npt.NDArray[np.bool_], k: int
    ) -> npt.NDArray[np.int64]:
        scores = squared_norms[None, :] - 2.0 * (descriptors[rows] @ descriptors.T)
        scores = np.where(in_database, scores, np.inf)
        return _top_k_by_score(scores, k)

    return retrieve


def evaluate_place_recognition(
    descriptors: npt.ArrayLike,
    positions: npt.ArrayLike,
    segments: npt.ArrayLike | None,
    queries: EvalGroundTruth | npt.ArrayLike,
    *,
    window_frames: int = 600,
    radius_m: float = 10.0,
    top_k: int = 25,
    use_segments: bool = True,
) -> RetrievalResult:
    """Run the paper's retrieval protocol on the descriptors of one sequence.

    Args:
        descriptors: (N, D) one descriptor per scan, in scan order (unit norm in practice;
            ranking is by Euclidean distance, which equals inner-product ranking then).
        positions: (N, 3) or (N, 2) scan positions in metres; z is ignored.
        segments: (N,) integer segment labels, or ``None`` (one segment, e.g. KITTI).
        queries: an :class:`EvalGroundTruth` (its anchors are the queries) or (Q,) indices.
        window_frames: W; the database of query q is the scans [0, q - W).
        radius_m: true-positive radius r (<= r), 10 m in the paper.
        top_k: length of the Recall@k curve (25 in the paper).
        use_segments: require the retrieved scan's segment to equal the query's (paper's
            HORTO-3DLM rule); off for KITTI. Also enables the authors' segment skip rule.

    Returns:
        RetrievalResult.

    Raises:
        ValueError: shapes disagree or a setting is out of range.
    """
    desc = np.asarray(descriptors, dtype=np.float64)
    pos = np.asarray(positions, dtype=np.float64)
    if desc.ndim != 2 or pos.ndim != 2 or pos.shape[1] not in (2, 3) or len(desc) != len(pos):
        raise ValueError(
            f"descriptors (N, D) and positions (N, 3) must agree, got {desc.shape} and {pos.shape}"
        )
    if not np.isfinite(desc).all():
        raise ValueError("descriptors and positions must be finite (NaN/inf found)")
    return _evaluate(
        _descriptor_retrieve(desc),
        pos,
        segments,
        queries,
        window_frames=window_frames,
        radius_m=radius_m,
        top_k=top_k,
        use_segments=use_segments,
    )


def evaluate_ranked_lists(
    query_indices: npt.ArrayLike,
    ranked: npt.ArrayLike,
    positions: npt.ArrayLike,
    segments: npt.ArrayLike | None,
    queries: EvalGroundTruth | npt.ArrayLike,
    *,
    window_frames: int = 600,
    radius_m: float = 10.0,
    top_k: int = 25,
    use_segments: bool = True,
) -> RetrievalResult:
    """The same protocol for a method that ranks places itself (Scan Context, MapClosures...).

    Args:
        query_indices: (M,) the scans the method answered (a superset of the counted queries).
        ranked: (M, L) each answered scan's places, best first, padded with -1 (a method may
            return fewer places than asked, e.g. none); every place must lie in the query's
            database [0, q - W). A -1 counts as a miss; L >= :func:`ranking_depth` for the
            full figures (shorter lists simply miss beyond L).
        positions, segments, queries, window_frames, radius_m, top_k, use_segments: as in
            :func:`evaluate_place_recognition`.

    Raises:
        ValueError: shapes disagree, a counted query was not answered, or a ranked place is
            outside its query's database.
    """
    answered = np.asarray(query_indices, dtype=np.int64)
    lists = np.asarray(ranked, dtype=np.int64)
    pos = np.asarray(positions, dtype=np.float64)
    if answered.ndim != 1 or lists.ndim != 2 or len(lists) != len(answered):
        raise ValueError(
            f"query_indices (M,) and ranked (M, L) must agree, got {answered.shape} and "
            f"{lists.shape}"
        )
    if pos.ndim != 2 or pos.shape[1] not in (2, 3):
        raise ValueError(f"positions must be (N, 3), got {pos.shape}")
    lookup = np.full(len(pos), -1, dtype=np.int64)
    lookup[answered] = np.arange(len(answered))
    bad = (lists >= 0) & (lists >= (answered - window_frames)[:, None])
    if bad.any():
        row, col = np.argwhere(bad)[0]
        raise ValueError(
            f"query {answered[row]}: ranked place {lists[row, col]} is not in its database "
            f"[0, {answered[row] - window_frames})"
        )

    def retrieve(
        rows: npt.NDArray[np.int64], in_database: npt.NDArray[np.bool_], k: int
    ) -> npt.NDArray[np.int64]:
        at = lookup[rows]
        if (at < 0).any():
            raise ValueError(f"query {rows[at < 0][0]} counts but the method did not answer it")
        out = np.full((len(rows), k), -1, dtype=np.int64)
        width = min(k, lists.shape[1])
        out[:, :width] = lists[at, :width]
        return out

    return _evaluate(
        retrieve,
        pos,
        segments,
        queries,
        window_frames=window_frames,
        radius_m=radius_m,
        top_k=top_k,
        use_segments=use_segments,
    )


def _evaluate(
    retrieve: Retrieve,
    pos: npt.NDArray[np.float64],
    segments: npt.ArrayLike | None,
    queries: EvalGroundTruth | npt.ArrayLike,
    *,
    window_frames: int,
    radius_m: float,
    top_k: int,
    use_segments: bool,
) -> RetrievalResult:
    """The protocol's counting rules around one ranking function (-1 in a list = no place)."""
    count = len(pos)
    if segments is None:
        seg = np.zeros(count, dtype=np.int64)
    else:
        seg = np.asarray(segments).astype(np.int64)
        if seg.shape != (count,):
            raise ValueError(f"segments must have shape ({count},), got {seg.shape}")
    if window_frames < 0:
        raise ValueError(f"window_frames must be >= 0, got {window_frames}")
    if not (np.isfinite(radius_m) and radius_m > 0):
        raise ValueError(f"radius_m must be finite and > 0, got {radius_m}")
    if top_k < 1:
        raise ValueError(f"top_k must be >= 1, got {top_k}")
    if not np.isfinite(pos).all():
        raise ValueError("descriptors and positions must be finite (NaN/inf found)")
    match_seg = seg if use_segments else np.zeros(count, dtype=np.int64)
    query_idx = _query_indices(queries, count)
    planar = pos[:, :2]
    k_1pct = one_percent_k(count)
    k_authors = authors_one_percent_k(count)
    k_rank = ranking_depth(count, top_k)
    # Rank of each counted query's first true positive in its retrieval list (k_rank = miss).
    first_hit: list[npt.NDArray[np.int64]] = []
    counted_queries: list[npt.NDArray[np.int64]] = []
    top1: list[npt.NDArray[np.int64]] = []
    skipped = 0
    columns = np.arange(count)
    for start in range(0, len(query_idx), _CHUNK_QUERIES):
        chunk = query_idx[start : start + _CHUNK_QUERIES]
        in_database = columns[None, :] < (chunk - window_frames)[:, None]
        diff = planar[chunk][:, None, :] - planar[None, :, :]
        geo = np.where(in_database, np.sqrt(np.einsum("ijk,ijk->ij", diff, diff)), np.inf)
        nearest = geo.min(axis=1)
        keep = in_database.any(axis=1)
        if use_segments:
            # Authors' skip rule: none of the K geographically nearest database scans (any
            # segment) shares the query's segment -> drop the query (ties counted in its favour).
            same = match_seg[None, :] == match_seg[chunk][:, None]
            nearest_same = np.where(same, geo, np.inf).min(axis=1)
            closer = (geo < nearest_same[:, None]).sum(axis=1)
            keep &= np.isfinite(nearest_same) & (closer < k_authors)
        skipped += int((~keep).sum())
        counted = keep & (nearest <= radius_m)
        if not counted.any():
            continue
        rows = chunk[counted]
        retrieved = retrieve(rows, in_database[counted], k_rank)
        found = retrieved >= 0
        safe = np.where(found, retrieved, 0)
        row_geo = np.where(found, np.take_along_axis(geo[counted], safe, axis=1), np.inf)
        is_true = (row_geo <= radius_m) & (match_seg[safe] == match_seg[rows][:, None])
        hit_any = is_true.any(axis=1)
        first_hit.append(np.where(hit_any, is_true.argmax(axis=1), k_rank).astype(np.int64))
        counted_queries.append(rows)
        top1.append(retrieved[:, 0])
    hits = np.concatenate(first_hit) if first_hit else np.zeros(0, dtype=np.int64)
    counted_idx = np.concatenate(counted_queries) if counted_queries else np.zeros(0, np.int64)
    top1_idx = np.concatenate(top1) if top1 else np.zeros(0, dtype=np.int64)
    num_counted = len(hits)

    def recall_at(k: int) -> float:
        return float((hits < k).sum() / num_counted) if num_counted else 0.0

    per_segment: dict[int, float] = {}
    segment_counts: dict[int, int] = {}
    for label in np.unique(seg[counted_idx]):
        members = seg[counted_idx] == label
        per_segment[int(label)] = float((hits[members] < 1).mean())
        segment_counts[int(label)] = int(members.sum())
    if num_counted == 0:
        logger.warning("no query counts: no database scan within %.1f m of any query", radius_m)
    logger.debug(
        "evaluated %d queries: %d counted, %d skipped", len(query_idx), num_counted, skipped
    )
    return RetrievalResult(
        recall_at_1=recall_at(1),
        recall_at_1pct=recall_at(k_1pct),
        recall_at_1pct_k=k_1pct,
        recall_at_authors_1pct=recall_at(k_authors),
        authors_1pct_k=k_authors,
        recall_curve=np.asarray([recall_at(k) for k in range(1, top_k + 1)], dtype=np.float64),
        per_segment_recall_at_1=per_segment,
        segment_counts=segment_counts,
        num_queries=len(query_idx),
        num_counted=num_counted,
        num_skipped=skipped,
        query_indices=counted_idx,
        top1_indices=top1_idx,
        top1_is_true=hits == 0,
        num_scans=count,
        radius_m=float(radius_m),
        window_frames=int(window_frames),
        top_k=int(top_k),
        use_segments=bool(use_segments),
    )
