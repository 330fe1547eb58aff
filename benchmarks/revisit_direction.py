"""Recall@1 split by the direction of the revisit, for sequences whose sensor headings are known.

A forward-looking sensor (a Livox Mid-70 sees about 70 degrees ahead) cannot recognise a place
it saw before only while driving the other way: the two scans share no view. So beside the
standard protocol, each counted query is put in one of two groups by its true revisits
(database scans within the radius and, with segments, in the query's segment):

- **same direction**: at least one revisit with a heading within ``max_turn_deg`` (90) of the
  query's;
- **opposite only**: revisits exist, but all of them were driven the other way.

Recall@1 of each group uses the standard rule for the top-1 (within the radius and in the
segment, whatever its heading). Queries counted by the protocol that have no revisit in their
segment belong to neither group.

Headings come from the synthetic generator: ``synth_info.json`` holds the field's config, and
re-planning it gives the same trajectory (checked against the sequence's positions). The
sequence files keep positions only, and the direction of motion is no heading here: the robot
sometimes reverses out of a row with its sensor still facing in.
"""

from __future__ import annotations

import json
import logging
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["MAX_TURN_DEG", "direction_split", "sequence_headings"]

logger = logging.getLogger(__name__)

MAX_TURN_DEG = 90.0
#: Re-planned positions must lie this close to the stored ones (these carry 0.02 m noise).
_MATCH_TOLERANCE_M = 0.25


def sequence_headings(sequence: Any) -> npt.NDArray[np.float64] | None:
    """Sensor heading per scan in radians, or ``None`` when the sequence does not give them.

    ``sequence`` is a ``pnpgap.training.sequences.SequenceData``; only synthetic sequences
    (their ``synth_info.json`` config re-planned) have headings here.
    """
    info_path = sequence.root / "synth_info.json"
    if not info_path.is_file():
        return None
    from pnpgap.training.synth.generate import SynthConfig, plan_field

    try:
        config = SynthConfig(**json.loads(info_path.read_text())["config"])
        trajectory = plan_field(config).trajectory
    except (KeyError, TypeError, ValueError, OSError) as err:
        logger.warning("%s: no headings (%s)", info_path, err)
        return None
    positions = np.asarray(sequence.positions, dtype=np.float64)
    if trajectory.xy.shape != (len(positions), 2):
        logger.warning("%s: re-planned trajectory has another length", info_path)
        return None
    gap = float(np.abs(trajectory.xy - positions[:, :2]).max()) if len(positions) else 0.0
    if gap > _MATCH_TOLERANCE_M:
        logger.warning("%s: re-planned trajectory is %.2f m off the positions", info_path, gap)
        return None
    return np.asarray(trajectory.yaw, dtype=np.float64)


def direction_split(
    query_indices: npt.ArrayLike,
    top1_is_true: npt.ArrayLike,
    positions: npt.ArrayLike,
    segments: npt.ArrayLike | None,
    headings: npt.ArrayLike,
    *,
    window_frames: int,
    radius_m: float = 10.0,
    use_segments: bool = True,
    max_turn_deg: float = MAX_TURN_DEG,
) -> dict[str, float | int]:
    """Recall@1 of the counted queries with a same-direction revisit and of the opposite-only ones.

    Args:
        query_indices, top1_is_true: the protocol's counted queries and whether each top-1
            is a true positive (``RetrievalResult.query_indices`` / ``top1_is_true``).
        positions: (N, 2+) scan positions (planar distance, as the protocol).
        segments: (N,) labels, or ``None``. headings: (N,) sensor headings in radians.
        window_frames, radius_m, use_segments: the protocol's settings.
        max_turn_deg: largest heading difference of a "same direction" revisit.

    Returns:
        ``recall_at_1_same``, ``num_same``, ``recall_at_1_opposite``, ``num_opposite``
        (recalls are fractions; NaN for an empty group).
    """
    queries = np.asarray(query_indices, dtype=np.int64)
    hits = np.asarray(top1_is_true, dtype=bool)
    planar = np.asarray(positions, dtype=np.float64)[:, :2]
    yaw = np.asarray(headings, dtype=np.float64)
    labels = (
        np.zeros(len(planar), dtype=np.int64)
        if segments is None or not use_segments
        else np.asarray(segments, dtype=np.int64)
    )
    if queries.shape != hits.shape or yaw.shape != (len(planar),):
        raise ValueError(
            f"query_indices {queries.shape}, top1_is_true {hits.shape} and headings "
            f"{yaw.shape} must agree with {len(planar)} positions"
        )
    limit = np.deg2rad(max_turn_deg)
    same = np.zeros(len(queries), dtype=bool)
    opposite = np.zeros(len(queries), dtype=bool)
    for i, query in enumerate(queries):
        database = slice(0, max(int(query) - window_frames, 0))
        near = np.linalg.norm(planar[database] - planar[query], axis=1) <= radius_m
        near &= labels[database] == labels[query]
        if not near.any():
            continue
        turn = np.abs((yaw[database][near] - yaw[query] + np.pi) % (2 * np.pi) - np.pi)
        same[i] = bool((turn <= limit).any())
        opposite[i] = not same[i]

    def recall(group: npt.NDArray[np.bool_]) -> float:
        return float(hits[group].mean()) if group.any() else float("nan")

    return {
        "recall_at_1_same": recall(same),
        "num_same": int(same.sum()),
        "recall_at_1_opposite": recall(opposite),
        "num_opposite": int(opposite.sum()),
    }
