"""int8 export: kept only when held-out Recall@1 stays within 1 point of fp32, else refused."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")
pytest.importorskip("onnxruntime.quantization")

from pnpgap.export.onnx_export import export_descriptor  # noqa: E402
from pnpgap.export.quantize import quantize_int8  # noqa: E402
from pnpgap.training.models.pgap_net import PGAPNet  # noqa: E402

from pnpgap_infer.contract import PreprocessConfig  # noqa: E402
from pnpgap_infer.errors import ModelContractError  # noqa: E402
from pnpgap_infer.meta import read_model_meta  # noqa: E402
from pnpgap_infer.runtime import DescriptorModel  # noqa: E402

NUM_POINTS = 256


@pytest.fixture(scope="module")
def fp32_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    folder = tmp_path_factory.mktemp("q")
    return export_descriptor(
        PGAPNet().eval(),
        folder / "model.onnx",
        preprocess=PreprocessConfig(num_points=NUM_POINTS, min_points=16),
        model_kind="pgap",
        slc_trained=False,
    )


def test_int8_kept_with_recall_report(
    make_corridor: Callable[..., Path], fp32_model: Path, tmp_path: Path
) -> None:
    sequence = make_corridor(
        tmp_path / "held_out", length=12, window=4, world_points=3000, radius_m=10.0
    )
    calibration = make_corridor(
        tmp_path / "train", length=12, window=4, world_points=3000, radius_m=10.0, seed=5
    )
    report = quantize_int8(
        fp32_model, sequence, tmp_path / "model.int8.onnx", calibration=calibration
    )
    assert report.path.is_file()
    assert report.num_queries > 0
    assert report.drop_pp <= 1.0
    assert report.drop_pp == pytest.approx(
        (report.recall_at_1_fp32 - report.recall_at_1_int8) * 100
    )
    meta = read_model_meta(report.path)
    assert meta.precision == "int8"
    assert meta.extra["recall_at_1_int8"] == report.recall_at_1_int8
    assert meta.extra["quantized_from_onnx_sha256"] == read_model_meta(fp32_model).onnx_sha256
    assert meta.extra["calibration_sequence"] == str(calibration)
    int8 = DescriptorModel.from_files(report.path, threads=1)
    fp32 = DescriptorModel.from_files(fp32_model, threads=1)
    scans = (np.random.default_rng(1).standard_normal((2, NUM_POINTS, 3)) * 5).astype(np.float32)
    cosine = (int8.embed(scans) * fp32.embed(scans)).sum(axis=1)
    assert np.all(cosine > 0.99)
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "held_out",
        "model.int8.json",
        "model.int8.onnx",
        "model.int8.sums.onnx",
        "train",
    ]
    choice = meta.extra["precision_choice"]
    assert choice["recommended"] in ("fp32", "int8") and choice["fp32_ms_per_batch"] > 0
    assert choice["recommended"] == report.recommended
    assert meta.extra["point_sums"]["file"] == "model.int8.sums.onnx"
    assert int8.point_chunked
    # Each quantised Conv absorbs its Relu: one Quantize per int8 layer input and one for the
    # last output, no requantise pass (Dequantize + Quantize) between a Conv-output and a
    # Relu-output range.
    import onnx

    assert meta.extra["int8_sums_layout"] == "channels-last"
    for name in ("model.int8.onnx", "model.int8.sums.onnx"):
        graph = onnx.load(str(tmp_path / name)).graph
        ops = [node.op_type for node in graph.node]
        dequantised = {node.output[0] for node in graph.node if node.op_type == "DequantizeLinear"}
        int8_convs = [n for n in graph.node if n.op_type == "Conv" and n.input[1] in dequantised]
        assert len(int8_convs) == 4, name  # the first layer reads coordinates and stays fp32
        assert ops.count("Relu") <= 1, name  # only the fp32 first layer's
        assert ops.count("QuantizeLinear") <= len(int8_convs) + 1, name


def test_int8_refused_when_recall_drops(
    make_corridor: Callable[..., Path],
    fp32_model: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import pnpgap.training.evaluation.runner as runner

    def fake_evaluate(sequence: object, embedder: object, *, descriptors: object) -> object:
        is_int8 = "int8" in str(getattr(embedder, "name", ""))
        return SimpleNamespace(recall_at_1=0.80 if is_int8 else 0.90, num_counted=10)

    monkeypatch.setattr(runner, "evaluate_sequence", fake_evaluate)
    sequence = make_corridor(
        tmp_path / "held_out", length=12, window=4, world_points=3000, radius_m=10.0
    )
    out = tmp_path / "model.int8.onnx"
    with pytest.raises(ModelContractError, match=r"10\.00 points below fp32"):
        quantize_int8(fp32_model, sequence, out, calibrate_on_held_out=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["held_out"]


def test_int8_rejects_bad_arguments(
    make_corridor: Callable[..., Path], fp32_model: Path, tmp_path: Path
) -> None:
    sequence = make_corridor(
        tmp_path / "held_out", length=12, window=4, world_points=3000, radius_m=10.0
    )
    with pytest.raises(ValueError, match=r"new \.onnx path"):
        quantize_int8(fp32_model, sequence, fp32_model, calibrate_on_held_out=True)
    with pytest.raises(ValueError, match="max_drop_pp"):
        quantize_int8(fp32_model, sequence, max_drop_pp=-1.0, calibrate_on_held_out=True)


def test_int8_refuses_calibration_on_the_judged_sequence(
    make_corridor: Callable[..., Path], fp32_model: Path, tmp_path: Path
) -> None:
    sequence = make_corridor(
        tmp_path / "held_out", length=12, window=4, world_points=3000, radius_m=10.0
    )
    out = tmp_path / "model.int8.onnx"
    with pytest.raises(ValueError, match="--calibration"):
        quantize_int8(fp32_model, sequence, out)
    # The same folder spelled differently is still the held-out sequence.
    with pytest.raises(ValueError, match="--calibrate-on-held-out"):
        quantize_int8(fp32_model, sequence, out, calibration=tmp_path / "." / "held_out")
    assert not out.exists()
