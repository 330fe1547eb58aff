"""An int8 export never replaces another checkpoint's model with its fp32 reference, and
calibrates on training scans, not on the held-out sequence that judges it."""

from __future__ import annotations

from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")

from pnpgap.export.pipeline import export_model  # noqa: E402

from pnpgap_infer.errors import ModelFileError  # noqa: E402
from pnpgap_infer.meta import file_sha256, read_model_meta  # noqa: E402


def _other_checkpoint(tmp_path: Path) -> Path:
    from pnpgap.training.checkpoint import build_place_model, save_checkpoint

    from pnpgap_infer.contract import PreprocessConfig

    torch.manual_seed(7)
    model = build_place_model("pgap", {}, num_segments=0, slc=False).eval()
    return save_checkpoint(
        tmp_path / "other" / "best.pt",
        model=model,
        model_kind="pgap",
        preprocess=PreprocessConfig(num_points=128, min_points=16),
        train_config={},
        epoch=0,
        metrics={},
    )


def test_int8_export_keeps_an_unrelated_model_at_the_reference_path(
    tmp_path: Path, tiny_checkpoint: Path
) -> None:
    deploy = tmp_path / "deploy"
    old = export_model(_other_checkpoint(tmp_path), deploy / "model.onnx")
    before = file_sha256(old.model_path)
    held_out = tmp_path / "seq"
    held_out.mkdir()
    with pytest.raises(ModelFileError, match=r"model\.onnx.*another model"):
        export_model(
            tiny_checkpoint,
            deploy / "model.int8.onnx",
            precision="int8",
            held_out=held_out,
            calibration=held_out,
        )
    assert file_sha256(old.model_path) == before  # untouched, sidecar too
    assert read_model_meta(old.model_path).checkpoint_sha256 == old.meta.checkpoint_sha256
    assert not (deploy / "model.int8.onnx").exists()


def test_a_model_without_sidecar_at_the_reference_path_is_kept(
    tmp_path: Path, tiny_checkpoint: Path
) -> None:
    deploy = tmp_path / "deploy"
    deploy.mkdir()
    (deploy / "model.onnx").write_bytes(b"someone's model")
    with pytest.raises(ModelFileError, match="no readable sidecar"):
        export_model(
            tiny_checkpoint, deploy / "model.int8.onnx", precision="int8", held_out=tmp_path
        )
    assert (deploy / "model.onnx").read_bytes() == b"someone's model"


def test_int8_calibration_defaults_to_training_data_or_asks(
    tmp_path: Path, tiny_checkpoint: Path
) -> None:
    # The fixture's checkpoint records no training sequence: the export asks for one.
    with pytest.raises(ValueError, match="--calibration"):
        export_model(tiny_checkpoint, tmp_path / "m.int8.onnx", precision="int8", held_out=tmp_path)
    assert not (tmp_path / "m.onnx").exists()
