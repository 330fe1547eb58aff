"""The export chain as a function: file naming, request checks and the result it returns."""

from __future__ import annotations

from pathlib import Path

import pytest
from pnpgap.export.pipeline import (
    EXPORT_PRECISIONS,
    ExportResult,
    check_export_request,
    export_paths,
)


def test_file_naming() -> None:
    ckpt = Path("runs/a/best.pt")
    assert export_paths(ckpt, None, "fp32") == (Path("runs/a/best.onnx"), None)
    assert export_paths(ckpt, Path("d/m.onnx"), "fp32") == (Path("d/m.onnx"), None)
    assert export_paths(ckpt, None, "int8") == (
        Path("runs/a/best.onnx"),
        Path("runs/a/best.int8.onnx"),
    )
    assert export_paths(ckpt, Path("d/model.int8.onnx"), "int8") == (
        Path("d/model.onnx"),
        Path("d/model.int8.onnx"),
    )
    assert export_paths(ckpt, Path("d/x.onnx"), "int8") == (
        Path("d/x.fp32.onnx"),
        Path("d/x.onnx"),
    )


def test_request_checks_name_the_option() -> None:
    assert EXPORT_PRECISIONS == ("fp32", "int8")
    check_export_request("fp32", Path("m.onnx"), None, None)
    check_export_request("int8", None, Path("seq"), Path("calib"))
    for args, option in (
        (("fp16", None, None, None), "--precision"),
        (("fp32", Path("m.bin"), None, None), "--output"),
        (("int8", None, None, None), "--held-out"),
        (("fp32", None, Path("seq"), None), "--held-out"),
        (("fp32", None, None, Path("c")), "--calibration"),
    ):
        with pytest.raises(ValueError, match=option):
            check_export_request(*args)


def test_export_model_returns_what_it_wrote(tmp_path: Path, tiny_checkpoint: Path) -> None:
    from pnpgap.export.pipeline import export_model

    from pnpgap_infer.meta import file_sha256, read_model_meta

    ckpt = tiny_checkpoint
    result = export_model(ckpt, tmp_path / "deploy" / "model.onnx")
    assert isinstance(result, ExportResult)
    assert result.model_path == result.fp32_path == tmp_path / "deploy" / "model.onnx"
    assert result.quantize is None and result.checkpoint == ckpt
    assert result.sidecar_path == tmp_path / "deploy" / "model.json"
    assert result.meta == read_model_meta(result.model_path)
    assert result.meta.precision == "fp32" and result.meta.slc_trained
    assert result.meta.checkpoint_sha256 == file_sha256(ckpt)
    assert result.fp32_parity is not None and 0 <= result.fp32_parity < 1e-4
    with pytest.raises(ValueError, match="--held-out"):
        export_model(ckpt, precision="int8")
    assert not ckpt.with_suffix(".onnx").exists()


def test_sidecars_hold_only_precisions_an_exporter_writes() -> None:
    """Sidecar precision values are exactly what the exporters write (fp16 is never produced)."""
    from pnpgap_infer.meta import PRECISIONS

    assert PRECISIONS == EXPORT_PRECISIONS
