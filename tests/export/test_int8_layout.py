"""The channels-last sums graph: same descriptors, and an int8 graph onnxruntime runs in NHWC."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")
pytest.importorskip("onnxruntime.quantization")

from pnpgap.export.int8_layout import read_sums_weights, write_channels_last_sums  # noqa: E402
from pnpgap.export.onnx_export import export_descriptor  # noqa: E402
from pnpgap.export.quantize import _quantize, quantize_point_sums  # noqa: E402
from pnpgap.training.models.pgap_net import PGAPNet  # noqa: E402

from pnpgap_infer.contract import PreprocessConfig  # noqa: E402
from pnpgap_infer.point_sums import finish_partials, sums_path_for  # noqa: E402

NUM_POINTS = 512


def _export(folder: Path, aggregator: str = "gap+pfi") -> Path:
    torch.manual_seed(11)
    return export_descriptor(
        PGAPNet(aggregator=aggregator).eval(),
        folder / "model.onnx",
        preprocess=PreprocessConfig(num_points=NUM_POINTS, min_points=16),
        model_kind="pgap",
        slc_trained=False,
    )


@pytest.fixture(scope="module")
def sums_graph(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return sums_path_for(_export(tmp_path_factory.mktemp("layout")))


def _scans(count: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (rng.standard_normal((count, NUM_POINTS, 3)) * 8.0).astype(np.float32)


def _descriptors(path: Path, scans: np.ndarray) -> np.ndarray:
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    (partial,) = session.run(None, {"points": scans})
    return finish_partials(partial.astype(np.float64), scans.shape[1], None)


def test_weights_are_read_by_structure(sums_graph: Path) -> None:
    weights = read_sums_weights(sums_graph)
    assert weights is not None
    assert [w.shape for w, _ in weights.layers] == [
        (64, 3),
        (64, 64),
        (64, 64),
        (128, 64),
        (16, 128),
    ]
    assert weights.mean_weight.shape == (16, 256)
    assert weights.gram_weight.shape == (256, 256)
    assert weights.bias.shape == (256,)


@pytest.mark.parametrize("aggregator", ["gap", "pfi"])
def test_other_aggregators_keep_the_exported_layout(tmp_path: Path, aggregator: str) -> None:
    sums = sums_path_for(_export(tmp_path, aggregator))
    assert read_sums_weights(sums) is None
    out = tmp_path / "cl.onnx"
    assert (
        write_channels_last_sums(sums, out, num_points=NUM_POINTS, gram_divisor=None, opset=17)
        is None
    )
    assert not out.exists()


def test_channels_last_copy_gives_the_same_descriptors(sums_graph: Path, tmp_path: Path) -> None:
    out = tmp_path / "cl.onnx"
    parity = write_channels_last_sums(
        sums_graph, out, num_points=NUM_POINTS, gram_divisor=None, opset=17
    )
    assert parity is not None and parity < 1e-5
    scans = _scans(3, seed=4)
    np.testing.assert_allclose(_descriptors(out, scans), _descriptors(sums_graph, scans), atol=1e-5)


def _optimised_ops(path: Path, folder: Path) -> list[str]:
    options = ort.SessionOptions()
    options.optimized_model_filepath = str(folder / "optimised.onnx")
    ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    return [node.op_type for node in onnx.load(str(folder / "optimised.onnx")).graph.node]


def test_int8_channels_last_matches_the_exported_layout_and_drops_the_copies(
    sums_graph: Path, tmp_path: Path
) -> None:
    calibration = _scans(8, seed=1)
    rewritten, exported = tmp_path / "cl.int8.onnx", tmp_path / "as_exported.int8.onnx"
    layout = quantize_point_sums(
        sums_graph, rewritten, calibration, num_points=NUM_POINTS, gram_divisor=None, opset=17
    )
    assert layout == "channels-last"
    _quantize(sums_graph, exported, calibration)
    scans = _scans(4, seed=9)
    # Same ranges, same int8 layers: the two quantised graphs agree to float noise. A Relu
    # dropped by quantisation but read by a later node would show here as a large error.
    cosine = (_descriptors(rewritten, scans) * _descriptors(exported, scans)).sum(axis=1)
    assert np.all(cosine > 0.99999)
    reference = _descriptors(sums_graph, scans)
    assert np.all((_descriptors(rewritten, scans) * reference).sum(axis=1) > 0.99)
    # onnxruntime runs QLinearConv in NHWC: the exported layout needs transposes around the int8
    # layers and a reorder of the fp32 first layer's blocked output; the rewrite keeps only the
    # transpose of the last layer and the one the Gram reads.
    old_ops = _optimised_ops(exported, tmp_path)
    new_ops = _optimised_ops(rewritten, tmp_path)
    assert old_ops.count("QLinearConv") == new_ops.count("QLinearConv") == 4
    assert "ReorderOutput" in old_ops and "ReorderOutput" not in new_ops
    assert new_ops.count("Transpose") <= 2 < old_ops.count("Transpose")
