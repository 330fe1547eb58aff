"""The calibration fit behind a model's Match.score (benchmarks.score_calibration)."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.score_calibration import (
    FieldAnswers,
    _min_score_for_precision,
    fit_calibration,
    fit_logistic,
)


def test_logistic_fit_recovers_known_parameters() -> None:
    rng = np.random.default_rng(0)
    x = rng.uniform(-2, 2, 20_000)
    y = rng.random(len(x)) < 1 / (1 + np.exp(-(-0.5 + 3.0 * x)))
    bias, slope = fit_logistic(x, y)
    assert bias == pytest.approx(-0.5, abs=0.1)
    assert slope == pytest.approx(3.0, abs=0.15)


def test_min_score_for_precision_on_a_hand_made_case() -> None:
    scores = np.array([0.9, 0.8, 0.7, 0.6, 0.5])
    truth = np.array([True, True, False, True, False])
    assert _min_score_for_precision(scores, truth, 1.0) == pytest.approx(0.8)
    assert _min_score_for_precision(scores, truth, 0.75) == pytest.approx(0.6)
    assert _min_score_for_precision(scores, ~truth & False, 0.5) == 1.0


def test_fit_picks_the_weight_that_reranks_best() -> None:
    # A straight path driven twice: scan q revisits scan q - 10. Stage 1 ranks a wrong place
    # first, the Scan Context distance points at the right one.
    n, w = 20, 3
    positions = np.zeros((n, 3))
    positions[:10, 0] = np.arange(10) * 5.0
    positions[10:, 0] = np.arange(10) * 5.0
    queries = np.arange(w + 1, n)
    k = 2
    candidates = np.full((len(queries), k), -1, np.int64)
    sims = np.full((len(queries), k), -np.inf)
    dists = np.full((len(queries), k), np.inf)
    for qi, q in enumerate(queries):
        if q >= 10:
            right, wrong = q - 10, (q - 10 + 5) % 10
            candidates[qi] = [wrong, right]
            sims[qi] = [0.99, 0.95]
            dists[qi] = [0.4, 0.1]
        else:
            candidates[qi, 0] = 0
            sims[qi, 0] = 0.5
            dists[qi, 0] = 0.6
    field = FieldAnswers("line", sims, dists, candidates, queries, positions, None, w)
    result = fit_calibration([field], radius_m=2.0, precision=0.95)
    assert result["recall_at_1_by_weight"]["0.0"] == pytest.approx(1.0)
    assert result["recall_at_1_by_weight"]["8.0"] == pytest.approx(0.0)
    assert result["calibration"]["stage2_similarity_weight"] <= 1.0
    assert result["calibration"]["stage2_slope"] > 0
