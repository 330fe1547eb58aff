"""Training-tuple mining and evaluation-query selection from poses and segment labels.

Rules follow the paper's Sec. III-C (B1) as the authors' code implements it: a positive lies
within ``positive_radius_m`` of the anchor, in the same segment, and outside the last
``roi_frames`` frames before the anchor (the code's reading of "not the immediately previous
scan"); anchors are at least ``anchor_spacing_m`` apart. Numpy only: the
pairwise distances are computed in row chunks, which is fast enough for sequences of ~10k scans.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator

import numpy as np
import numpy.typing as npt
from pnpgap.training.ground_truth import EvalGroundTruth, TrainingTuples

__all__ = [
    "NEGATIVE_RULES",
    "NEGATIVE_SAMPLINGS",
    "is_negative_matrix",
    "mine_training_tuples",
    "select_eval_queries",
    "spaced_candidates",
]

logger = logging.getLogger(__name__)

NEGATIVE_RULES = ("paper", "authors")
NEGATIVE_SAMPLINGS = ("random", "authors")
_CHUNK_ROWS = 128


def _check_inputs(
    positions: npt.ArrayLike, segments: npt.ArrayLike | None
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int64]]:
    """Validate poses and labels once; ``segments=None`` means one segment for all scans."""
    pos = np.asarray(positions, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] not in (2, 3):
        raise ValueError(f"positions must have shape (N, 3) or (N, 2), got {pos.shape}")
    if not np.isfinite(pos).all():
        raise ValueError("positions contain NaN or inf")
    if segments is None:
        return pos, np.zeros(len(pos), dtype=np.int64)
    seg = np.asarray(segments)
    if seg.dtype.kind == "f":
        if not np.all(np.isfinite(seg)) or not np.all(seg == np.round(seg)):
            raise ValueError("segments must hold integer labels (-1 = outside all segments)")
    elif seg.dtype.kind not in "iu":
        raise ValueError(f"segments must be integer labels, got dtype {seg.dtype}")
    seg = seg.astype(np.int64)
    if seg.shape != (len(pos),):
        raise ValueError(f"segments must have shape ({len(pos)},) like positions, got {seg.shape}")
    return pos, seg


def _check_positive(name: str, value: float, *, allow_zero: bool = False) -> None:
    if not np.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be finite and {bound}, got {value}")


def _distance_rows(
    positions: npt.NDArray[np.float64], rows: npt.NDArray[np.int64]
) -> Iterator[tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]]:
    """Yield (row indices, (len, N) Euclidean distances to all scans) in memory-bounded chunks."""
    for start in range(0, len(rows), _CHUNK_ROWS):
        chunk = rows[start : start + _CHUNK_ROWS]
        diff = positions[chunk][:, None, :] - positions[None, :, :]
        yield chunk, np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))


def spaced_candidates(
    positions: npt.ArrayLike, candidates: npt.ArrayLike, spacing_m: float
) -> npt.NDArray[np.int64]:
    """Keep candidates at least ``spacing_m`` from the previous kept one (authors' "ar0.5m").

    The reference pose moves to every candidate that passes, even if that candidate is later
    rejected for lack of a positive (as in the authors' generator). ``spacing_m=0`` keeps all.
    """
    pos = np.asarray(positions, dtype=np.float64)
    order = np.asarray(candidates, dtype=np.int64)
    if spacing_m <= 0:
        return order
    kept: list[int] = []
    reference: npt.NDArray[np.float64] | None = None
    for index in order:
        if reference is not None and np.linalg.norm(pos[index] - reference) < spacing_m:
            continue
        kept.append(int(index))
        reference = pos[index]
    return np.asarray(kept, dtype=np.int64)


def _negative_mask(
    distances: npt.NDArray[np.float64],
    anchor_segments: npt.NDArray[np.int64],
    candidate_segments: npt.NDArray[np.int64],
    *,
    positive_radius_m: float,
    negative_radius_m: float,
    negative_rule: str,
) -> npt.NDArray[np.bool_]:
    """(A, C) validity of each candidate as a negative of each anchor, from their distances."""
    other_segment = anchor_segments[:, None] != candidate_segments[None, :]
    if negative_rule == "paper":
        # Not the paper's "every pair that is not a positive": a same-segment scan between the
        # two radii (2 to 10 m) is neither positive nor negative (it shows much of the same
        # place), and no scan within the positive radius is a negative, even in another
        # segment (a row border). Negatives: same segment beyond negative_radius_m, or another
        # segment beyond positive_radius_m.
        mask: npt.NDArray[np.bool_] = ((distances > negative_radius_m) | other_segment) & (
            distances > positive_radius_m
        )
        return mask
    if negative_rule == "authors":
        strict: npt.NDArray[np.bool_] = (distances >= negative_radius_m) & other_segment
        return strict
    raise ValueError(f"unknown negative_rule {negative_rule!r}; choose one of {NEGATIVE_RULES}")


def is_negative_matrix(
    positions: npt.ArrayLike,
    segments: npt.ArrayLike | None,
    anchors: npt.ArrayLike,
    candidates: npt.ArrayLike,
    *,
    positive_radius_m: float = 2.0,
    negative_radius_m: float = 10.0,
    negative_rule: str = "paper",
) -> npt.NDArray[np.bool_]:
    """Whether each candidate scan is a valid negative for each anchor.

    A trainer that shares the negatives of all tuples in a batch uses this to mask out in-batch
    scans that would be positives (or near-positives) of another tuple's anchor.

    Args:
        positions: (N, 3) scan positions in metres.
        segments: (N,) integer segment labels (-1 = outside), or ``None`` for one segment.
        anchors: (A,) scan indices.
        candidates: (C,) scan indices.
        positive_radius_m: no scan closer than this is ever a negative (``"paper"`` rule).
        negative_radius_m: scans farther than this are negatives.
        negative_rule: ``"paper"`` (farther than ``negative_radius_m``, or in another segment
            and farther than ``positive_radius_m``: same-segment scans in between are left
            out) or ``"authors"`` (at least ``negative_radius_m`` away AND another segment).

    Returns:
        (A, C) bool; an anchor is never its own negative.
    """
    pos, seg = _check_inputs(positions, segments)
    anchor_idx = np.asarray(anchors, dtype=np.int64).reshape(-1)
    cand_idx = np.asarray(candidates, dtype=np.int64).reshape(-1)
    for name, idx in (("anchors", anchor_idx), ("candidates", cand_idx)):
        if idx.size and (idx.min() < 0 or idx.max() >= len(pos)):
            raise ValueError(f"{name} must be scan indices in [0, {len(pos)}), got {idx}")
    diff = pos[anchor_idx][:, None, :] - pos[cand_idx][None, :, :]
    distances = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))
    mask = _negative_mask(
        distances,
        seg[anchor_idx],
        seg[cand_idx],
        positive_radius_m=positive_radius_m,
        negative_radius_m=negative_radius_m,
        negative_rule=negative_rule,
    )
    mask &= anchor_idx[:, None] != cand_idx[None, :]
    return mask


def _pick_negatives(
    valid: npt.NDArray[np.int64],
    distances: npt.NDArray[np.float64],
    num_negatives: int,
    sampling: str,
    rng: np.random.Generator,
) -> npt.NDArray[np.int64]:
    """Choose ``num_negatives`` of the valid scans; cycles through them when too few exist."""
    if sampling == "random":
        if len(valid) >= num_negatives:
            return np.sort(rng.choice(valid, size=num_negatives, replace=False))
        return np.resize(rng.permutation(valid), num_negatives)
    # Authors: nearest first, evenly strided. We stride by i * count // m so exactly m distinct
    # scans are kept (their round(count / m) step can keep fewer than m).
    ordered = valid[np.argsort(distances[valid], kind="stable")]
    if len(ordered) >= num_negatives:
        return ordered[np.arange(num_negatives) * len(ordered) // num_negatives]
    return np.resize(ordered, num_negatives)


def mine_training_tuples(
    positions: npt.ArrayLike,
    segments: npt.ArrayLike | None,
    *,
    positive_radius_m: float = 2.0,
    negative_radius_m: float = 10.0,
    roi_frames: int = 100,
    anchor_spacing_m: float = 0.5,
    num_negatives: int = 20,
    warmup_frames: int = 0,
    negative_rule: str = "paper",
    negative_sampling: str = "random",
    seed: int = 0,
) -> TrainingTuples:
    """Mine (anchor, closest positive, m negatives) tuples from one sequence.

    Args:
        positions: (N, 3) scan positions in metres (full 3-D distance, as the authors).
        segments: (N,) integer segment labels, -1 outside all segments; ``None`` = one segment.
        positive_radius_m: a positive is at most this far from the anchor (paper's r_th = 2 m).
        negative_radius_m: negatives are farther than this (10 m).
        roi_frames: a positive is never among the last ``roi_frames`` frames before the anchor
            (j < i - roi_frames), so it comes from another pass (authors: 100).
        anchor_spacing_m: consecutive anchor candidates at least this far apart (0.5 m).
        num_negatives: negatives per tuple (m = 20); cycled when fewer valid scans exist.
        warmup_frames: the first frames are never anchors (authors' ``warmupitrs``).
        negative_rule: ``"paper"`` or ``"authors"``, see :func:`is_negative_matrix`.
        negative_sampling: ``"random"`` (paper: m random negatives, seeded) or ``"authors"``
            (sorted by distance, evenly strided; deterministic without a seed).
        seed: seed of the negative sampling.

    Returns:
        TrainingTuples with anchors in increasing order; anchors without any valid negative are
        dropped (logged). Deterministic for a given seed.

    Raises:
        ValueError: on malformed inputs or an unknown rule.
    """
    pos, seg = _check_inputs(positions, segments)
    _check_positive("positive_radius_m", positive_radius_m)
    _check_positive("negative_radius_m", negative_radius_m)
    _check_positive("anchor_spacing_m", anchor_spacing_m, allow_zero=True)
    if roi_frames < 0 or warmup_frames < 0:
        raise ValueError(f"roi_frames/warmup_frames must be >= 0, got {roi_frames}/{warmup_frames}")
    if num_negatives < 1:
        raise ValueError(f"num_negatives must be >= 1, got {num_negatives}")
    if negative_rule not in NEGATIVE_RULES:
        raise ValueError(f"unknown negative_rule {negative_rule!r}; choose one of {NEGATIVE_RULES}")
    if negative_sampling not in NEGATIVE_SAMPLINGS:
        raise ValueError(
            f"unknown negative_sampling {negative_sampling!r}; choose one of {NEGATIVE_SAMPLINGS}"
        )
    count = len(pos)
    rng = np.random.default_rng(seed)
    candidates = spaced_candidates(pos, np.arange(warmup_frames, count), anchor_spacing_m)
    candidates = candidates[seg[candidates] >= 0]
    anchors: list[int] = []
    positives: list[int] = []
    negatives: list[npt.NDArray[np.int64]] = []
    frame = np.arange(count)
    dropped = 0
    for rows, distances in _distance_rows(pos, candidates):
        for anchor, dist in zip(rows, distances, strict=True):
            eligible = (
                (frame < anchor - roi_frames) & (dist <= positive_radius_m) & (seg == seg[anchor])
            )
            if not eligible.any():
                continue
            past = np.flatnonzero(eligible)
            positive = int(past[np.argmin(dist[past])])
            mask = _negative_mask(
                dist[None, :],
                seg[anchor : anchor + 1],
                seg,
                positive_radius_m=positive_radius_m,
                negative_radius_m=negative_radius_m,
                negative_rule=negative_rule,
            )[0]
            mask[anchor] = False
            valid = np.flatnonzero(mask)
            if len(valid) == 0:
                dropped += 1
                continue
            anchors.append(int(anchor))
            positives.append(positive)
            negatives.append(_pick_negatives(valid, dist, num_negatives, negative_sampling, rng))
    if dropped:
        logger.warning("dropped %d anchors that have no valid negative", dropped)
    logger.debug("mined %d tuples from %d scans", len(anchors), count)
    return TrainingTuples(
        anchors=np.asarray(anchors, dtype=np.int64),
        positives=np.asarray(positives, dtype=np.int64).reshape(-1, 1),
        negatives=(
            np.stack(negatives).astype(np.int64)
            if negatives
            else np.zeros((0, num_negatives), dtype=np.int64)
        ),
    )


def select_eval_queries(
    positions: npt.ArrayLike,
    segments: npt.ArrayLike | None,
    *,
    radius_m: float = 10.0,
    window_frames: int = 600,
    anchor_spacing_m: float = 0.0,
    use_segments: bool = True,
) -> EvalGroundTruth:
    """Queries for the evaluation protocol: scans that revisit an earlier place.

    A scan i is a query when some scan j < i - window_frames (the protocol's database
    [0, i - W)) lies within ``radius_m`` (<=) and, with ``use_segments``, has the same label.
    Distances are planar (z ignored) like the evaluation protocol itself. With ``use_segments``
    scans labelled -1 are never queries (they lie outside every row/headland).

    Args:
        positions: (N, 3) scan positions in metres.
        segments: (N,) integer labels or ``None`` (KITTI: no segments).
        radius_m: revisit radius (10 m in the paper).
        window_frames: most recent frames excluded from the database (authors: 600).
        anchor_spacing_m: optional spacing between queries (authors' generator: 0.5 m).
        use_segments: require the same segment label.

    Returns:
        EvalGroundTruth: queries in increasing order, each with its revisits sorted by distance.
    """
    pos, seg = _check_inputs(positions, segments)
    _check_positive("radius_m", radius_m)
    _check_positive("anchor_spacing_m", anchor_spacing_m, allow_zero=True)
    if window_frames < 0:
        raise ValueError(f"window_frames must be >= 0, got {window_frames}")
    planar = pos.copy()
    if planar.shape[1] == 3:
        planar[:, 2] = 0.0
    count = len(planar)
    candidates = spaced_candidates(planar, np.arange(window_frames + 1, count), anchor_spacing_m)
    if use_segments:
        candidates = candidates[seg[candidates] >= 0]
    frame = np.arange(count)
    anchors: list[int] = []
    revisits: list[npt.NDArray[np.int64]] = []
    for rows, distances in _distance_rows(planar, candidates):
        for query, dist in zip(rows, distances, strict=True):
            eligible = (frame < query - window_frames) & (dist <= radius_m)
            if use_segments:
                eligible &= seg == seg[query]
            found = np.flatnonzero(eligible)
            if len(found) == 0:
                continue
            anchors.append(int(query))
            revisits.append(found[np.argsort(dist[found], kind="stable")].astype(np.int64))
    return EvalGroundTruth(anchors=np.asarray(anchors, dtype=np.int64), positives=tuple(revisits))
