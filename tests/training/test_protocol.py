"""The evaluation protocol on tiny made-up sequences where every number is checked by hand."""

from __future__ import annotations

import json

import numpy as np
import numpy.typing as npt
import pytest
from pnpgap.training.evaluation import (
    RetrievalResult,
    authors_one_percent_k,
    evaluate_place_recognition,
    one_percent_k,
)
from pnpgap.training.ground_truth import EvalGroundTruth
from pnpgap.training.mining import select_eval_queries


def _xy(points: list[tuple[float, float]]) -> npt.NDArray[np.float64]:
    array = np.asarray(points, dtype=np.float64)
    return np.concatenate([array, np.zeros((len(array), 1))], axis=1)


def _unit(rows: list[list[float]]) -> npt.NDArray[np.float32]:
    array = np.asarray(rows, dtype=np.float64)
    return (array / np.linalg.norm(array, axis=1, keepdims=True)).astype(np.float32)


def _eye(count: int) -> npt.NDArray[np.float64]:
    return np.eye(count, dtype=np.float64)


def _window_case() -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float64]]:
    """Query 5 sits at scan 0's place; its descriptor is closest to scan 4 (80 m away), then 0."""
    positions = _xy([(0, 0), (20, 0), (40, 0), (60, 0), (80, 0), (0, 0)])
    rows = _eye(6).tolist()
    rows[5] = [0.6, 0, 0, 0, 0.8, 0]
    return _unit(rows), positions


def test_window_excludes_recent_frames() -> None:
    desc, positions = _window_case()
    open_db = evaluate_place_recognition(desc, positions, None, [5], window_frames=0, top_k=3)
    assert open_db.num_counted == 1
    assert open_db.top1_indices.tolist() == [4] and open_db.top1_is_true.tolist() == [False]
    assert open_db.recall_at_1 == 0.0
    assert open_db.recall_curve.tolist() == [0.0, 1.0, 1.0]  # scan 0 is second
    windowed = evaluate_place_recognition(desc, positions, None, [5], window_frames=1, top_k=3)
    assert windowed.top1_indices.tolist() == [0] and windowed.recall_at_1 == 1.0
    empty = evaluate_place_recognition(desc, positions, None, [5], window_frames=5, top_k=3)
    assert (empty.num_counted, empty.num_skipped) == (0, 1)  # database [0, 0) is empty
    assert empty.recall_at_1 == 0.0


def test_radius_boundary_is_inclusive() -> None:
    desc = _unit([[1, 0], [1, 0.1]])
    at_radius = evaluate_place_recognition(desc, _xy([(0, 0), (6, 8)]), None, [1], window_frames=0)
    assert (at_radius.num_counted, at_radius.recall_at_1) == (1, 1.0)  # exactly 10 m
    beyond = evaluate_place_recognition(desc, _xy([(0, 0), (6, 8.001)]), None, [1], window_frames=0)
    assert beyond.num_counted == 0  # the nearest database scan is out of range: not counted
    # Counted (scan 1 is 2 m away) but the retrieved scan 0 is 10.5 m away: a false positive.
    positions = _xy([(10.5, 0), (2, 0), (0, 0)])
    rows = _unit([[1, 0, 0], [0, 1, 0], [0.9, 0.1, 0]])
    far = evaluate_place_recognition(rows, positions, None, [2], window_frames=0, top_k=2)
    assert far.top1_indices.tolist() == [0] and far.recall_curve.tolist() == [0.0, 1.0]


def test_height_is_ignored() -> None:
    positions = _xy([(0, 0), (3, 0)])
    positions[1, 2] = 100.0  # 100 m of altitude (GPS drift) must not break the revisit
    result = evaluate_place_recognition(
        _unit([[1, 0], [1, 0]]), positions, None, [1], window_frames=0
    )
    assert result.num_counted == 1 and result.recall_at_1 == 1.0


def _two_rows() -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float64], npt.NDArray[np.int64]]:
    """Row A (y=0, segment 0) and row B (y=3, segment 1); the query in row A matches row B."""
    positions = _xy([(0, 0), (0, 3), (0, 0.5)])
    segments = np.array([0, 1, 0])
    desc = _unit([[1, 0, 0], [0, 1, 0], [0.2, 0.9, 0]])
    return desc, positions, segments


def test_segment_rule_on_and_off() -> None:
    desc, positions, segments = _two_rows()
    with_seg = evaluate_place_recognition(desc, positions, segments, [2], window_frames=0, top_k=2)
    assert with_seg.top1_indices.tolist() == [1]
    assert with_seg.recall_curve.tolist() == [0.0, 1.0]  # row B is 3 m away but another row
    without = evaluate_place_recognition(
        desc, positions, segments, [2], window_frames=0, top_k=2, use_segments=False
    )
    assert without.recall_curve.tolist() == [1.0, 1.0]
    as_none = evaluate_place_recognition(desc, positions, None, [2], window_frames=0, top_k=2)
    assert as_none.recall_curve.tolist() == [1.0, 1.0]  # KITTI: no segments at all


def _skip_case(near_other: int) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int64]]:
    """``near_other`` segment-1 scans 3 m away, 3 segment-0 scans 100 m away, then the query."""
    points = [(0.1 * i, 3.0) for i in range(near_other)] + [(100.0, 0.0)] * 3 + [(0.0, 0.0)]
    segments = np.array([1] * near_other + [0, 0, 0, 0])
    return _xy(points), segments


def test_skip_rule_uses_the_authors_k() -> None:
    # 26 >= K = max(25, 1%) other-segment scans closer than any same-segment one: skipped.
    positions, segments = _skip_case(26)
    desc = np.eye(len(positions))
    query = [len(positions) - 1]
    skipped = evaluate_place_recognition(desc, positions, segments, query, window_frames=0)
    assert (skipped.num_counted, skipped.num_skipped) == (0, 1)
    off = evaluate_place_recognition(
        desc, positions, segments, query, window_frames=0, use_segments=False
    )
    assert (off.num_counted, off.num_skipped) == (1, 0)
    # With 24, a same-segment scan is among the 25 nearest: the query counts (its nearest scan is
    # 3 m away, any segment) although no true positive exists within 10 m (the recall ceiling).
    positions, segments = _skip_case(24)
    kept = evaluate_place_recognition(
        np.eye(len(positions)), positions, segments, [len(positions) - 1], window_frames=0
    )
    assert (kept.num_counted, kept.num_skipped, kept.recall_at_authors_1pct) == (1, 0, 0.0)


def test_per_segment_recall_and_matches() -> None:
    # Two rows revisited; query 4 (row 0) retrieves scan 0 correctly; query 5 (row 1) ranks
    # scan 4 then scan 0 (both row 0) before its true match, scan 1.
    positions = _xy([(0, 0), (0, 3), (50, 0), (50, 3), (0, 0.2), (0, 3.2)])
    segments = np.array([0, 1, 0, 1, 0, 1])
    desc = _unit(
        [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [1, 0.1, 0, 0], [1, 0.2, 0, 0]]
    )
    result = evaluate_place_recognition(desc, positions, segments, [4, 5], window_frames=0, top_k=3)
    assert result.per_segment_recall_at_1 == {0: 1.0, 1: 0.0}
    assert result.segment_counts == {0: 1, 1: 1}
    assert result.recall_at_1 == 0.5 and result.recall_curve.tolist() == [0.5, 0.5, 1.0]
    assert result.query_indices.tolist() == [4, 5]
    assert result.top1_indices.tolist() == [0, 4]
    assert result.top1_is_true.tolist() == [True, False]


def test_one_percent_k_variants() -> None:
    assert one_percent_k(49) == 1 and one_percent_k(250) == 2 and one_percent_k(351) == 4
    assert authors_one_percent_k(661) == 25 and authors_one_percent_k(4993) == 50
    assert authors_one_percent_k(2550) == 26  # Python rounding: 25.5 -> 26 (half to even)


def _reference(
    desc: npt.NDArray[np.float64],
    positions: npt.NDArray[np.float64],
    segments: npt.NDArray[np.int64],
    queries: list[int],
    window: int,
    radius: float,
    top_k: int,
) -> list[float]:
    """Loop-by-loop transcription of the authors' evaluation loop, for comparison."""
    big_k = max(25, round(len(desc) / 100))
    hits = np.zeros(top_k)
    count = 0
    for q in queries:
        database = list(range(q - window))
        if not database:
            continue
        geo = [float(np.hypot(*(positions[j, :2] - positions[q, :2]))) for j in database]
        nearest = sorted(range(len(database)), key=lambda i: geo[i])[:big_k]
        if not any(segments[database[i]] == segments[q] for i in nearest):
            continue
        if min(geo) > radius:
            continue
        count += 1
        dist = [float(np.linalg.norm(desc[j] - desc[q])) for j in database]
        ranked = sorted(range(len(database)), key=lambda i: dist[i])
        for k in range(1, top_k + 1):
            if any(geo[i] <= radius and segments[database[i]] == segments[q] for i in ranked[:k]):
                hits[k - 1] += 1
    return (hits / count).tolist()


def test_matches_a_loop_transcription_of_the_authors_protocol() -> None:
    rng = np.random.default_rng(0)
    steps = 300
    t = np.linspace(0, 6 * np.pi, steps)
    positions = np.stack([40 * np.sin(t), 3 * np.round(t / np.pi), np.zeros(steps)], 1)
    segments = (np.round(t / np.pi) % 3).astype(np.int64)
    places = positions[:, :2] / 40 + 0.15 * rng.standard_normal((steps, 2))
    desc = np.concatenate([places, 0.3 * rng.standard_normal((steps, 6))], axis=1)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    gt = select_eval_queries(positions, segments, radius_m=10.0, window_frames=30)
    result = evaluate_place_recognition(desc, positions, segments, gt, window_frames=30, top_k=10)
    expected = _reference(desc, positions, segments, gt.anchors.tolist(), 30, 10.0, 10)
    np.testing.assert_allclose(result.recall_curve, expected)
    assert 0.0 < result.recall_at_1 < 1.0
    assert np.all(np.diff(result.recall_curve) >= 0)
    assert result.recall_at_1pct == result.recall_curve[result.recall_at_1pct_k - 1]
    assert result.recall_at_authors_1pct >= result.recall_curve[-1]
    as_array = evaluate_place_recognition(
        desc, positions, segments, gt.anchors, window_frames=30, top_k=10
    )
    np.testing.assert_array_equal(as_array.recall_curve, result.recall_curve)


def test_perfect_descriptors_reach_full_recall() -> None:
    xs = np.concatenate([np.arange(40.0), np.arange(40.0)[::-1]])
    positions = np.stack([xs, np.zeros(80), np.zeros(80)], 1)
    angle = xs / 80.0
    desc = np.stack([np.cos(angle), np.sin(angle)], 1)
    gt = select_eval_queries(positions, None, radius_m=10.0, window_frames=10)
    result = evaluate_place_recognition(desc, positions, None, gt, window_frames=10)
    assert result.num_counted == len(gt) > 0
    assert result.recall_at_1 == 1.0 and result.recall_curve.min() == 1.0


def test_to_dict_is_json_and_round_trips() -> None:
    desc, positions, segments = _two_rows()
    result = evaluate_place_recognition(desc, positions, segments, [2], window_frames=0, top_k=2)
    text = json.dumps(result.to_dict())
    back = RetrievalResult.from_dict(json.loads(text))
    assert back.recall_curve.tolist() == result.recall_curve.tolist()
    assert back.per_segment_recall_at_1 == result.per_segment_recall_at_1
    assert back.top1_indices.tolist() == result.top1_indices.tolist()
    assert "query_indices" not in result.to_dict(include_matches=False)


def test_bad_inputs() -> None:
    desc, positions, segments = _two_rows()
    with pytest.raises(ValueError, match="descriptors"):
        evaluate_place_recognition(desc[:2], positions, segments, [2])
    with pytest.raises(ValueError, match="queries"):
        evaluate_place_recognition(desc, positions, segments, [7])
    with pytest.raises(ValueError, match="segments"):
        evaluate_place_recognition(desc, positions, segments[:2], [2])
    with pytest.raises(ValueError, match="top_k"):
        evaluate_place_recognition(desc, positions, segments, [2], top_k=0)
    empty = evaluate_place_recognition(
        desc, positions, segments, EvalGroundTruth(np.zeros(0, np.int64), ())
    )
    assert (empty.num_queries, empty.num_counted, empty.recall_at_1) == (0, 0, 0.0)


def test_report_tables_and_fold_mean() -> None:
    from pnpgap.training.evaluation.report import fold_table, mean_over_folds, print_results
    from rich.console import Console

    desc, positions, segments = _two_rows()
    bad = evaluate_place_recognition(desc, positions, segments, [2], window_frames=0)
    good = evaluate_place_recognition(
        desc, positions, segments, [2], window_frames=0, use_segments=False
    )
    assert (bad.recall_at_1, good.recall_at_1) == (0.0, 1.0)
    assert mean_over_folds({"A": bad, "B": good}) == 0.5
    console = Console(width=200, record=True)
    console.print(fold_table({"PNPGAP": {"A": bad, "B": good}, "other": {"A": good}}))
    text = console.export_text()
    assert "MEAN" in text and "50.0" in text and "100.0" in text
    print_results({"run": bad}, console=console)
    assert "R@max(25,1%)" in console.export_text()
    with pytest.raises(ValueError, match="metric"):
        mean_over_folds({"A": bad}, "recall_at_2")
