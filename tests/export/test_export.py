"""Export of random-init descriptor networks: structure, SLC stripping, sidecar, parity, atomic."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")

from pnpgap.export import onnx_export  # noqa: E402
from pnpgap.export.onnx_export import export_checkpoint, export_descriptor, fold_batchnorm  # noqa: E402
from pnpgap.export.verify import parity_shapes  # noqa: E402
from pnpgap.training.models.pgap_net import PGAPNet  # noqa: E402
from pnpgap.training.models.place_model import PlaceModel  # noqa: E402
from pnpgap.training.models.slc_head import SLCHead  # noqa: E402
from torch import nn  # noqa: E402

from pnpgap_infer.contract import PreprocessConfig  # noqa: E402
from pnpgap_infer.errors import ModelContractError  # noqa: E402
from pnpgap_infer.meta import file_sha256, read_model_meta  # noqa: E402
from pnpgap_infer.runtime import DescriptorModel  # noqa: E402

NUM_POINTS = 256
PREPROCESS = PreprocessConfig(num_points=NUM_POINTS, min_points=16)


def _random_pgap(aggregator: str = "gap+pfi", seed: int = 0) -> PGAPNet:
    """Random weights and non-trivial BN statistics, so folding errors would show."""
    torch.manual_seed(seed)
    net = PGAPNet(aggregator=aggregator)
    for module in net.modules():
        if isinstance(module, nn.BatchNorm1d):
            with torch.no_grad():
                module.running_mean.uniform_(-0.5, 0.5)
                module.running_var.uniform_(0.5, 2.0)
                module.weight.uniform_(0.5, 1.5)
                module.bias.uniform_(-0.2, 0.2)
    return net.eval()


def _scans(count: int, points: int = NUM_POINTS, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (rng.standard_normal((count, points, 3)) * 10.0).astype(np.float32)


def _torch_descriptors(net: nn.Module, scans: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return net(torch.from_numpy(scans)).numpy()


@pytest.fixture(scope="module")
def slc_export(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, PlaceModel]:
    """A PlaceModel with an SLC head, exported once for the structural tests."""
    model = PlaceModel(_random_pgap(), SLCHead(num_segments=5)).eval()
    out = tmp_path_factory.mktemp("export") / "model.onnx"
    export_descriptor(
        model.descriptor,
        out,
        preprocess=PREPROCESS,
        model_kind="pgap",
        slc_trained=True,
        checkpoint_sha256="ab" * 32,
    )
    return out, model


def test_one_output_and_no_slc_weights(slc_export: tuple[Path, PlaceModel]) -> None:
    path, model = slc_export
    graph = onnx.load(str(path)).graph
    assert [node.name for node in graph.input] == ["points"]
    assert [node.name for node in graph.output] == ["descriptor"]
    in_dims = [d.dim_param or d.dim_value for d in graph.input[0].type.tensor_type.shape.dim]
    out_dims = [d.dim_param or d.dim_value for d in graph.output[0].type.tensor_type.shape.dim]
    assert in_dims == ["batch", "points", 3]
    assert out_dims == ["batch", 256]
    stored = sum(int(np.prod(init.dims)) for init in graph.initializer if len(init.dims) > 0)
    descriptor_params = sum(p.numel() for p in model.descriptor.parameters())
    bn_affine = sum(
        m.weight.numel() + m.bias.numel()
        for m in model.descriptor.modules()
        if isinstance(m, nn.BatchNorm1d)
    )
    # Folding removes exactly the BN affine parameters; every SLC weight is absent.
    assert stored == descriptor_params - bn_affine
    slc_shapes = {tuple(p.shape) for p in model.slc_head.parameters()}
    assert (5, 64) in slc_shapes
    assert all(tuple(init.dims) not in {(5, 64), (64, 256)} for init in graph.initializer)
    assert not [init.name for init in graph.initializer if "slc" in init.name.lower()]
    assert not [n.op_type for n in graph.node if n.op_type == "BatchNormalization"]


def test_sidecar_fields(slc_export: tuple[Path, PlaceModel]) -> None:
    path, _ = slc_export
    meta = read_model_meta(path)
    assert meta.onnx_sha256 == file_sha256(path)
    assert meta.slc_trained is True
    assert meta.model_kind == "pgap"
    assert meta.checkpoint_sha256 == "ab" * 32
    assert meta.descriptor_dim == 256
    assert meta.num_points == NUM_POINTS
    assert meta.preprocess == PREPROCESS
    assert meta.opset == 17
    assert meta.precision == "fp32"
    assert meta.parity_max_abs_error is not None and meta.parity_max_abs_error < 1e-4
    assert meta.extra["bn_folded"] == 5
    assert meta.extra["layout"] == "conv1x1-nchw"
    props = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    assert props["pnpgap_descriptor_dim"] == "256"
    assert not list(path.parent.glob(".*"))  # no temp files left


def test_runtime_matches_torch(slc_export: tuple[Path, PlaceModel]) -> None:
    path, model = slc_export
    runtime = DescriptorModel.from_files(path, threads=1)
    scans = _scans(4, seed=1)
    descriptors = runtime.embed(scans)
    np.testing.assert_allclose(descriptors, _torch_descriptors(model.descriptor, scans), atol=1e-4)
    np.testing.assert_allclose(np.linalg.norm(descriptors, axis=1), 1.0, atol=1e-5)
    singles = np.stack([runtime.embed_one(scan) for scan in scans])
    np.testing.assert_allclose(singles, descriptors, atol=1e-6)
    shuffled = scans[0][np.random.default_rng(2).permutation(NUM_POINTS)]
    np.testing.assert_allclose(runtime.embed_one(shuffled), descriptors[0], atol=1e-5)
    # the point axis is dynamic: a non-default count also matches torch
    other = _scans(2, points=NUM_POINTS + 37, seed=3)
    np.testing.assert_allclose(
        runtime.embed(other), _torch_descriptors(model.descriptor, other), atol=1e-4
    )


@pytest.mark.parametrize("aggregator", ["gap", "pfi", "mac", "gem"])
def test_other_aggregators_export(tmp_path: Path, aggregator: str) -> None:
    net = _random_pgap(aggregator)
    out = export_descriptor(
        net, tmp_path / "m.onnx", preprocess=PREPROCESS, model_kind="pgap", slc_trained=False
    )
    scans = _scans(2, seed=4)
    got = DescriptorModel.from_files(out, threads=1).embed(scans)
    np.testing.assert_allclose(got, _torch_descriptors(net, scans), atol=1e-4)


def test_authors_fixed_gram_divisor(tmp_path: Path) -> None:
    torch.manual_seed(1)
    net = PGAPNet(gram_divisor=9999.0).eval()
    out = export_descriptor(
        net, tmp_path / "a.onnx", preprocess=PREPROCESS, model_kind="pgap", slc_trained=True
    )
    scans = _scans(2, points=NUM_POINTS + 5, seed=6)
    got = DescriptorModel.from_files(out, threads=1).embed(scans)
    np.testing.assert_allclose(got, _torch_descriptors(net, scans), atol=1e-4)


class _GenericDescriptor(nn.Module):
    """Not a PGAPNet: exported as-is, with its Linear + BatchNorm1d pair still folded."""

    def __init__(self) -> None:
        super().__init__()
        self.head = nn.Sequential(
            nn.Linear(3, 32), nn.BatchNorm1d(32), nn.ReLU(), nn.Linear(32, 256)
        )

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return nn.functional.normalize(self.head(points.amax(dim=1)), dim=-1)


def test_generic_module_exports_as_is(tmp_path: Path) -> None:
    torch.manual_seed(2)
    net = _GenericDescriptor().eval()
    with torch.no_grad():
        net.head[1].running_mean.uniform_(-1, 1)
    out = export_descriptor(
        net, tmp_path / "g.onnx", preprocess=PREPROCESS, model_kind="test", slc_trained=False
    )
    meta = read_model_meta(out)
    assert meta.extra["layout"] == "as-is" and meta.extra["bn_folded"] == 1
    scans = _scans(3, seed=7)
    got = DescriptorModel.from_files(out, threads=1).embed(scans)
    np.testing.assert_allclose(got, _torch_descriptors(net, scans), atol=1e-4)


def test_full_size_parity_at_10k_points(tmp_path: Path) -> None:
    out = export_descriptor(
        _random_pgap(seed=3),
        tmp_path / "full.onnx",
        preprocess=PreprocessConfig(),
        model_kind="pgap",
        slc_trained=False,
    )
    meta = read_model_meta(out)
    assert meta.num_points == 10_000
    assert meta.parity_max_abs_error is not None and meta.parity_max_abs_error < 1e-4
    assert (3, 10_000) in parity_shapes(10_000)


def test_fold_batchnorm_is_exact_and_leaves_original(tmp_path: Path) -> None:
    net = _random_pgap()
    net.train()
    folded, count = fold_batchnorm(net)
    assert count == 5
    assert not any(isinstance(m, nn.BatchNorm1d) for m in folded.modules())
    assert any(isinstance(m, nn.BatchNorm1d) for m in net.modules())
    assert net.training  # caller's module untouched
    scans = torch.from_numpy(_scans(2))
    net.eval()
    with torch.no_grad():
        torch.testing.assert_close(folded(scans), net(scans), atol=1e-6, rtol=0)


class _FrozenCount(nn.Module):
    """A bad export candidate: ``float(n)`` becomes a trace constant, so only one N is right."""

    def __init__(self) -> None:
        super().__init__()
        self.fc = nn.Linear(3, 256)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        n = points.shape[1]
        mean = points.sum(dim=1) / float(n)
        return nn.functional.normalize(self.fc(mean) + 1.0, dim=-1)


def test_failing_parity_leaves_no_file(tmp_path: Path) -> None:
    out = tmp_path / "bad.onnx"
    with pytest.raises(ModelContractError, match="not below 1e-04"):
        export_descriptor(
            _FrozenCount(), out, preprocess=PREPROCESS, model_kind="test", slc_trained=False
        )
    assert list(tmp_path.iterdir()) == []


def test_failing_parity_keeps_previous_export(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = export_descriptor(
        _random_pgap(),
        tmp_path / "m.onnx",
        preprocess=PREPROCESS,
        model_kind="pgap",
        slc_trained=False,
    )
    sums = tmp_path / "m.sums.onnx"
    before = out.read_bytes(), out.with_suffix(".json").read_text(), sums.read_bytes()
    real_verify = onnx_export.verify_export

    def strict_verify(descriptor: nn.Module, onnx_path: Path, *, num_points: int) -> float:
        return real_verify(descriptor, onnx_path, num_points=num_points, tolerance=0.0)

    monkeypatch.setattr(onnx_export, "verify_export", strict_verify)
    with pytest.raises(ModelContractError):
        export_descriptor(
            _random_pgap(seed=9), out, preprocess=PREPROCESS, model_kind="pgap", slc_trained=False
        )
    assert (out.read_bytes(), out.with_suffix(".json").read_text(), sums.read_bytes()) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.json", "m.onnx", "m.sums.onnx"]


def test_bad_arguments(tmp_path: Path) -> None:
    net = _random_pgap()
    with pytest.raises(ValueError, match="precision"):
        export_descriptor(
            net,
            tmp_path / "m.onnx",
            preprocess=PREPROCESS,
            model_kind="pgap",
            slc_trained=False,
            precision="int8",
        )
    with pytest.raises(ValueError, match=r"\.onnx"):
        export_descriptor(
            net, tmp_path / "m.bin", preprocess=PREPROCESS, model_kind="pgap", slc_trained=False
        )


def test_export_checkpoint_strips_slc(tmp_path: Path) -> None:
    from pnpgap.training.checkpoint import build_place_model, save_checkpoint

    model = build_place_model("pgap", {}, num_segments=4, slc=True).eval()
    ckpt = save_checkpoint(
        tmp_path / "best.pt",
        model=model,
        model_kind="pgap",
        preprocess=PREPROCESS,
        train_config={},
        epoch=3,
        metrics={},
    )
    out = export_checkpoint(ckpt)
    assert out == tmp_path / "best.onnx"
    meta = read_model_meta(out)
    assert meta.checkpoint_sha256 == file_sha256(ckpt)
    assert meta.slc_trained is True
    assert meta.extra["checkpoint_source"] == "pnpgap"
    graph = onnx.load(str(out)).graph
    assert [node.name for node in graph.output] == ["descriptor"]
    assert all(tuple(init.dims) != (4, 64) for init in graph.initializer)
    scans = _scans(2, seed=5)
    np.testing.assert_allclose(
        DescriptorModel.from_files(out, threads=1).embed(scans),
        _torch_descriptors(model.descriptor, scans),
        atol=1e-4,
    )
