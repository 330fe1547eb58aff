"""Runtime fixtures: a tiny ONNX descriptor model built with ``onnx.helper`` (no torch, no weights).

The graph honours the descriptor contract: input ``points`` (B, N, 3) float32 with dynamic B and
N, output ``descriptor`` (B, 256) float32 of unit L2 norm. Per point: MatMul(3->16) + Relu, then
mean over points (order invariant), MatMul(16->256) + bias, L2 normalisation.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from pnpgap_infer import __version__
from pnpgap_infer.contract import DESCRIPTOR_DIM, INPUT_NAME, OUTPUT_NAME, PreprocessConfig
from pnpgap_infer.meta import ModelMeta, file_sha256, write_model_meta

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

TINY_NUM_POINTS = 512
TINY_OPSET = 17
TINY_HIDDEN = 16

TinyOnnxFactory = Callable[..., Path]


def build_tiny_onnx(
    path: Path,
    *,
    input_name: str = INPUT_NAME,
    output_name: str = OUTPUT_NAME,
    descriptor_dim: int = DESCRIPTOR_DIM,
    normalise: bool = True,
    fixed_points: int | None = None,
    seed: int = 0,
) -> Path:
    """Write the tiny model to ``path`` (ONNX only, no sidecar) and return ``path``."""
    rng = np.random.default_rng(seed)
    w1 = rng.standard_normal((3, TINY_HIDDEN)).astype(np.float32)
    w2 = rng.standard_normal((TINY_HIDDEN, descriptor_dim)).astype(np.float32)
    b2 = rng.standard_normal(descriptor_dim).astype(np.float32)
    nodes = [
        helper.make_node("MatMul", [input_name, "w1"], ["hidden"]),
        helper.make_node("Relu", ["hidden"], ["active"]),
        helper.make_node("ReduceMean", ["active"], ["pooled"], axes=[1], keepdims=0),
        helper.make_node("MatMul", ["pooled", "w2"], ["projected"]),
        helper.make_node("Add", ["projected", "b2"], ["raw" if normalise else output_name]),
    ]
    if normalise:
        nodes += [
            helper.make_node("ReduceL2", ["raw"], ["norm"], axes=[1], keepdims=1),
            helper.make_node("Max", ["norm", "eps"], ["safe_norm"]),
            helper.make_node("Div", ["raw", "safe_norm"], [output_name]),
        ]
    initializers = [
        numpy_helper.from_array(w1, "w1"),
        numpy_helper.from_array(w2, "w2"),
        numpy_helper.from_array(b2, "b2"),
        numpy_helper.from_array(np.array([1e-12], dtype=np.float32), "eps"),
    ]
    graph = helper.make_graph(
        nodes,
        "tiny_descriptor",
        [
            helper.make_tensor_value_info(
                input_name, TensorProto.FLOAT, ["B", fixed_points or "N", 3]
            )
        ],
        [helper.make_tensor_value_info(output_name, TensorProto.FLOAT, ["B", descriptor_dim])],
        initializers,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", TINY_OPSET)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(model, str(path))
    return path


def tiny_meta(
    onnx_path: Path,
    *,
    input_name: str = INPUT_NAME,
    output_name: str = OUTPUT_NAME,
    descriptor_dim: int = DESCRIPTOR_DIM,
    num_points: int = TINY_NUM_POINTS,
) -> ModelMeta:
    """A sidecar describing ``onnx_path`` as it is on disk now."""
    return ModelMeta(
        descriptor_dim=descriptor_dim,
        num_points=num_points,
        input_name=input_name,
        output_name=output_name,
        opset=TINY_OPSET,
        preprocess=PreprocessConfig(num_points=num_points, min_points=16),
        model_kind="tiny",
        onnx_sha256=file_sha256(onnx_path),
        pnpgap_version=__version__,
        parity_max_abs_error=0.0,
        extra={"fixture": "tests/runtime/conftest.py"},
    )


@pytest.fixture
def make_tiny_onnx(tmp_path: Path) -> TinyOnnxFactory:
    """Factory: ``make_tiny_onnx(name="model", **graph_options) -> model.onnx`` with its sidecar.

    Graph options are those of :func:`build_tiny_onnx`; ``sidecar_*`` keywords override what the
    sidecar states (``sidecar_descriptor_dim``, ``sidecar_input_name``, ``sidecar_output_name``,
    ``sidecar_num_points``), to build deliberate mismatches.
    """

    def factory(
        name: str = "model",
        *,
        input_name: str = INPUT_NAME,
        output_name: str = OUTPUT_NAME,
        descriptor_dim: int = DESCRIPTOR_DIM,
        normalise: bool = True,
        fixed_points: int | None = None,
        seed: int = 0,
        sidecar_input_name: str | None = None,
        sidecar_output_name: str | None = None,
        sidecar_descriptor_dim: int | None = None,
        sidecar_num_points: int = TINY_NUM_POINTS,
    ) -> Path:
        onnx_path = build_tiny_onnx(
            tmp_path / f"{name}.onnx",
            input_name=input_name,
            output_name=output_name,
            descriptor_dim=descriptor_dim,
            normalise=normalise,
            fixed_points=fixed_points,
            seed=seed,
        )
        meta = tiny_meta(
            onnx_path,
            input_name=sidecar_input_name or input_name,
            output_name=sidecar_output_name or output_name,
            descriptor_dim=sidecar_descriptor_dim or descriptor_dim,
            num_points=sidecar_num_points,
        )
        write_model_meta(meta, onnx_path)
        return onnx_path

    return factory


@pytest.fixture
def tiny_onnx_model(make_tiny_onnx: TinyOnnxFactory) -> Path:
    """``tmp_path/model.onnx`` + ``model.json``: contract names, dynamic B and N, num_points 512."""
    return make_tiny_onnx()
