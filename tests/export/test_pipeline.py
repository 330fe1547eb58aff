"""The export chain as a function: file naming, request checks and the result it returns."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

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
    assert export_paths(ckpt, None, "auto") == (
        Path("runs/a/best.onnx"),
        Path("runs/a/best.int8.onnx"),
    )
    assert export_paths(ckpt, Path("d/m.onnx"), "auto") == (
        Path("d/m.onnx"),
        Path("d/m.int8.onnx"),
    )


def test_request_checks_name_the_option() -> None:
    assert EXPORT_PRECISIONS == ("fp32", "int8", "auto")
    check_export_request("fp32", Path("m.onnx"), None, None)
    check_export_request("auto", None, Path("seq"), None)
    check_export_request("int8", None, Path("seq"), Path("calib"))
    for args, option in (
        (("fp16", None, None, None), "--precision"),
        (("fp32", Path("m.bin"), None, None), "--output"),
        (("int8", None, None, None), "--held-out"),
        (("auto", None, None, None), "--held-out"),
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

    assert tuple(p for p in EXPORT_PRECISIONS if p != "auto") == PRECISIONS


@pytest.mark.parametrize("measured", ["fp32", "int8"])
def test_auto_deploys_the_precision_measured_faster_here(
    tmp_path: Path,
    tiny_checkpoint: Path,
    make_corridor: Callable[..., Path],
    monkeypatch: pytest.MonkeyPatch,
    measured: str,
) -> None:
    import pnpgap.export.quantize as quantize
    from pnpgap.export.pipeline import export_model
    from pnpgap.export.speed import measure_precisions

    from pnpgap_infer.meta import read_model_meta

    seen: dict[str, Any] = {}

    def measure(fp32: Path, int8: Path, scans: Any, **kwargs: Any) -> dict[str, Any]:
        seen.update(measure_precisions(fp32, int8, scans, **kwargs))
        return {**seen, "recommended": measured}

    monkeypatch.setattr(quantize, "measure_precisions", measure)
    held = make_corridor(tmp_path / "held", length=12, window=4, world_points=3000, radius_m=10.0)
    calib = make_corridor(
        tmp_path / "train", length=12, window=4, world_points=3000, radius_m=10.0, seed=5
    )
    result = export_model(
        tiny_checkpoint, tmp_path / "m.onnx", precision="auto", held_out=held, calibration=calib
    )
    assert result.model_path.name == ("m.int8.onnx" if measured == "int8" else "m.onnx")
    assert seen["fp32_ms_per_batch"] > 0 and seen["int8_ms_per_batch"] > 0 and seen["cpu"]
    for path in (tmp_path / "m.onnx", tmp_path / "m.int8.onnx"):
        choice = read_model_meta(path).extra["precision_choice"]
        assert choice["recommended"] == measured
        assert choice["fp32_ms_per_batch"] == seen["fp32_ms_per_batch"]
