"""Evaluation from torch checkpoints; checkpoint and exported ONNX give the same numbers."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from pnpgap.training.checkpoint import save_checkpoint  # noqa: E402
from pnpgap.training.evaluate import (  # noqa: E402
    checkpoint_embedder,
    evaluate_cross_domain,
    evaluate_cross_validation,
)
from pnpgap.training.evaluation.runner import (  # noqa: E402
    compute_descriptors,
    evaluate_sequence,
    onnx_embedder,
)
from pnpgap.training.models.pgap_net import PGAPNet  # noqa: E402
from pnpgap.training.models.place_model import PlaceModel  # noqa: E402
from pnpgap.training.sequences import load_sequence  # noqa: E402
from typer.testing import CliRunner  # noqa: E402

from pnpgap_infer.cli import app  # noqa: E402
from pnpgap_infer.contract import PreprocessConfig  # noqa: E402
from pnpgap_infer.io import read_scan  # noqa: E402
from pnpgap_infer.preprocess import preprocess_scan  # noqa: E402

PREPROCESS = PreprocessConfig(num_points=256, min_points=16)


def _write_sequence(root: Path, *, count: int = 24, seed: int = 0) -> Path:
    """Out and back through random points (folder format, eval window 4 frames)."""
    rng = np.random.default_rng(seed)
    world = rng.uniform([-12, -8, -1], [24, 8, 3], size=(3000, 3))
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


def _checkpoint(path: Path, seed: int = 0) -> Path:
    torch.manual_seed(seed)
    model = PlaceModel(PGAPNet()).eval()
    return save_checkpoint(
        path,
        model=model,
        model_kind="pgap",
        preprocess=PREPROCESS,
        train_config={},
        epoch=0,
        metrics={},
    )


def test_checkpoint_descriptors_are_the_model_forward(tmp_path: Path) -> None:
    sequence = load_sequence(_write_sequence(tmp_path / "seq", count=8))
    embedder = checkpoint_embedder(_checkpoint(tmp_path / "ckpt.pt"))
    assert embedder.preprocess == PREPROCESS and embedder.name == "ckpt"
    descriptors = compute_descriptors(sequence, embedder, batch_size=3)
    torch.manual_seed(0)
    reference = PlaceModel(PGAPNet()).eval().descriptor
    batch = np.stack([preprocess_scan(read_scan(p), PREPROCESS) for p in sequence.scan_paths])
    with torch.no_grad():
        expected = reference(torch.from_numpy(batch)).numpy()
    np.testing.assert_allclose(descriptors, expected, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(descriptors, axis=1), 1.0, atol=1e-5)


def test_cross_validation_and_cross_domain_tables(tmp_path: Path) -> None:
    seq_a = _write_sequence(tmp_path / "data" / "a", seed=1)
    seq_b = _write_sequence(tmp_path / "data" / "b", seed=2)
    folds = evaluate_cross_validation(
        {
            seq_a: _checkpoint(tmp_path / "fold_a.pt", 1),
            seq_b: _checkpoint(tmp_path / "fold_b.pt", 2),
        },
        name="PNPGAP",
        top_k=5,
    )
    assert set(folds.results) == {"a", "b"}
    mean = (folds.results["a"].recall_at_1 + folds.results["b"].recall_at_1) / 2
    assert folds.mean() == pytest.approx(mean)
    payload = json.loads(json.dumps(folds.to_dict()))
    assert payload["mean"]["recall_at_1"] == pytest.approx(mean)
    # Fold a's checkpoint is evaluated on a only: same numbers as evaluating it directly.
    direct = evaluate_sequence(seq_a, checkpoint_embedder(tmp_path / "fold_a.pt"), top_k=5)
    assert direct.recall_curve.tolist() == folds.results["a"].recall_curve.tolist()
    domain = evaluate_cross_domain(tmp_path / "fold_a.pt", [tmp_path / "data"], top_k=5)
    assert set(domain.results) == {"a", "b"} and not domain.results["a"].use_segments


def _export_or_skip(checkpoint: Path, out: Path) -> Path:
    onnx_export = pytest.importorskip("pnpgap.export.onnx_export")
    exporter = getattr(onnx_export, "export_checkpoint", None)
    if exporter is None:
        pytest.skip("export.onnx_export.export_checkpoint not available yet")
    return Path(exporter(checkpoint, out))


def test_checkpoint_and_onnx_agree(tmp_path: Path) -> None:
    sequence = load_sequence(_write_sequence(tmp_path / "seq"))
    checkpoint = _checkpoint(tmp_path / "ckpt.pt", seed=3)
    model_path = _export_or_skip(checkpoint, tmp_path / "model.onnx")
    torch_side = checkpoint_embedder(checkpoint)
    onnx_side = onnx_embedder(model_path, threads=1)
    assert onnx_side.preprocess == torch_side.preprocess
    np.testing.assert_allclose(
        compute_descriptors(sequence, torch_side),
        compute_descriptors(sequence, onnx_side),
        atol=1e-4,
    )
    from_torch = evaluate_sequence(sequence, torch_side)
    from_onnx = evaluate_sequence(sequence, onnx_side)
    assert from_torch.num_counted == from_onnx.num_counted > 0
    np.testing.assert_allclose(from_torch.recall_curve, from_onnx.recall_curve, atol=1e-9)


def test_cli_eval_with_checkpoint(tmp_path: Path) -> None:
    sequence = _write_sequence(tmp_path / "seq", count=12)
    checkpoint = _checkpoint(tmp_path / "best.pt")
    out_json = tmp_path / "res.json"
    result = CliRunner().invoke(
        app,
        ["eval", str(sequence), "--checkpoint", str(checkpoint), "--json", str(out_json),
         "--no-progress", "--top-k", "3"],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    payload = json.loads(out_json.read_text())
    assert payload["settings"]["models"] == {"best": "checkpoint"}
    assert len(payload["runs"]["best"]["seq"]["recall_curve"]) == 3
