"""Precision-recall over every scan, pinned on hand-made cases where each number is worked out."""

from __future__ import annotations

import json

import numpy as np
import pytest
from pnpgap.training.evaluation.precision_recall import (
    Top1Matches,
    descriptor_top1,
    every_scan_queries,
    label_top1,
    precision_recall,
)


def _matches() -> Top1Matches:
    """Seven query scans, scored by hand (T = true top-1, F = false):

    score  0.9 T | 0.8 F, no revisit | 0.7 T | 0.7 F, revisit existed | 0.6 T
           0.5 F, no revisit | no answer, revisit existed.
    Positives (scans with a true revisit): 3 T + 1 F + 1 unanswered = 5.
    """
    return Top1Matches(
        query_indices=np.arange(10, 17, dtype=np.int64),
        top1_indices=np.array([0, 1, 2, 3, 4, 5, -1], dtype=np.int64),
        scores=np.array([0.9, 0.8, 0.7, 0.7, 0.6, 0.5, -np.inf]),
        is_true=np.array([1, 0, 1, 0, 1, 0, 0], dtype=bool),
        has_revisit=np.array([1, 0, 1, 1, 1, 0, 1], dtype=bool),
    )


def test_curve_and_summary_by_hand() -> None:
    pr = precision_recall(_matches())
    # Thresholds: accept score >= t. tp/accepted: 1/1, 1/2, 2/4 (the tie enters at once), 3/5, 3/6.
    assert pr.thresholds.tolist() == [0.9, 0.8, 0.7, 0.6, 0.5]
    np.testing.assert_allclose(pr.precision, [1.0, 0.5, 0.5, 0.6, 0.5])
    np.testing.assert_allclose(pr.recall, [0.2, 0.2, 0.4, 0.6, 0.6])
    # F1 = 2PR/(P+R): 0.333, 0.286, 0.444, 0.6, 0.545 -> max 0.6 at threshold 0.6.
    assert pr.f1_max == pytest.approx(0.6)
    assert pr.f1_max_threshold == 0.6
    assert pr.recall_at_precision == {0.95: 0.2, 0.99: 0.2, 1.0: 0.2}
    assert pr.threshold_at_precision[1.0] == 0.9
    assert (pr.num_queries, pr.num_positives, pr.num_true_top1) == (7, 5, 3)


def test_ties_are_accepted_together() -> None:
    """If the tied true match were counted first, a 2/3 precision point would appear."""
    pr = precision_recall(_matches())
    assert not np.isclose(pr.precision, 2 / 3).any()


def test_no_revisit_scans_are_false_positives() -> None:
    """A field with no revisit at all: every accepted answer is false, recall stays 0."""
    none = Top1Matches(
        query_indices=np.arange(3, dtype=np.int64),
        top1_indices=np.zeros(3, dtype=np.int64),
        scores=np.array([0.99, 0.98, 0.97]),
        is_true=np.zeros(3, dtype=bool),
        has_revisit=np.zeros(3, dtype=bool),
    )
    pr = precision_recall(none)
    assert pr.precision.tolist() == [0.0, 0.0, 0.0]
    assert pr.f1_max == 0.0 and np.isnan(pr.f1_max_threshold)
    assert pr.recall_at_precision[0.95] == 0.0
    assert json.loads(json.dumps(pr.to_dict()))["f1_max_threshold"] is None


def test_perfect_separation_reaches_full_recall_at_full_precision() -> None:
    matches = Top1Matches(
        query_indices=np.arange(4, dtype=np.int64),
        top1_indices=np.zeros(4, dtype=np.int64),
        scores=np.array([0.9, 0.8, 0.3, 0.2]),
        is_true=np.array([1, 1, 0, 0], dtype=bool),
        has_revisit=np.array([1, 1, 0, 0], dtype=bool),
    )
    pr = precision_recall(matches)
    assert pr.recall_at_precision[1.0] == 1.0 and pr.f1_max == 1.0
    assert pr.threshold_at_precision[1.0] == 0.8


def _line() -> tuple[np.ndarray, np.ndarray]:
    """Scans at x = 0, 20, 40, 0, 100, 20.5 (m); scan 5 is in segment 1, the rest in 0."""
    x = np.array([0.0, 20.0, 40.0, 0.0, 100.0, 20.5])
    positions = np.column_stack([x, np.zeros(6), np.zeros(6)])
    return positions, np.array([0, 0, 0, 0, 0, 1])


def test_label_top1_by_hand() -> None:
    positions, segments = _line()
    queries = every_scan_queries(len(positions), window_frames=1)
    assert queries.tolist() == [2, 3, 4, 5]
    top1 = np.array([0, 1, 2, 1])  # 40 m off; 20 m off (scan 0 was right); 60 m; 0.5 m
    labelled = label_top1(positions, segments, queries, top1, [0.5, 0.6, 0.7, 0.8], window_frames=1)
    assert labelled.has_revisit.tolist() == [False, True, False, False]  # scan 5: other segment
    assert labelled.is_true.tolist() == [False, False, False, False]
    no_segments = label_top1(positions, None, queries, top1, [0.5, 0.6, 0.7, 0.8], window_frames=1)
    assert no_segments.has_revisit.tolist() == [False, True, False, True]
    assert no_segments.is_true.tolist() == [False, False, False, True]
    pr = precision_recall(no_segments)
    # Accepting only the top score (0.8, true) gives precision 1 at recall 1/2.
    assert pr.recall_at_precision[1.0] == 0.5


def test_label_top1_rejects_answers_outside_the_database() -> None:
    positions, segments = _line()
    with pytest.raises(ValueError, match="not in its database"):
        label_top1(positions, segments, [3], [2], [0.5], window_frames=1)


def test_descriptor_top1_respects_the_window() -> None:
    descriptors = np.eye(4)
    descriptors[3] = [0.6, 0.0, 0.8, 0.0]  # closest to scan 2, then scan 0
    top1, score = descriptor_top1(descriptors, [3], window_frames=0)
    assert top1.tolist() == [2] and score[0] == pytest.approx(0.8)
    top1, score = descriptor_top1(descriptors, [3], window_frames=1)
    assert top1.tolist() == [0] and score[0] == pytest.approx(0.6)
    top1, score = descriptor_top1(descriptors, [0], window_frames=0)
    assert top1.tolist() == [-1] and score[0] == -np.inf
