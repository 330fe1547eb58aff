"""``pnpgap eval``: tables, JSON and plots from an ONNX model; clear errors for bad options."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from pnpgap_infer.cli import app


@pytest.fixture
def tiny_model(tmp_path: Path, make_tiny_onnx: Callable[..., Path]) -> Path:
    return make_tiny_onnx(path=tmp_path / "models" / "tiny.onnx")


def _write_sequence(root: Path, count: int = 30) -> Path:
    """A 1-D out-and-back drive through random points, folder format, window 4 frames."""
    rng = np.random.default_rng(3)
    world = rng.uniform([-12, -8, 0], [27, 8, 3], size=(3000, 3))
    xs = np.concatenate([np.arange(count // 2), np.arange(count // 2)[::-1]]).astype(float)
    positions = np.stack([xs, np.zeros_like(xs), np.zeros_like(xs)], 1)
    (root / "scans").mkdir(parents=True)
    for index, position in enumerate(positions):
        near = world[np.linalg.norm(world[:, :2] - position[:2], axis=1) < 10.0] - position
        np.save(root / "scans" / f"{index:06d}.npy", near.astype(np.float32))
    np.savetxt(root / "positions.txt", positions, fmt="%.3f")
    np.savetxt(root / "segments.txt", (xs >= count // 4).astype(int), fmt="%d")
    (root / "synth_info.json").write_text(json.dumps({"eval_window_frames": 4}))
    return root


def test_eval_with_onnx_writes_table_json_and_plots(tmp_path: Path, tiny_model: Path) -> None:
    pytest.importorskip("matplotlib")
    sequence = _write_sequence(tmp_path / "seq")
    out_json, plots = tmp_path / "out" / "res.json", tmp_path / "plots"
    result = CliRunner().invoke(
        app,
        [
            "eval", str(sequence), "--model", str(tiny_model), "--top-k", "5",
            "--json", str(out_json), "--plots", str(plots), "--no-progress", "--threads", "1",
        ],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    assert "R@1" in result.output and "R@max(25,1%)" in result.output
    payload = json.loads(out_json.read_text())
    run = payload["runs"]["tiny"]["seq"]
    assert run["window_frames"] == 4 and len(run["recall_curve"]) == 5
    assert run["num_queries"] > 0 and len(run["query_indices"]) == run["num_counted"]
    assert payload["settings"]["models"] == {"tiny": "onnx"}
    names = sorted(p.name for p in plots.iterdir())
    assert names == ["seq_matches_0.png", "seq_recall.png", "seq_scores_0.png", "seq_segments.png"]
    assert all((plots / n).read_bytes()[:4] == b"\x89PNG" for n in names)


def test_window_and_no_segments_options(tmp_path: Path, tiny_model: Path) -> None:
    sequence = _write_sequence(tmp_path / "seq")
    out_json = tmp_path / "res.json"
    args = ["eval", str(sequence), "--model", str(tiny_model), "--no-progress"]
    result = CliRunner().invoke(
        app, [*args, "--window-frames", "8", "--no-segments", "--json", str(out_json)]
    )
    assert result.exit_code == 0, result.output
    run = json.loads(out_json.read_text())["runs"]["tiny"]["seq"]
    assert run["window_frames"] == 8 and run["use_segments"] is False


def test_needs_a_model(tmp_path: Path) -> None:
    sequence = _write_sequence(tmp_path / "seq", count=6)
    result = CliRunner().invoke(app, ["eval", str(sequence)])
    assert result.exit_code != 0
    assert "--checkpoint or --model" in result.output


def test_bad_option_values(tmp_path: Path, tiny_model: Path) -> None:
    sequence = _write_sequence(tmp_path / "seq", count=6)
    base = ["eval", str(sequence), "--model", str(tiny_model)]
    for option, value in (("--top-k", "0"), ("--radius", "-1"), ("--window-frames", "-3")):
        result = CliRunner().invoke(app, [*base, option, value])
        assert result.exit_code == 2, (option, result.output)
        assert option in result.output


def test_not_a_sequence_is_one_line_error(tmp_path: Path, tiny_model: Path) -> None:
    (tmp_path / "empty").mkdir()
    result = CliRunner().invoke(app, ["eval", str(tmp_path / "empty"), "--model", str(tiny_model)])
    assert result.exit_code == 1
    assert "DatasetError" in result.output and "empty" in result.output


def test_onnx_eval_never_imports_torch(tmp_path: Path, tiny_model: Path) -> None:
    sequence = _write_sequence(tmp_path / "seq", count=8)
    code = (
        "import sys\n"
        "from typer.testing import CliRunner\n"
        "from pnpgap_infer.cli import app\n"
        f"r = CliRunner().invoke(app, ['eval', {str(sequence)!r}, '--model', {str(tiny_model)!r},"
        " '--no-progress'])\n"
        "assert r.exit_code == 0, r.output\n"
        "assert 'torch' not in sys.modules and 'training' not in sys.modules\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr


def test_leave_one_sequence_out_folds(tmp_path: Path, make_tiny_onnx: Callable[..., Path]) -> None:
    models = {}
    for name, seed in (("a", 0), ("b", 1)):
        models[name] = make_tiny_onnx(path=tmp_path / "models" / name / "model.onnx", seed=seed)
        _write_sequence(tmp_path / "data" / name, count=10)
    out_json = tmp_path / "folds.json"
    folds = [f"--fold=a={models['a']}", f"--fold=b={models['b']}"]
    args = ["eval", str(tmp_path / "data"), *folds, "--no-progress", "--json", str(out_json)]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "MEAN" in result.output
    payload = json.loads(out_json.read_text())
    runs = payload["runs"]["cross-validation"]
    mean = (runs["a"]["recall_at_1"] + runs["b"]["recall_at_1"]) / 2
    assert payload["mean"]["cross-validation"]["recall_at_1"] == pytest.approx(mean)
    missing = CliRunner().invoke(app, ["eval", str(tmp_path / "data"), folds[0]])
    assert missing.exit_code == 1 and "without a model ['b']" in missing.output
    both = CliRunner().invoke(app, [*args[:4], "--model", str(models["a"])])
    assert both.exit_code == 2 and "not both" in both.output
    bad = CliRunner().invoke(app, ["eval", str(tmp_path / "data"), "--fold", "a"])
    assert bad.exit_code == 2 and "SEQ=MODEL" in bad.output


def test_evaluate_models_report_matches_the_command(
    tmp_path: Path, make_tiny_onnx: Callable[..., Path]
) -> None:
    """The function behind ``pnpgap eval`` returns the results the command writes as JSON."""
    from pnpgap.training.evaluation.orchestration import (
        ProtocolSettings,
        evaluate_fold_models,
        evaluate_models,
        unique_run_names,
    )

    a = make_tiny_onnx(path=tmp_path / "a" / "model.onnx", seed=0)
    b = make_tiny_onnx(path=tmp_path / "b" / "model.onnx", seed=1)
    assert unique_run_names([a, b]) == ["a/model", "b/model"]
    sequence = _write_sequence(tmp_path / "seq", count=12)
    settings = ProtocolSettings(top_k=3, use_segments=False)
    report = evaluate_models([sequence], [a, b], settings=settings, threads=1)
    assert list(report.runs) == ["a/model", "b/model"]
    assert report.sources == {"a/model": "onnx", "b/model": "onnx"}
    result = report.runs["a/model"]["seq"]
    assert len(result.recall_curve) == 3 and result.use_segments is False
    assert report.mean("a/model") == pytest.approx(result.recall_at_1, nan_ok=True)
    out_json = report.write_json(tmp_path / "r.json")
    payload = json.loads(out_json.read_text())
    assert payload["settings"]["top_k"] == 3 and payload["settings"]["use_segments"] is False
    args = ["eval", str(sequence), "--model", str(a), "--model", str(b), "--top-k", "3"]
    cli_json = tmp_path / "cli.json"
    done = CliRunner().invoke(
        app, [*args, "--no-segments", "--no-progress", "--json", str(cli_json)]
    )
    assert done.exit_code == 0, done.output
    assert json.loads(cli_json.read_text()) == payload
    folds = evaluate_fold_models([sequence], {"seq": b}, name="cv", settings=settings)
    assert folds.sources == {"cv[seq]": "onnx"}
    assert folds.runs["cv"]["seq"].recall_curve.tolist() == (
        report.runs["b/model"]["seq"].recall_curve.tolist()
    )
    with pytest.raises(ValueError, match="top_k"):
        ProtocolSettings(top_k=0)
