"""Shared fixtures. Runtime tests must not need torch; training/export tests import it lazily."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from pnpgap_infer import __version__
from pnpgap_infer.contract import DESCRIPTOR_DIM, INPUT_NAME, OUTPUT_NAME, PreprocessConfig
from pnpgap_infer.meta import ModelMeta, file_sha256, write_model_meta

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.fixture
def kitti_scan_path() -> Path:
    """The real HDL-64 scan in ../shared/data; skipped where the shared folder is absent."""
    path = SHARED_DATA / "kitti_000000.bin"
    if not path.is_file():
        pytest.skip(f"{path} not present (only in the developers' and CI checkouts)")
    return path


@pytest.fixture
def synthetic_points() -> npt.NDArray[np.float32]:
    """A small deterministic scan-like cloud: ground ring plus two walls, 4,000 points."""
    rng = np.random.default_rng(7)
    angles = rng.uniform(0, 2 * np.pi, 2000)
    radius = rng.uniform(2, 30, 2000)
    ground = np.stack(
        [radius * np.cos(angles), radius * np.sin(angles), -0.7 + 0.02 * rng.standard_normal(2000)],
        1,
    )
    wall_x = rng.uniform(-20, 20, 2000)
    walls = np.stack(
        [wall_x, np.where(rng.random(2000) < 0.5, -3.0, 3.0), rng.uniform(-0.7, 2.0, 2000)], 1
    )
    return np.concatenate([ground, walls]).astype(np.float32)


def write_corridor(
    root: Path,
    *,
    length: int = 20,
    seed: int = 0,
    window: int = 5,
    world_points: int = 5000,
    radius_m: float = 12.0,
) -> Path:
    """A generic-folder sequence: out and back along a corridor in a random 'orchard' of points.

    ``scans/*.npy`` + ``positions.txt`` + ``segments.txt`` (out = 0, back = 1) +
    ``synth_info.json`` with the evaluation window, so every revisit runs the other way.
    """
    rng = np.random.default_rng(seed)
    world = rng.uniform([-15, -10, 0], [length + 15, 10, 3], size=(world_points, 3))
    xs = np.concatenate([np.arange(length), np.arange(length)[::-1]]).astype(float)
    positions = np.stack([xs, np.zeros_like(xs), np.zeros_like(xs)], 1)
    (root / "scans").mkdir(parents=True)
    for index, position in enumerate(positions):
        near = world[np.linalg.norm(world[:, :2] - position[:2], axis=1) < radius_m] - position
        scan = near + 0.02 * rng.standard_normal(near.shape)
        np.save(root / "scans" / f"{index:06d}.npy", scan.astype(np.float32))
    np.savetxt(root / "positions.txt", positions, fmt="%.3f")
    np.savetxt(root / "segments.txt", (xs >= length / 2).astype(int), fmt="%d")
    (root / "synth_info.json").write_text(json.dumps({"eval_window_frames": window}))
    return root


@pytest.fixture
def make_corridor() -> Callable[..., Path]:
    """Factory fixture: ``make_corridor(root, length=..., seed=..., window=...) -> root``."""
    return write_corridor


# ----------------------------------------------------------------------
# Tiny ONNX descriptor model built with ``onnx.helper`` (no torch, no weights), for every folder.
#
# The graph honours the descriptor contract: input ``points`` (B, N, 3) float32 with dynamic B and
# N, output ``descriptor`` (B, 256) float32 of unit L2 norm. Per point: MatMul(3->16) + Relu, then
# mean over points (order invariant), MatMul(16->256) + bias, L2 normalisation.
#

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
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper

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
        extra={"fixture": "tests/conftest.py"},
    )


@pytest.fixture
def make_tiny_onnx(tmp_path: Path) -> TinyOnnxFactory:
    """Factory: ``make_tiny_onnx(name="model", path=None, **graph_options)`` -> ONNX + sidecar.

    Graph options are those of :func:`build_tiny_onnx`; ``sidecar_*`` keywords override what the
    sidecar states (``sidecar_descriptor_dim``, ``sidecar_input_name``, ``sidecar_output_name``,
    ``sidecar_num_points``), to build deliberate mismatches.
    """

    def factory(
        name: str = "model",
        *,
        path: Path | None = None,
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
            path or tmp_path / f"{name}.onnx",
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


@pytest.fixture
def tiny_checkpoint(tmp_path: Path) -> Path:
    """``tmp_path/run/best.pt``: an untrained PointNetPGAP with SLC, 128-point preprocessing."""
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    from pnpgap.training.checkpoint import build_place_model, save_checkpoint

    model = build_place_model("pgap", {}, num_segments=3, slc=True).eval()
    return save_checkpoint(
        tmp_path / "run" / "best.pt",
        model=model,
        model_kind="pgap",
        preprocess=PreprocessConfig(num_points=128, min_points=16),
        train_config={},
        epoch=0,
        metrics={},
    )
