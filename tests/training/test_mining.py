"""Tuple mining and eval-query selection on tiny hand-made trajectories (1-D corridors)."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest
from pnpgap.training.mining import (
    is_negative_matrix,
    mine_training_tuples,
    select_eval_queries,
    spaced_candidates,
)


def _line(xs: list[float]) -> npt.NDArray[np.float64]:
    return np.stack([np.asarray(xs, float), np.zeros(len(xs)), np.zeros(len(xs))], 1)


def _out_and_back(step_m: float = 1.0, length: int = 30) -> npt.NDArray[np.float64]:
    """Drive x = 0..length-1 metres, then back: scan i and scan 2*length-1-i share a place."""
    xs = [i * step_m for i in range(length)]
    return _line(xs + xs[::-1])


def test_positive_is_closest_past_scan_outside_roi() -> None:
    positions = _out_and_back()
    tuples = mine_training_tuples(
        positions, None, roi_frames=5, anchor_spacing_m=0.0, num_negatives=3
    )
    # Scans 0..29 have no earlier pass; the return pass 30..59 does, except where the
    # matching place is within the last 5 frames (the turn: scans 30..34 see 29..25).
    assert tuples.anchors.min() > 30
    for anchor, (positive,) in zip(tuples.anchors, tuples.positives, strict=True):
        assert positive < anchor - 5
        assert abs(positions[positive, 0] - positions[anchor, 0]) <= 2.0
        # The closest allowed one: the mirrored scan at the same x, unless the roi hides it.
        mirrored = 59 - anchor
        assert positive == (mirrored if mirrored < anchor - 5 else anchor - 6)
    assert 33 in tuples.anchors.tolist() and 32 in tuples.anchors.tolist()


def test_roi_window_excludes_recent_frames() -> None:
    positions = _line([0.0, 0.5, 1.0, 1.5, 2.0, 30.0])  # one pass within 2 m, one far scan
    assert len(mine_training_tuples(positions, None, roi_frames=100, anchor_spacing_m=0)) == 0
    tuples = mine_training_tuples(
        positions, None, roi_frames=1, anchor_spacing_m=0, num_negatives=1
    )
    # With roi 1, scan 2 may pair with scan 0 (j < 2 - 1) but not with scan 1.
    assert tuples.anchors.tolist() == [2, 3, 4]
    assert tuples.positives[:, 0].tolist() == [0, 1, 2]


def test_positive_radius_is_inclusive() -> None:
    positions = _line([0.0, 10.0, 20.0, 2.0, -2.0001])
    tuples = mine_training_tuples(
        positions, None, roi_frames=0, anchor_spacing_m=0, num_negatives=1
    )
    assert tuples.anchors.tolist() == [3]  # exactly 2 m away counts; 2.0001 m does not pair with 0
    assert tuples.positives[0, 0] == 0


def test_same_segment_required_and_unlabelled_anchors_skipped() -> None:
    positions = _out_and_back()
    segments = np.zeros(60, dtype=np.int32)
    segments[45:] = 1  # the return pass changes label halfway: those are not revisits
    segments[40] = -1
    tuples = mine_training_tuples(
        positions, segments, roi_frames=5, anchor_spacing_m=0.0, num_negatives=3
    )
    assert tuples.anchors.max() < 45
    assert 40 not in tuples.anchors.tolist()


def test_anchor_spacing_reference_moves_on_every_pass() -> None:
    positions = _line([0.0, 0.3, 0.6, 0.9, 1.2, 1.5])
    assert spaced_candidates(positions, np.arange(6), 0.5).tolist() == [0, 2, 4]
    assert spaced_candidates(positions, np.arange(6), 0.0).tolist() == list(range(6))


def test_negative_rules() -> None:
    positions = _line([0.0, 1.0, 5.0, 12.0, 1.5])
    segments = np.array([0, 1, 1, 0, 0])
    paper = is_negative_matrix(positions, segments, [0], np.arange(5), negative_rule="paper")
    # 0: itself; 1: other segment but within 2 m; 2: other segment at 5 m -> negative;
    # 3: same segment at 12 m -> negative; 4: same segment at 1.5 m -> not.
    assert paper[0].tolist() == [False, False, True, True, False]
    authors = is_negative_matrix(positions, segments, [0], np.arange(5), negative_rule="authors")
    # authors: at least 10 m AND another segment -> none here.
    assert authors[0].tolist() == [False] * 5
    far = is_negative_matrix(
        _line([0.0, 10.0, 20.0]), [0, 1, 1], [0], [1, 2], negative_rule="authors"
    )
    assert far[0].tolist() == [True, True]  # >= 10 m is inclusive in the authors' rule
    with pytest.raises(ValueError, match="negative_rule"):
        is_negative_matrix(positions, segments, [0], [1], negative_rule="nope")


def test_negatives_valid_distinct_and_seeded() -> None:
    positions = _out_and_back(length=60)
    segments = (positions[:, 0] // 15).astype(np.int64)
    first = mine_training_tuples(positions, segments, roi_frames=5, seed=3)
    again = mine_training_tuples(positions, segments, roi_frames=5, seed=3)
    other = mine_training_tuples(positions, segments, roi_frames=5, seed=4)
    assert len(first) > 0 and first.negatives.shape == (len(first), 20)
    np.testing.assert_array_equal(first.negatives, again.negatives)
    assert not np.array_equal(first.negatives, other.negatives)
    for anchor, negs in zip(first.anchors, first.negatives, strict=True):
        assert len(set(negs.tolist())) == 20
        valid = is_negative_matrix(positions, segments, [anchor], negs)
        assert valid.all()


def test_authors_sampling_is_evenly_strided_by_distance() -> None:
    positions = _out_and_back(length=60)
    tuples = mine_training_tuples(
        positions, None, roi_frames=5, negative_sampling="authors", num_negatives=4
    )
    anchor = int(tuples.anchors[0])
    dist = np.abs(positions[:, 0] - positions[anchor, 0])
    valid = np.flatnonzero(dist > 10.0)
    ordered = valid[np.argsort(dist[valid], kind="stable")]
    expected = ordered[[0, len(ordered) // 4, 2 * len(ordered) // 4, 3 * len(ordered) // 4]]
    assert tuples.negatives[0].tolist() == expected.tolist()


def test_too_few_negatives_are_cycled_and_none_drops_anchor() -> None:
    positions = _line([0.0, 20.0, 0.5])
    tuples = mine_training_tuples(
        positions, None, roi_frames=0, anchor_spacing_m=0, num_negatives=3
    )
    assert tuples.anchors.tolist() == [2]
    assert tuples.negatives.tolist() == [[1, 1, 1]]
    lonely = mine_training_tuples(_line([0.0, 0.5]), None, roi_frames=0, anchor_spacing_m=0)
    assert len(lonely) == 0 and lonely.negatives.shape == (0, 20)


def test_warmup_and_bad_inputs() -> None:
    positions = _out_and_back()
    tuples = mine_training_tuples(positions, None, roi_frames=5, warmup_frames=50)
    assert tuples.anchors.min() >= 50
    with pytest.raises(ValueError, match="segments"):
        mine_training_tuples(positions, np.zeros(3), roi_frames=5)
    with pytest.raises(ValueError, match="positions"):
        mine_training_tuples(np.zeros((4, 5)), None)
    with pytest.raises(ValueError, match="negative_sampling"):
        mine_training_tuples(positions, None, negative_sampling="hard")


def test_eval_queries_window_radius_and_segments() -> None:
    positions = _out_and_back()  # scan i revisits scan 59 - i
    gt = select_eval_queries(positions, None, radius_m=1.0, window_frames=10)
    for query, revisits in zip(gt.anchors, gt.positives, strict=True):
        assert (revisits < query - 10).all()
        dist = np.abs(positions[revisits, 0] - positions[query, 0])
        assert (dist <= 1.0).all() and np.all(np.diff(dist) >= 0)
    # Brute force over the definition: some j < q - 10 within 1 m.
    expected = [
        q
        for q in range(60)
        if any(j < q - 10 and abs(positions[j, 0] - positions[q, 0]) <= 1.0 for j in range(60))
    ]
    assert gt.anchors.tolist() == expected
    assert gt.positives[-1][0] == 0  # last scan is back at x = 0
    segments = np.where(np.arange(60) < 50, 0, 1)
    seg_gt = select_eval_queries(positions, segments, radius_m=1.0, window_frames=10)
    assert seg_gt.anchors.max() < 50
    no_seg = select_eval_queries(
        positions, segments, radius_m=1.0, window_frames=10, use_segments=False
    )
    assert no_seg.anchors.tolist() == expected


def test_eval_queries_ignore_height_and_space_queries() -> None:
    positions = _out_and_back()
    positions[30:, 2] = 50.0  # a z offset (e.g. GPS altitude drift) must not matter
    gt = select_eval_queries(positions, None, radius_m=1.0, window_frames=10)
    assert len(gt) > 0
    spaced = select_eval_queries(
        positions, None, radius_m=1.0, window_frames=10, anchor_spacing_m=2.0
    )
    assert set(spaced.anchors.tolist()) <= set(gt.anchors.tolist())
    assert np.all(np.diff(positions[spaced.anchors, 0]) <= -2.0 + 1e-9)
