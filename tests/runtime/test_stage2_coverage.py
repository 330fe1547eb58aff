"""Stage 2 on narrow-field-of-view scans: only yaw shifts with enough shared azimuth coverage."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from pnpgap_infer import PlaceRecognizer
from pnpgap_infer.verify import scan_context, scan_context_distances
from pnpgap_infer.verify.scan_context import STAGE2_MIN_SHARED_COVERAGE, azimuth_coverage
from pnpgap_infer.verify.score import (
    DEFAULT_CALIBRATION,
    STAGE2_FULL_COVERAGE,
    coverage_weight,
)

RINGS, SECTORS = 20, 60


def _narrow_images() -> tuple[npt.NDArray[np.float32], ...]:
    """A 12-sector query, its revisit and a decoy that matches one query column exactly.

    The query and the revisit occupy sectors 0-11 (a 72-degree forward view) with heights in
    rings 0-9; the revisit is the query with 10 % height noise. The decoy occupies sectors
    11-22: its sector 11 equals the query's, its other columns hold one cell each in rings
    10-19, where the query is empty (cosine 0 with every query column).
    """
    rng = np.random.default_rng(7)
    query = np.zeros((RINGS, SECTORS), dtype=np.float32)
    query[:10, :12] = rng.uniform(0.5, 4.0, (10, 12))
    revisit = query * rng.uniform(0.9, 1.1, query.shape).astype(np.float32)
    decoy = np.zeros_like(query)
    decoy[:, 11] = query[:, 11]
    for sector in range(12, 23):
        decoy[rng.integers(10, RINGS), sector] = rng.uniform(0.5, 4.0)
    return query, revisit, decoy


def _points_of(image: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
    """A scan whose Scan Context (20 x 60 to 50 m) is ``image``: a ground point and a point at
    the cell's height at the centre of every occupied cell."""
    rings, sectors = np.nonzero(image)
    radius = (rings + 0.5) * (50.0 / RINGS)
    azimuth = np.deg2rad((sectors + 0.5) * (360.0 / SECTORS))
    x, y = radius * np.cos(azimuth), radius * np.sin(azimuth)
    tops = np.column_stack([x, y, image[rings, sectors]])
    ground = np.column_stack([x, y, np.zeros_like(x)])
    return np.concatenate([ground, tops]).astype(np.float32)


def test_points_of_reproduces_the_image() -> None:
    for image in _narrow_images():
        np.testing.assert_allclose(scan_context(_points_of(image)), image, atol=1e-5)


def test_narrow_decoy_wins_at_every_shift_but_loses_with_shared_coverage() -> None:
    query, revisit, decoy = _narrow_images()
    places = np.stack([revisit, decoy])
    old, _ = scan_context_distances(query, places)
    # Every shift: the decoy's one shared column is identical (distance 0) and wins.
    assert old[1] == pytest.approx(0.0, abs=1e-6) and old[1] < old[0]
    new, yaws = scan_context_distances(
        query, places, min_shared_coverage=STAGE2_MIN_SHARED_COVERAGE
    )
    assert new[0] == pytest.approx(old[0]) and yaws[0] == 0.0
    assert new[1] > 0.8 and new[0] < 0.05


def test_shared_coverage_changes_nothing_when_one_scan_covers_every_sector() -> None:
    rng = np.random.default_rng(3)
    full = rng.uniform(0.1, 3.0, (5, RINGS, SECTORS)).astype(np.float32)
    query = np.zeros((RINGS, SECTORS), dtype=np.float32)
    query[:, 20:35] = rng.uniform(0.1, 3.0, (RINGS, 15))
    for q, places in ((full[0], full[1:]), (query, full[1:]), (full[0], query)):
        old = scan_context_distances(q, places)
        new = scan_context_distances(q, places, min_shared_coverage=STAGE2_MIN_SHARED_COVERAGE)
        np.testing.assert_array_equal(old[0], new[0])
        np.testing.assert_array_equal(old[1], new[1])


def test_a_place_with_no_qualifying_shift_is_at_distance_one() -> None:
    query = np.zeros((RINGS, SECTORS), dtype=np.float32)
    query[0, [0, 30]] = 1.0  # two sectors half a turn apart
    place = np.zeros_like(query)
    place[0, [0, 1]] = 1.0  # two adjacent sectors: at most one shared at any shift
    distances, _ = scan_context_distances(query, place, min_shared_coverage=1.0)
    assert distances[0] == 1.0


@pytest.mark.parametrize("fraction", [-0.1, 1.5, float("nan")])
def test_bad_shared_coverage_is_one_clear_error(fraction: float) -> None:
    image = np.ones((RINGS, SECTORS), dtype=np.float32)
    with pytest.raises(ValueError, match="min_shared_coverage must be in"):
        scan_context_distances(image, image, min_shared_coverage=fraction)


def test_recognizer_picks_the_narrow_revisit_over_the_decoy(
    tiny_onnx_model: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    recognizer = PlaceRecognizer(tiny_onnx_model)
    query, revisit, decoy = _narrow_images()
    # One descriptor for every scan: stage 1 ties, so stage 2 alone decides.
    same = recognizer.describe(_points_of(query))
    monkeypatch.setattr(recognizer, "describe", lambda points, source="scan": same)
    decoy_row = recognizer.add(_points_of(decoy))
    revisit_row = recognizer.add(_points_of(revisit))
    best = recognizer.query(_points_of(query), k=2)
    assert [m.row for m in best] == [revisit_row, decoy_row]
    assert best[0].yaw_deg == 0.0
    assert best[0].scan_context_distance is not None and best[0].scan_context_distance < 0.05
    assert best[1].scan_context_distance is not None and best[1].scan_context_distance > 0.8
    # 12 of 60 sectors: the stage-2 logit counts 0.2 / 0.75 of its full weight.
    calibration = recognizer.score_calibration
    full = float(calibration.stage2(best[0].similarity, best[0].scan_context_distance))
    narrow = float(
        calibration.stage2(best[0].similarity, best[0].scan_context_distance, coverage=0.2)
    )
    assert best[0].score == pytest.approx(narrow) and 0.5 < narrow < full
    assert best[0].verified == (narrow >= calibration.verify_min_score)


def test_narrow_coverage_shrinks_the_stage2_logit_and_full_coverage_keeps_it() -> None:
    query, _, _ = _narrow_images()
    assert azimuth_coverage(query) == pytest.approx(12 / 60)
    assert azimuth_coverage(np.ones((RINGS, SECTORS))) == 1.0
    assert coverage_weight(1.0) == coverage_weight(STAGE2_FULL_COVERAGE) == 1.0
    assert coverage_weight(0.2) == pytest.approx(0.2 / STAGE2_FULL_COVERAGE)
    sims, distances = np.array([0.99, 0.95, 0.9]), np.array([0.02, 0.2, 0.6])
    full = DEFAULT_CALIBRATION.stage2(sims, distances)
    np.testing.assert_array_equal(DEFAULT_CALIBRATION.stage2(sims, distances, coverage=0.8), full)
    narrow = DEFAULT_CALIBRATION.stage2(sims, distances, coverage=0.2)
    # Same order, every score pulled towards 0.5.
    assert list(np.argsort(narrow)) == list(np.argsort(full))
    assert (np.abs(narrow - 0.5) < np.abs(full - 0.5)).all()
    with pytest.raises(ValueError, match="coverage must be in"):
        coverage_weight(1.5)
