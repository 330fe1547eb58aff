"""Sequence evaluation through the ONNX runtime: scans on disk -> descriptors -> protocol."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from pnpgap.training.evaluation.runner import (
    compute_descriptors,
    evaluate_runs,
    evaluate_sequence,
    expand_sequences,
    onnx_embedder,
    summarize_runs,
)
from pnpgap.training.mining import select_eval_queries
from pnpgap.training.sequences import load_sequence

from pnpgap_infer.errors import DatasetError
from pnpgap_infer.io import read_scan
from pnpgap_infer.preprocess import preprocess_scan
from pnpgap_infer.runtime import DescriptorModel


def test_evaluate_sequence_uses_its_window_and_queries(
    make_corridor: Callable[..., Path], tmp_path: Path, tiny_onnx_model: Path
) -> None:
    sequence = load_sequence(make_corridor(tmp_path / "seq"))
    embedder = onnx_embedder(tiny_onnx_model, threads=1)
    result = evaluate_sequence(sequence, embedder)
    expected = select_eval_queries(sequence.positions, sequence.segments, window_frames=5)
    assert result.window_frames == 5 and result.num_queries == len(expected) > 0
    assert result.num_counted == len(expected)  # every selected query has a revisit in range
    assert 0.0 <= result.recall_at_1 <= result.recall_curve[-1] <= 1.0
    wider = evaluate_sequence(sequence, embedder, window_frames=15)
    assert wider.window_frames == 15 and wider.num_queries < result.num_queries


def test_descriptors_match_scan_by_scan_runtime(
    make_corridor: Callable[..., Path], tmp_path: Path, tiny_onnx_model: Path
) -> None:
    sequence = load_sequence(make_corridor(tmp_path / "seq", length=6))
    embedder = onnx_embedder(tiny_onnx_model, threads=1)
    batched = compute_descriptors(sequence, embedder, batch_size=5)
    model = DescriptorModel.from_files(tiny_onnx_model, threads=1)
    one_by_one = np.stack(
        [
            model.embed_one(preprocess_scan(read_scan(path), model.preprocess))
            for path in sequence.scan_paths
        ]
    )
    assert batched.shape == (12, 256)
    np.testing.assert_allclose(batched, one_by_one, atol=1e-6)
    again = evaluate_sequence(sequence, embedder, descriptors=batched)
    assert (
        again.recall_curve.tolist() == evaluate_sequence(sequence, embedder).recall_curve.tolist()
    )


def test_runs_over_a_dataset_root_and_summary(
    make_corridor: Callable[..., Path], tmp_path: Path, make_tiny_onnx
) -> None:
    make_corridor(tmp_path / "root" / "a", seed=1)
    make_corridor(tmp_path / "root" / "b", seed=2)
    sequences = expand_sequences([tmp_path / "root"])
    assert [s.name for s in sequences] == ["a", "b"]
    embedders = [
        onnx_embedder(make_tiny_onnx("m1", seed=0), threads=1),
        onnx_embedder(make_tiny_onnx("m2", seed=5), threads=1),
    ]
    runs = evaluate_runs(embedders, sequences, top_k=5)
    assert set(runs) == {"m1", "m2"} and set(runs["m1"]) == {"a", "b"}
    summary = json.loads(json.dumps(summarize_runs(runs)))
    mean = (runs["m2"]["a"].recall_at_1 + runs["m2"]["b"].recall_at_1) / 2
    assert summary["mean"]["m2"]["recall_at_1"] == pytest.approx(mean)
    assert len(summary["runs"]["m1"]["a"]["recall_curve"]) == 5
    with pytest.raises(DatasetError, match="unique"):
        expand_sequences([tmp_path / "root" / "a", tmp_path / "root"])
    with pytest.raises(ValueError, match="unique"):
        evaluate_runs([embedders[0], embedders[0]], sequences)
