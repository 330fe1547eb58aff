"""benchmarks.stage2_weight: its two limits are the methods it sits between."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from pnpgap.training.evaluation.baselines import ScanContextMethod
from pnpgap.training.evaluation.baselines_eval import _window, evaluate_methods
from pnpgap.training.evaluation.protocol import evaluate_place_recognition
from pnpgap.training.evaluation.runner import eval_queries_for
from pnpgap.training.sequences import load_sequence

from benchmarks.stage2_weight import field_features, stage2_recall
from pnpgap_infer.runtime import DescriptorModel


@pytest.fixture()
def field(
    make_corridor: Callable[..., Path], make_tiny_onnx: Callable[..., Path], tmp_path: Path
) -> tuple[object, np.ndarray, np.ndarray]:
    sequence = load_sequence(
        make_corridor(tmp_path / "field", length=40, window=5, world_points=4000, radius_m=12.0)
    )
    model = DescriptorModel.from_files(make_tiny_onnx(), threads=1)
    contexts, descriptors = field_features(sequence, model)
    return sequence, contexts, descriptors


def test_a_huge_weight_ranks_by_the_descriptor_alone(field: tuple) -> None:
    sequence, contexts, descriptors = field
    recall = stage2_recall(sequence, contexts, descriptors, weights=[1e9], depths=[1000])
    window = _window(sequence, None)
    expected = evaluate_place_recognition(
        descriptors,
        sequence.positions,
        sequence.segments,
        eval_queries_for(sequence, window_frames=window),
        window_frames=window,
    )
    assert recall[(1000, 1e9)] == pytest.approx(expected.recall_at_1)


def test_depth_one_keeps_the_descriptor_answer_and_weight_zero_the_scan_context_one(
    field: tuple,
) -> None:
    sequence, contexts, descriptors = field
    recall = stage2_recall(sequence, contexts, descriptors, weights=[0.0, 1e9], depths=[1, 1000])
    # One candidate: the weight cannot change the answer.
    assert recall[(1, 0.0)] == recall[(1, 1e9)]
    # Weight 0 over the whole database is the exhaustive Scan Context baseline (these
    # 360-degree scans share every shift, so the coverage rule changes nothing).
    exhaustive = evaluate_methods([sequence], lambda: [ScanContextMethod(candidates=None)])
    (result,) = exhaustive["Scan Context (exhaustive)"].values()
    assert recall[(1000, 0.0)] == pytest.approx(result.result.recall_at_1)
