"""Baselines on the evaluation protocol: same queries, same rules, ranked lists checked."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from pnpgap.training.evaluation.baselines import (
    BASELINES,
    DescriptorMethod,
    ScanContextMethod,
    make_baseline,
)
from pnpgap.training.evaluation.baselines_eval import evaluate_methods, methods_summary
from pnpgap.training.evaluation.protocol import (
    evaluate_ranked_lists,
)
from pnpgap.training.evaluation.runner import eval_queries_for, evaluate_sequence, onnx_embedder
from pnpgap.training.sequences import load_sequence
from typer.testing import CliRunner

from pnpgap_infer.cli import app


def _line_case() -> tuple[np.ndarray, list[int]]:
    """Scans at x = 0, 20, 40, 0, 20 (m); queries 3 and 4 revisit scans 0 and 1."""
    x = np.array([0.0, 20.0, 40.0, 0.0, 20.0])
    return np.column_stack([x, np.zeros(5), np.zeros(5)]), [3, 4]


def test_ranked_lists_by_hand() -> None:
    positions, queries = _line_case()
    # Query 3 ranks scan 1 then 0 (true at rank 2); query 4 returns nothing (-1): a miss.
    result = evaluate_ranked_lists(
        [3, 4], [[1, 0], [-1, -1]], positions, None, queries, window_frames=1, top_k=2
    )
    assert result.num_counted == 2
    assert result.recall_curve.tolist() == [0.0, 0.5]
    assert result.top1_indices.tolist() == [1, -1]


def test_ranked_lists_must_stay_in_the_database() -> None:
    positions, queries = _line_case()
    with pytest.raises(ValueError, match="not in its database"):
        evaluate_ranked_lists([3, 4], [[2, 0], [0, 1]], positions, None, queries, window_frames=1)
    with pytest.raises(ValueError, match="did not answer"):
        evaluate_ranked_lists([3], [[0]], positions, None, queries, window_frames=1)


def test_descriptor_method_equals_the_protocol(
    tiny_sequences: dict[str, Path], make_tiny_onnx: Callable[..., Path], tmp_path: Path
) -> None:
    """The ranked-list path gives exactly the protocol's figures for a descriptor model."""
    sequence = load_sequence(tiny_sequences["val"])
    embedder = onnx_embedder(make_tiny_onnx(path=tmp_path / "tiny.onnx"), name="tiny")
    results = evaluate_methods(
        [sequence], lambda: [DescriptorMethod(embedder)], window_frames=20, top_k=5
    )
    ours = results["tiny"][sequence.name]
    reference = evaluate_sequence(sequence, embedder, window_frames=20, top_k=5)
    assert ours.result.num_counted == reference.num_counted > 0
    np.testing.assert_allclose(ours.result.recall_curve, reference.recall_curve)
    assert ours.result.top1_indices.tolist() == reference.top1_indices.tolist()
    assert ours.pr.num_queries == len(sequence) - 21
    assert ours.timing["describe_ms"] > 0 and ours.timing["ms_per_query"] > 0


def test_scan_context_finds_revisits_driven_both_ways(tiny_sequences: dict[str, Path]) -> None:
    """Scan Context is yaw invariant, so reversed passes of the tiny field are found."""
    sequence = load_sequence(tiny_sequences["val"])
    results = evaluate_methods(
        [sequence],
        lambda: [ScanContextMethod(), ScanContextMethod(candidates=None)],
        window_frames=20,
    )
    exhaustive = results["Scan Context (exhaustive)"][sequence.name]
    prefilter = results["Scan Context"][sequence.name]
    assert exhaustive.result.recall_at_1 > 0.8
    # Exhaustive search sees every place, so its Recall@1 is at least the prefilter's.
    assert exhaustive.result.recall_at_1 >= prefilter.result.recall_at_1
    assert 0.0 < exhaustive.pr.f1_max <= 1.0
    scores = exhaustive.top1.scores
    assert ((scores >= 0) & (scores <= 1)).all()  # 1 - distance
    summary = json.loads(json.dumps(methods_summary(results), allow_nan=True))
    assert set(summary["mean"]) == {"Scan Context", "Scan Context (exhaustive)"}


def test_protocol_queries_match_the_recall_protocol(tiny_sequences: dict[str, Path]) -> None:
    sequence = load_sequence(tiny_sequences["val"])
    results = evaluate_methods([sequence], lambda: [ScanContextMethod()], window_frames=20)
    queries = eval_queries_for(sequence, window_frames=20)
    contexts = results["Scan Context"][sequence.name]
    assert contexts.result.num_queries == len(queries.anchors)


def test_unknown_baseline_lists_the_choices() -> None:
    with pytest.raises(ValueError, match="scancontext-exhaustive"):
        make_baseline("sc")
    with pytest.raises(ValueError, match="--model"):
        make_baseline("rerank")
    assert "mapclosures" in BASELINES


def test_mapclosures_answers_inside_the_database(tiny_sequences: dict[str, Path]) -> None:
    pytest.importorskip("map_closures")
    sequence = load_sequence(tiny_sequences["val"])
    results = evaluate_methods(
        [sequence],
        lambda: [make_baseline("mapclosures"), make_baseline("mapclosures-aggregated")],
        window_frames=20,
    )
    for per_seq in results.values():
        item = per_seq[sequence.name]
        answered = item.top1.top1_indices >= 0
        assert (item.top1.top1_indices[answered] < item.top1.query_indices[answered] - 20).all()
        assert (item.top1.scores[answered] >= 0).all()  # inlier counts


def test_eval_cli_pr_and_baselines(
    tiny_sequences: dict[str, Path], make_tiny_onnx: Callable[..., Path], tmp_path: Path
) -> None:
    pytest.importorskip("matplotlib")
    model = make_tiny_onnx(path=tmp_path / "tiny.onnx")
    out_json, plots = tmp_path / "res.json", tmp_path / "plots"
    result = CliRunner().invoke(
        app,
        [
            "eval", str(tiny_sequences["val"]), "--model", str(model), "--pr",
            "--baselines", "scancontext,rerank", "--window-frames", "20", "--json",
            str(out_json), "--plots", str(plots), "--no-progress", "--threads", "1",
        ],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    assert "F1max" in result.output and "Scan Context" in result.output
    payload = json.loads(out_json.read_text())
    methods = payload["methods"]["methods"]
    assert set(methods) == {"tiny", "Scan Context", "tiny + Scan Context re-rank (top-25)"}
    curve = methods["Scan Context"]["val_seq"]["precision_recall"]
    assert len(curve["precision"]) == len(curve["recall"]) > 0
    assert payload["runs"]["tiny"]["val_seq"]["num_counted"] > 0
    names = {p.name for p in plots.iterdir()}
    assert {"val_seq_precision_recall.png", "val_seq_scores_0.png"} <= names
    bad = CliRunner().invoke(
        app, ["eval", str(tiny_sequences["val"]), "--model", str(model), "--baselines", "sc"]
    )
    assert bad.exit_code == 2 and "scancontext" in bad.output


def test_untrained_baseline_is_an_exported_random_network(
    tiny_sequences: dict[str, Path], tmp_path: Path
) -> None:
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    from pnpgap.training.evaluation.baselines_eval import evaluate_models_and_baselines
    from pnpgap.training.evaluation.orchestration import ProtocolSettings

    report = evaluate_models_and_baselines(
        [tiny_sequences["val"]],
        [],
        ["untrained", "scancontext"],
        settings=ProtocolSettings(window_frames=20),
        untrained_dir=tmp_path / "untrained",
    )
    assert list(report.results) == ["untrained network", "Scan Context"]
    assert (tmp_path / "untrained" / "untrained_s0_2048.json").is_file()
    assert report.sources["untrained network"].startswith("baseline")
    item = report.results["untrained network"]["val_seq"]
    assert item.result.num_counted > 0 and np.isfinite(item.top1.scores).all()


def test_untrained_baseline_takes_the_models_point_count(
    tiny_sequences: dict[str, Path], tiny_checkpoint: Path, tmp_path: Path
) -> None:
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    from pnpgap.export.pipeline import export_model
    from pnpgap.training.evaluation.baselines_eval import evaluate_models_and_baselines
    from pnpgap.training.evaluation.orchestration import ProtocolSettings

    model = export_model(tiny_checkpoint, tmp_path / "m.onnx", num_points=700).model_path
    evaluate_models_and_baselines(
        [tiny_sequences["val"]],
        [model],
        ["untrained"],
        settings=ProtocolSettings(window_frames=20),
        untrained_dir=tmp_path / "untrained",
    )
    assert [p.name for p in (tmp_path / "untrained").glob("*.json")] == ["untrained_s0_700.json"]
