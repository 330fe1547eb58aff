"""Loop-closure precision-recall over every scan of a sequence (numpy).

The recall protocol (:mod:`.protocol`) only asks scans that revisit a place. A robot asks every
scan, and acting on a wrong answer where no revisit exists is what corrupts a map. So here each
scan q whose database [0, q - W) is not empty is a query; its top-1 answer is *accepted* when
its score reaches a threshold, and with the threshold swept over every score:

- true positive: accepted, and the top-1 lies within ``radius_m`` (<=, planar) and, with
  ``use_segments``, in the query's segment (label >= 0);
- false positive: accepted otherwise, including every accepted scan with no true revisit;
- recall = true positives / scans that have a true revisit in their database.

Scores are "higher = more likely the same place" (cosine similarity, 1 - Scan Context
distance, an inlier count); any monotone score works since only its order matters.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = [
    "PRECISION_LEVELS",
    "PrecisionRecall",
    "Top1Matches",
    "descriptor_top1",
    "every_scan_queries",
    "label_top1",
    "precision_recall",
]

#: Precisions at which the recall is reported (recall at 95, 99 and 100 % precision).
PRECISION_LEVELS = (0.95, 0.99, 1.0)
_CHUNK_QUERIES = 256


def every_scan_queries(num_scans: int, window_frames: int) -> npt.NDArray[np.int64]:
    """Every scan whose database [0, q - W) holds at least one scan: q = W + 1 .. N - 1."""
    if num_scans < 0 or window_frames < 0:
        raise ValueError(
            f"num_scans and window_frames must be >= 0, got {num_scans}, {window_frames}"
        )
    return np.arange(window_frames + 1, num_scans, dtype=np.int64)


@dataclass(frozen=True)
class Top1Matches:
    """The top-1 answer of each query scan, its score and its ground-truth labels.

    Attributes:
        query_indices: (Q,) query scan indices.
        top1_indices: (Q,) the top-1 database scan, -1 when the method returned nothing.
        scores: (Q,) the top-1 score (higher = more likely a revisit); -inf for nothing.
        is_true: (Q,) the top-1 is a true revisit (radius and segment rule).
        has_revisit: (Q,) the query's database holds a true revisit.
    """

    query_indices: npt.NDArray[np.int64]
    top1_indices: npt.NDArray[np.int64]
    scores: npt.NDArray[np.float64]
    is_true: npt.NDArray[np.bool_]
    has_revisit: npt.NDArray[np.bool_]

    def __post_init__(self) -> None:
        arrays = (self.top1_indices, self.scores, self.is_true, self.has_revisit)
        if any(a.shape != self.query_indices.shape for a in arrays) or self.query_indices.ndim != 1:
            raise ValueError(
                "query_indices, top1_indices, scores, is_true and has_revisit must be (Q,) "
                f"arrays of one length, got {[a.shape for a in (self.query_indices, *arrays)]}"
            )
        if (self.is_true & ~self.has_revisit).any():
            raise ValueError("a true top-1 needs a true revisit: is_true implies has_revisit")

    def split_scores(self) -> dict[str, npt.NDArray[np.float64]]:
        """Top-1 scores of true matches, false matches where a revisit existed, and no-revisit
        scans (whose every accepted answer is false); scans without an answer are left out."""
        answered = self.top1_indices >= 0
        return {
            "true": self.scores[answered & self.is_true],
            "false (revisit existed)": self.scores[answered & ~self.is_true & self.has_revisit],
            "false (no revisit)": self.scores[answered & ~self.has_revisit],
        }


def _planar_segments(
    positions: npt.ArrayLike, segments: npt.ArrayLike | None
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int64]]:
    pos = np.asarray(positions, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] not in (2, 3) or not np.isfinite(pos).all():
        raise ValueError(f"positions must be finite (N, 2) or (N, 3), got {pos.shape}")
    if segments is None:
        return pos[:, :2], np.zeros(len(pos), dtype=np.int64)
    seg = np.asarray(segments).astype(np.int64)
    if seg.shape != (len(pos),):
        raise ValueError(f"segments must have shape ({len(pos)},), got {seg.shape}")
    return pos[:, :2], seg


def label_top1(
    positions: npt.ArrayLike,
    segments: npt.ArrayLike | None,
    query_indices: npt.ArrayLike,
    top1_indices: npt.ArrayLike,
    scores: npt.ArrayLike,
    *,
    window_frames: int,
    radius_m: float = 10.0,
    use_segments: bool = True,
) -> Top1Matches:
    """Label each query's top-1 answer as true/false and say whether a true revisit existed.

    Args:
        positions: (N, 3) scan positions in metres (z ignored).
        segments: (N,) labels or ``None`` (one segment).
        query_indices: (Q,) query scans.
        top1_indices: (Q,) each query's top-1 database scan, -1 for no answer; it must lie in
            the query's database [0, q - W).
        scores: (Q,) each top-1's score, higher = more likely a revisit.
        window_frames: W.
        radius_m: true-positive radius (<=).
        use_segments: a true revisit must also share the query's segment label (>= 0).

    Raises:
        ValueError: shapes disagree or a top-1 lies outside its query's database.
    """
    planar, seg = _planar_segments(positions, segments)
    queries = np.asarray(query_indices, dtype=np.int64)
    top1 = np.asarray(top1_indices, dtype=np.int64)
    score = np.asarray(scores, dtype=np.float64)
    if queries.ndim != 1 or top1.shape != queries.shape or score.shape != queries.shape:
        raise ValueError(
            f"query_indices, top1_indices and scores must be (Q,) alike, got "
            f"{queries.shape}, {top1.shape}, {score.shape}"
        )
    if len(queries) and (queries.min() < 0 or queries.max() >= len(planar)):
        raise ValueError(f"query indices must lie in [0, {len(planar)})")
    answered = top1 >= 0
    outside = answered & (top1 >= queries - window_frames)
    if outside.any():
        bad = int(np.flatnonzero(outside)[0])
        raise ValueError(
            f"query {queries[bad]}: top-1 {top1[bad]} is not in its database "
            f"[0, {queries[bad] - window_frames})"
        )
    score = np.where(answered, score, -np.inf)
    if np.isnan(score).any():
        raise ValueError("scores must not be NaN")
    match_seg = seg if use_segments else np.zeros_like(seg)
    valid_label = seg >= 0 if use_segments else np.ones(len(seg), dtype=bool)
    safe_top1 = np.where(answered, top1, 0)
    distance = np.linalg.norm(planar[queries] - planar[safe_top1], axis=1)
    is_true = (
        answered
        & (distance <= radius_m)
        & (match_seg[safe_top1] == match_seg[queries])
        & valid_label[queries]
    )
    has_revisit = np.zeros(len(queries), dtype=bool)
    columns = np.arange(len(planar))
    for start in range(0, len(queries), _CHUNK_QUERIES):
        chunk = queries[start : start + _CHUNK_QUERIES]
        in_database = columns[None, :] < (chunk - window_frames)[:, None]
        diff = planar[chunk][:, None, :] - planar[None, :, :]
        near = np.einsum("ijk,ijk->ij", diff, diff) <= radius_m**2
        same = match_seg[None, :] == match_seg[chunk][:, None]
        has_revisit[start : start + len(chunk)] = (in_database & near & same).any(axis=1) & (
            valid_label[chunk]
        )
    return Top1Matches(
        query_indices=queries,
        top1_indices=top1,
        scores=score,
        is_true=is_true,
        has_revisit=has_revisit,
    )


def descriptor_top1(
    descriptors: npt.ArrayLike, query_indices: npt.ArrayLike, *, window_frames: int
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]:
    """Exhaustive inner-product top-1 of each query over its database [0, q - W).

    Returns:
        (Q,) top-1 indices (-1 when the database is empty) and (Q,) their similarities.
    """
    desc = np.asarray(descriptors, dtype=np.float64)
    queries = np.asarray(query_indices, dtype=np.int64)
    if desc.ndim != 2:
        raise ValueError(f"descriptors must be (N, D), got {desc.shape}")
    top1 = np.full(len(queries), -1, dtype=np.int64)
    best = np.full(len(queries), -np.inf)
    columns = np.arange(len(desc))
    for start in range(0, len(queries), _CHUNK_QUERIES):
        chunk = queries[start : start + _CHUNK_QUERIES]
        in_database = columns[None, :] < (chunk - window_frames)[:, None]
        similarity = np.where(in_database, desc[chunk] @ desc.T, -np.inf)
        # argmax takes the lowest index among equal similarities, like the protocol's ordering.
        arg = similarity.argmax(axis=1)
        value = similarity[np.arange(len(chunk)), arg]
        found = in_database.any(axis=1)
        top1[start : start + len(chunk)] = np.where(found, arg, -1)
        best[start : start + len(chunk)] = np.where(found, value, -np.inf)
    return top1, best


@dataclass(frozen=True)
class PrecisionRecall:
    """The precision-recall curve of one method on one sequence, and its summary numbers.

    Attributes:
        thresholds: (T,) distinct accepted scores, descending (accept score >= threshold).
        precision: (T,) precision at each threshold.
        recall: (T,) recall at each threshold (non-decreasing).
        f1_max: the largest F1 over thresholds (0 when no true positive exists).
        f1_max_threshold: the threshold giving ``f1_max`` (nan when none).
        recall_at_precision: precision level -> the largest recall whose precision reaches it
            (0 when none does); levels are :data:`PRECISION_LEVELS`.
        threshold_at_precision: precision level -> the threshold giving that recall (nan: none).
        num_queries: scans asked (database not empty).
        num_positives: of them, scans with a true revisit.
        num_true_top1: scans whose top-1 is a true revisit (recall at threshold -inf).
    """

    thresholds: npt.NDArray[np.float64]
    precision: npt.NDArray[np.float64]
    recall: npt.NDArray[np.float64]
    f1_max: float
    f1_max_threshold: float
    recall_at_precision: dict[float, float]
    threshold_at_precision: dict[float, float]
    num_queries: int
    num_positives: int
    num_true_top1: int

    def to_dict(self, *, include_curve: bool = True) -> dict[str, Any]:
        """JSON-ready dict; ``include_curve`` adds the thresholds, precision and recall arrays."""
        values: dict[str, Any] = {
            "f1_max": float(self.f1_max),
            "f1_max_threshold": _json_float(self.f1_max_threshold),
            "recall_at_precision": {
                f"{level:g}": float(v) for level, v in self.recall_at_precision.items()
            },
            "threshold_at_precision": {
                f"{level:g}": _json_float(v) for level, v in self.threshold_at_precision.items()
            },
            "num_queries": int(self.num_queries),
            "num_positives": int(self.num_positives),
            "num_true_top1": int(self.num_true_top1),
        }
        if include_curve:
            values["thresholds"] = [_json_float(v) for v in self.thresholds]
            values["precision"] = [float(v) for v in self.precision]
            values["recall"] = [float(v) for v in self.recall]
        return values


def _json_float(value: float) -> float | None:
    """JSON has no nan/inf: those become null."""
    return float(value) if np.isfinite(value) else None


def precision_recall(matches: Top1Matches) -> PrecisionRecall:
    """Sweep the acceptance threshold over every top-1 score and summarise the curve.

    Equal scores are accepted together (one threshold each), so ties cannot flatter a method.
    Scans without an answer (score -inf) are never accepted.

    Args:
        matches: every query scan's labelled top-1 (:func:`label_top1`).

    Returns:
        PrecisionRecall.
    """
    answered = np.isfinite(matches.scores)
    scores = matches.scores[answered]
    correct = matches.is_true[answered]
    positives = int(matches.has_revisit.sum())
    order = np.argsort(-scores, kind="stable")
    scores, correct = scores[order], correct[order]
    # The last position of each run of equal scores closes that threshold's accepted set.
    last = np.flatnonzero(np.append(scores[1:] != scores[:-1], True)) if len(scores) else order
    tp = np.cumsum(correct)[last].astype(np.float64)
    accepted = (last + 1).astype(np.float64)
    thresholds = scores[last].astype(np.float64)
    precision = tp / np.maximum(accepted, 1.0)
    recall = tp / positives if positives else np.zeros_like(tp)
    with np.errstate(invalid="ignore", divide="ignore"):
        f1 = np.where(tp > 0, 2 * precision * recall / (precision + recall), 0.0)
    if len(f1) and f1.max() > 0:
        best = int(f1.argmax())
        f1_max, f1_threshold = float(f1[best]), float(thresholds[best])
    else:
        f1_max, f1_threshold = 0.0, float("nan")
    at_precision: dict[float, float] = {}
    threshold_at: dict[float, float] = {}
    for level in PRECISION_LEVELS:
        # A tiny tolerance so 19/20 counts as 95 % despite float rounding.
        reach = (precision >= level - 1e-12) & (tp > 0)
        if reach.any():
            index = int(np.flatnonzero(reach)[recall[reach].argmax()])
            at_precision[level], threshold_at[level] = (
                float(recall[index]),
                float(thresholds[index]),
            )
        else:
            at_precision[level], threshold_at[level] = 0.0, float("nan")
    return PrecisionRecall(
        thresholds=thresholds,
        precision=precision,
        recall=recall,
        f1_max=f1_max,
        f1_max_threshold=f1_threshold,
        recall_at_precision=at_precision,
        threshold_at_precision=threshold_at,
        num_queries=len(matches.query_indices),
        num_positives=positives,
        num_true_top1=int(matches.is_true.sum()),
    )
