"""Result figures are written as real PNG files (skipped where matplotlib is absent)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pnpgap.training.evaluation import RetrievalResult, evaluate_place_recognition
from pnpgap.training.mining import select_eval_queries

pytest.importorskip("matplotlib")

from pnpgap.training.evaluation.plots import (
    plot_recall_curves,
    plot_segment_recall,
    plot_trajectory_matches,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture
def two_rows() -> tuple[np.ndarray, np.ndarray, dict[str, RetrievalResult]]:
    """Two rows driven twice; a good and a noisy descriptor run."""
    xs = np.concatenate([np.arange(30.0), np.arange(30.0)[::-1]] * 2)
    ys = np.repeat([0.0, 0.0, 3.0, 3.0], 30)
    positions = np.stack([xs, ys, np.zeros_like(xs)], 1)
    segments = (ys > 1).astype(np.int64)
    rng = np.random.default_rng(1)
    results = {}
    for name, noise in (("good", 0.01), ("noisy", 0.5)):
        desc = np.concatenate([positions[:, :2] / 30, noise * rng.standard_normal((120, 4))], 1)
        desc /= np.linalg.norm(desc, axis=1, keepdims=True)
        gt = select_eval_queries(positions, segments, radius_m=5.0, window_frames=5)
        results[name] = evaluate_place_recognition(
            desc, positions, segments, gt, window_frames=5, radius_m=5.0, top_k=10
        )
    return positions, segments, results


def _is_png(path: Path) -> bool:
    return path.is_file() and path.read_bytes()[:8] == PNG_MAGIC and path.stat().st_size > 1000


def test_recall_curves_png(tmp_path: Path, two_rows: tuple) -> None:
    _, _, results = two_rows
    out = plot_recall_curves(results, tmp_path / "sub" / "curves.png", title="demo")
    assert out == tmp_path / "sub" / "curves.png" and _is_png(out)
    assert [p.name for p in (tmp_path / "sub").iterdir()] == ["curves.png"]  # no temp left


def test_segment_bars_png(tmp_path: Path, two_rows: tuple) -> None:
    _, _, results = two_rows
    assert _is_png(plot_segment_recall(results, tmp_path / "segments.png"))


def test_trajectory_matches_png(tmp_path: Path, two_rows: tuple) -> None:
    positions, segments, results = two_rows
    noisy = results["noisy"]
    assert noisy.top1_is_true.any() and not noisy.top1_is_true.all()  # both colours drawn
    out = plot_trajectory_matches(positions, segments, noisy, tmp_path / "matches.png")
    assert _is_png(out)
    with pytest.raises(ValueError, match="positions"):
        plot_trajectory_matches(positions[:10], segments, noisy, tmp_path / "bad.png")


def test_empty_mapping_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="at least one"):
        plot_recall_curves({}, tmp_path / "x.png")


def test_precision_recall_and_score_histogram_pngs(tmp_path: Path) -> None:
    from pnpgap.training.evaluation.plots import plot_precision_recall, plot_score_histogram
    from pnpgap.training.evaluation.precision_recall import Top1Matches, precision_recall

    rng = np.random.default_rng(0)
    is_true = rng.random(200) < 0.5
    has_revisit = is_true | (rng.random(200) < 0.3)
    scores = np.where(is_true, 0.9, 0.7) + rng.normal(0, 0.05, 200)
    matches = Top1Matches(
        query_indices=np.arange(200, dtype=np.int64),
        top1_indices=np.zeros(200, dtype=np.int64),
        scores=scores,
        is_true=is_true,
        has_revisit=has_revisit,
    )
    pr = precision_recall(matches)
    curve = plot_precision_recall({"a": pr}, tmp_path / "pr.png")
    histogram = plot_score_histogram(matches, tmp_path / "scores.png")
    assert curve.read_bytes()[:8] == PNG_MAGIC and histogram.read_bytes()[:8] == PNG_MAGIC
    with pytest.raises(ValueError, match="at least one"):
        plot_precision_recall({}, tmp_path / "none.png")
    groups = matches.split_scores()
    assert len(groups["true"]) == int(is_true.sum())
    assert len(groups["false (no revisit)"]) == int((~has_revisit).sum())
