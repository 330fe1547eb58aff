"""``pnpgap export``: exit codes, the summary, clear one-line errors, the no-torch hint."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pnpgap_infer.cli import app

runner = CliRunner()


@pytest.fixture
def checkpoint(tiny_checkpoint: Path) -> Path:
    return tiny_checkpoint


def test_export_writes_model_and_prints_summary(checkpoint: Path, tmp_path: Path) -> None:
    out = tmp_path / "deploy" / "model.onnx"
    result = runner.invoke(app, ["export", str(checkpoint), "-o", str(out)])
    assert result.exit_code == 0, result.output
    assert out.is_file() and out.with_suffix(".json").is_file()
    assert "parity" in result.output
    assert "head stripped" in result.output

    from pnpgap_infer.meta import file_sha256, read_model_meta

    meta = read_model_meta(out)
    assert meta.checkpoint_sha256 == file_sha256(checkpoint)
    assert meta.onnx_sha256[:16] in result.output.replace("\n", "")


def test_default_output_beside_checkpoint(checkpoint: Path) -> None:
    result = runner.invoke(app, ["export", str(checkpoint)])
    assert result.exit_code == 0, result.output
    assert checkpoint.with_suffix(".onnx").is_file()


def test_bad_options(checkpoint: Path, tmp_path: Path) -> None:
    result = runner.invoke(app, ["export", str(checkpoint), "--precision", "fp16"])
    assert result.exit_code == 2
    assert "fp32" in result.output
    result = runner.invoke(app, ["export", str(checkpoint), "--precision", "int8"])
    assert result.exit_code == 2
    assert "--held-out" in result.output
    result = runner.invoke(app, ["export", str(checkpoint), "--held-out", str(tmp_path)])
    assert result.exit_code == 2
    assert "int8" in result.output
    result = runner.invoke(app, ["export", str(checkpoint), "-o", str(tmp_path / "m.bin")])
    assert result.exit_code == 2
    assert ".onnx" in result.output
    result = runner.invoke(app, ["export", str(tmp_path / "missing.pt")])
    assert result.exit_code == 2


def test_corrupt_checkpoint_is_one_line_error(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    bad = tmp_path / "broken.pt"
    bad.write_bytes(b"\x00not a checkpoint")
    result = runner.invoke(app, ["export", str(bad)])
    assert result.exit_code == 1
    assert "broken.pt" in result.output
    assert "Traceback" not in result.output
    assert not (tmp_path / "broken.onnx").exists()


def test_without_torch_names_the_extra(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    ckpt = tmp_path / "any.pt"
    ckpt.write_bytes(b"x")
    monkeypatch.setitem(sys.modules, "torch", None)  # makes `import torch` raise ImportError
    result = runner.invoke(app, ["export", str(ckpt)])
    assert result.exit_code == 1
    assert "pip install -e '.[export]'" in " ".join(result.output.split())
    assert "torch==2.13.0+cpu" in result.output


def test_int8_export_reports_recall(checkpoint: Path, tmp_path: Path) -> None:
    pytest.importorskip("onnxruntime.quantization")
    import numpy as np

    rng = np.random.default_rng(0)
    world = rng.uniform([-15, -10, 0], [30, 10, 3], size=(3000, 3))
    xs = np.concatenate([np.arange(10), np.arange(10)[::-1]]).astype(float)
    sequence = tmp_path / "held_out"
    (sequence / "scans").mkdir(parents=True)
    for index, x in enumerate(xs):
        near = world[np.linalg.norm(world[:, :2] - [x, 0.0], axis=1) < 10.0] - [x, 0.0, 0.0]
        np.save(sequence / "scans" / f"{index:06d}.npy", near.astype(np.float32))
    np.savetxt(sequence / "positions.txt", np.stack([xs, 0 * xs, 0 * xs], 1), fmt="%.3f")
    (sequence / "synth_info.json").write_text('{"eval_window_frames": 4}')
    out = tmp_path / "deploy" / "model.int8.onnx"
    result = runner.invoke(
        app,
        [
            "export",
            str(checkpoint),
            "-o",
            str(out),
            "--precision",
            "int8",
            "--held-out",
            str(sequence),
            "--calibrate-on-held-out",
        ],
    )
    assert result.exit_code == 0, result.output
    assert out.is_file() and (tmp_path / "deploy" / "model.onnx").is_file()
    assert "Recall@1" in result.output and "int8" in result.output


def test_num_points_sets_the_inference_point_count(checkpoint: Path, tmp_path: Path) -> None:
    import numpy as np

    from pnpgap_infer.meta import read_model_meta
    from pnpgap_infer.preprocess import preprocess_scan
    from pnpgap_infer.runtime import DescriptorModel

    trained = read_model_meta(runner_export(checkpoint, tmp_path / "a.onnx")).num_points
    out = runner_export(checkpoint, tmp_path / "b.onnx", "--num-points", str(trained * 3))
    meta = read_model_meta(out)
    assert meta.num_points == trained * 3
    assert meta.extra["training_num_points"] == trained
    model = DescriptorModel.from_files(out)
    assert model.num_points == trained * 3
    scan = np.random.default_rng(0).uniform(-20, 20, (5000, 3)).astype(np.float32)
    points = preprocess_scan(scan, model.preprocess)
    assert points.shape == (trained * 3, 3)
    descriptor = model.embed(points[None])[0]
    assert np.isfinite(descriptor).all()
    assert np.linalg.norm(descriptor) == pytest.approx(1.0, abs=1e-5)
    result = runner.invoke(app, ["export", str(checkpoint), "--num-points", "0"])
    assert result.exit_code == 2 and "--num-points" in result.output


def runner_export(checkpoint: Path, out: Path, *extra: str) -> Path:
    result = runner.invoke(app, ["export", str(checkpoint), "-o", str(out), *extra])
    assert result.exit_code == 0, result.output
    return out
