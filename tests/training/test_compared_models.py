"""The compared models: contract (shape, unit norm), invariances, parameter counts, sparse conv."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

import torch.nn.functional as F  # noqa: E402
from pnpgap.training.models.logg3d import (  # noqa: E402
    LOGG3D,
    SparseConv3d,
    SparseVoxels,
    _Context,
    second_order_pool,
)
from pnpgap.training.models.logg3d import REFERENCE_PARAMS as LOGG3D_REFERENCE  # noqa: E402
from pnpgap.training.models.overlap_transformer import (  # noqa: E402
    REFERENCE_PARAMS as OT_REFERENCE,
)
from pnpgap.training.models.overlap_transformer import (  # noqa: E402
    UNUSED_REFERENCE_LAYERS,
    OverlapTransformer,
    bev_image,
    range_image,
    sensor_range_geometry,
)
from pnpgap.training.models.pointnetvlad import PointNetVLAD  # noqa: E402
from pnpgap.training.models.registry import build_descriptor_model  # noqa: E402

# Small configurations keep the forward passes to milliseconds on a shared 2-core CPU.
TINY = {
    "pointnetvlad": {"local_dim": 64, "clusters": 8},
    "overlap_transformer": {"width": 60},
    "logg3d": {"voxel_size_m": 0.5},
}


def _count(model: torch.nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def _cloud(batch: int, points: int, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    scale = torch.tensor([15.0, 15.0, 1.5])
    return (torch.randn(batch, points, 3, generator=gen) * scale).float()


@pytest.fixture(autouse=True)
def _one_thread() -> object:
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _grads_after_a_step(model: torch.nn.Module, points: torch.Tensor) -> dict[str, float]:
    """|grad| sum of every parameter at the second backward (the first step moves any
    zero-initialised last layer, so the layers before it can get a gradient)."""
    optimizer = torch.optim.SGD(model.parameters(), lr=0.1)
    target = torch.randn(points.shape[0], 256, generator=torch.Generator().manual_seed(1))
    for _ in range(2):
        optimizer.zero_grad()
        (model(points) * target).sum().backward()
        if _ == 0:
            optimizer.step()
    return {
        name: 0.0 if p.grad is None else float(p.grad.abs().sum())
        for name, p in model.named_parameters()
    }


@pytest.mark.parametrize("kind", sorted(TINY))
def test_output_shape_unit_norm_and_gradients(kind: str) -> None:
    torch.manual_seed(0)
    model = build_descriptor_model(kind, TINY[kind])
    points = _cloud(3, 200)
    model.train()
    descriptors = model(points)
    assert descriptors.shape == (3, model.descriptor_dim) == (3, 256)
    assert torch.isfinite(descriptors).all()
    torch.testing.assert_close(descriptors.norm(dim=1), torch.ones(3), atol=1e-5, rtol=0)
    # Every parameter of every module learns, not just some of them.
    dead = [name for name, total in _grads_after_a_step(model, points).items() if total == 0]
    assert dead == []
    model.eval()
    with torch.no_grad():
        single = model(points[:1])
    assert single.shape == (1, 256)


def test_pointnetvlad_authors_tnet_init_only_moves_the_last_bias() -> None:
    torch.manual_seed(0)
    model = PointNetVLAD(local_dim=64, clusters=8, tnet_init="authors").train()
    grads = _grads_after_a_step(model, _cloud(3, 200))
    tnet = {n: g for n, g in grads.items() if "tnet" in n}
    assert {n for n, g in tnet.items() if g > 0} == {
        "input_tnet.transform.bias",
        "feature_tnet.transform.bias",
    }
    # Uy & Lee's init zeroes only the last transform layer: the rest keeps torch's init.
    ours = PointNetVLAD(local_dim=64, clusters=8)
    assert ours.hparams()["tnet_init"] == "uy-lee"
    for tnet_module in (ours.input_tnet, ours.feature_tnet):
        assert tnet_module is not None
        assert all(float(p.detach().abs().sum()) == 0 for p in tnet_module.transform.parameters())
        assert float(tnet_module.pointwise[0].weight.detach().abs().sum()) > 0
        assert float(tnet_module.head[0].weight.detach().abs().sum()) > 0
    with pytest.raises(ValueError, match="tnet_init"):
        PointNetVLAD(tnet_init="zeros")


@pytest.mark.parametrize("kind", sorted(TINY))
def test_hparams_rebuild_the_same_model(kind: str) -> None:
    model = build_descriptor_model(kind, TINY[kind])
    rebuilt = build_descriptor_model(kind, model.hparams())
    assert rebuilt.hparams() == model.hparams()
    assert _count(rebuilt) == _count(model)


@pytest.mark.parametrize("kind", sorted(TINY))
def test_point_order_does_not_change_the_descriptor(kind: str) -> None:
    torch.manual_seed(1)
    model = build_descriptor_model(kind, TINY[kind]).eval()
    points = _cloud(2, 300, seed=3)
    perm = torch.randperm(300, generator=torch.Generator().manual_seed(4))
    with torch.no_grad():
        torch.testing.assert_close(model(points[:, perm]), model(points), atol=1e-5, rtol=0)


def test_eval_batch_equals_single_scans() -> None:
    torch.manual_seed(2)
    model = LOGG3D(voxel_size_m=0.5).eval()
    points = _cloud(2, 250, seed=5)
    with torch.no_grad():
        batch = model(points)
        singles = torch.cat([model(points[i : i + 1]) for i in range(2)])
    torch.testing.assert_close(batch, singles, atol=1e-4, rtol=0)


# ------------------------------------------------------------------ parameter counts (full size)
def test_pointnetvlad_full_size_matches_reference_exactly() -> None:
    # Reference (shared notes, section h): 19,787,081; paper: 19.8 M.
    assert _count(PointNetVLAD()) == 19_787_081


# The authors' featureExtracter (BEV factory: channels=3) as its forward uses it: parameter
# name -> (our parameter name, shape). Read from their networks/pipelines/overlap_transformer.py
# and networks/aggregators/NetVLAD.py (NetVLADLoupe, add_batch_norm=False, gating on).
_OT_USED: dict[str, tuple[str, tuple[int, ...]]] = {
    "conv1.weight": ("encoder.0.weight", (16, 3, 5, 1)),
    "conv2.weight": ("encoder.2.weight", (32, 16, 3, 1)),
    "conv3.weight": ("encoder.4.weight", (64, 32, 3, 1)),
    "conv4.weight": ("encoder.6.weight", (64, 64, 3, 1)),
    "conv5.weight": ("encoder.8.weight", (128, 64, 2, 1)),
    **{
        f"conv{i}.weight": (f"encoder.{2 * (i - 1)}.weight", (128, 128, 1, 1)) for i in range(6, 12)
    },
    "convLast1.weight": ("expand.weight", (256, 128, 1, 1)),
    **{
        f"transformer_encoder.layers.0.{name}": (f"transformer.layers.0.{name}", shape)
        for name, shape in (
            ("self_attn.in_proj_weight", (768, 256)),
            ("self_attn.in_proj_bias", (768,)),
            ("self_attn.out_proj.weight", (256, 256)),
            ("self_attn.out_proj.bias", (256,)),
            ("linear1.weight", (1024, 256)),
            ("linear1.bias", (1024,)),
            ("linear2.weight", (256, 1024)),
            ("linear2.bias", (256,)),
            ("norm1.weight", (256,)),
            ("norm1.bias", (256,)),
            ("norm2.weight", (256,)),
            ("norm2.bias", (256,)),
        )
    },
    "convLast2.weight": ("fuse.weight", (1024, 512, 1, 1)),
    "net_vlad.cluster_weights": ("netvlad.cluster_weights", (1024, 64)),
    "net_vlad.cluster_biases": ("netvlad.cluster_bias", (64,)),
    "net_vlad.cluster_weights2": ("netvlad.centroids", (1, 1024, 64)),
    "net_vlad.hidden1_weights": ("netvlad.hidden_weights", (64 * 1024, 256)),
    "net_vlad.bn2.weight": ("netvlad.output_bn.weight", (256,)),
    "net_vlad.bn2.bias": ("netvlad.output_bn.bias", (256,)),
    "net_vlad.context_gating.gating_weights": ("netvlad.gating.weight", (256, 256)),
    "net_vlad.context_gating.gating_biases": ("netvlad.gating.bias", (256,)),
}


def test_overlap_transformer_matches_the_authors_layer_by_layer() -> None:
    ours = dict(OverlapTransformer(projection="bev").named_parameters())
    assert sorted(ours) == sorted(name for name, _ in _OT_USED.values())
    for theirs, (name, shape) in _OT_USED.items():
        assert tuple(ours[name].shape) == shape, theirs
    # The unused layers are those the reference spec names (section h): the 29.49 M
    # Linear(128*900, 256), linear1-3, bnl1-3 and bn1-bn11, plus bnLast1/2 (built, never called).
    expected = {"linear", "linear1", "linear2", "linear3", "bnl1", "bnl2", "bnl3", "bnLast1"}
    expected |= {"bnLast2"} | {f"bn{i}" for i in range(1, 12)}
    assert {key.split(" ")[0] for key in UNUSED_REFERENCE_LAYERS} == expected
    assert UNUSED_REFERENCE_LAYERS["linear (Linear 128*900 -> 256)"] == 29_491_456  # 29.49 M
    used = sum(math.prod(shape) for _, shape in _OT_USED.values())
    assert used == _count(OverlapTransformer(projection="bev")) == 18_456_368
    assert used + sum(UNUSED_REFERENCE_LAYERS.values()) == OT_REFERENCE == 48_151_440
    assert math.isclose(OT_REFERENCE / 1e6, 48.2, abs_tol=0.05)  # the paper's 48.2 M
    # The range-image model differs only by its 1-channel first convolution.
    assert _count(OverlapTransformer()) == 18_456_368 - 2 * 16 * 5


def test_logg3d_full_size_accounts_for_reference() -> None:
    # Reference 8,834,583 = ours + the SOP head's unused fc1/fc2 (256-128-64; the reference
    # spec, section h: 41,152 parameters) + the stem's fourth (intensity) input channel,
    # 3^3 x 1 x 20.
    ours = _count(LOGG3D())
    unused_fc = (256 * 128 + 128) + (128 * 64 + 64)
    assert unused_fc == 41_152
    intensity_channel = 27 * 20
    assert ours + unused_fc + intensity_channel == LOGG3D_REFERENCE == 8_834_583
    assert abs(ours - LOGG3D_REFERENCE) / LOGG3D_REFERENCE < 0.005  # stated tolerance 0.5 %


# ------------------------------------------------------------------ OverlapTransformer pieces
def test_range_image_keeps_nearest_return_and_drops_invalid() -> None:
    points = torch.tensor(
        [
            [
                [10.0, 0.0, 0.0],  # straight ahead, range 10
                [5.0, 0.0, 0.0],  # same pixel, nearer: wins
                [0.0, 0.0, 0.0],  # range 0: dropped
                [80.0, 0.0, 0.0],  # beyond 50 m: dropped
                [0.0, 20.0, 0.0],  # left (+y), range 20
            ]
        ]
    )
    image = range_image(points, 64, 900, 3.0, -25.0, 50.0)
    assert image.shape == (1, 1, 64, 900)
    row = math.floor((1.0 - (0.0 - math.radians(-25.0)) / math.radians(28.0)) * 64)
    assert image[0, 0, row, 450].item() == pytest.approx(5.0)
    col_left = math.floor(0.5 * (-math.pi / 2 / math.pi + 1.0) * 900)
    assert image[0, 0, row, col_left].item() == pytest.approx(20.0)
    assert int((image > 0).sum()) == 2
    assert int((image == -1).sum()) == 64 * 900 - 2


def test_overlap_transformer_is_invariant_to_whole_column_yaw_shifts() -> None:
    torch.manual_seed(3)
    model = OverlapTransformer(width=60).eval()
    image = model.project(_cloud(1, 400, seed=6))
    with torch.no_grad():
        base = model.forward_range_image(image)
        shifted = model.forward_range_image(torch.roll(image, shifts=17, dims=3))
    torch.testing.assert_close(shifted, base, atol=1e-5, rtol=0)


def test_overlap_transformer_rejects_heights_the_conv_stack_cannot_reduce() -> None:
    with pytest.raises(ValueError, match="height must be 27 to 1050"):
        OverlapTransformer(height=16)
    for rows in (27, 32, 128, 256):
        OverlapTransformer(height=rows, width=8)


def _ring_scan(elevations_deg: tuple[float, ...], columns: int = 360) -> torch.Tensor:
    """One return per beam and column at 10 m: what a spinning unit sees inside a cylinder."""
    pitch = torch.tensor(elevations_deg, dtype=torch.float64).deg2rad()[:, None]
    yaw = torch.linspace(-math.pi, math.pi, columns + 1, dtype=torch.float64)[:-1][None, :]
    points = torch.stack(
        [
            10 * torch.cos(pitch) * torch.cos(yaw),
            10 * torch.cos(pitch) * torch.sin(yaw),
            (10 * torch.sin(pitch)).expand(-1, columns),
        ],
        dim=-1,
    )
    return points.reshape(1, -1, 3).float()


def test_range_image_geometry_comes_from_the_sensor() -> None:
    from pnpgap.training.synth.lidar import VLP32_ELEVATIONS_DEG

    scan = _ring_scan(VLP32_ELEVATIONS_DEG)
    kitti = OverlapTransformer(width=90).project(scan)[0, 0]
    # The KITTI geometry (64 rows, +3/-25 deg) clips the 5 beams above +3 deg into row 0 and
    # merges the dense horizon beams: 24 of the 32 beams keep a row.
    assert int(((kitti > 0).sum(dim=1) > 0).sum()) == 24
    model = OverlapTransformer(width=90, sensor="vlp-32c")
    assert (model.height, model.fov_up_deg, model.fov_down_deg) == (
        124,
        pytest.approx(15.645, abs=1e-3),
        pytest.approx(-25.645, abs=1e-3),
    )
    image = model.project(scan)[0, 0]
    assert int(((image > 0).sum(dim=1) > 0).sum()) == 32  # every beam its own row
    assert model.hparams()["height"] == 124 and "sensor" not in model.hparams()
    assert sensor_range_geometry("os1-128")["height"] == 128
    assert sensor_range_geometry("vlp-16")["height"] == 32  # 16 beams, twice: the stack needs 27
    with pytest.raises(ValueError, match="unknown sensor"):
        OverlapTransformer(sensor="hdl-33")


def test_bev_image_is_the_authors_projection() -> None:
    points = torch.tensor([[[-4.0, -2.0, 0.0], [4.0, 2.0, 2.0], [0.1, 0.1, 1.0], [0.2, 0.15, 0.5]]])
    image = bev_image(points, 8, 8)
    assert image.shape == (1, 3, 8, 8)
    # cell = extent / size: 1 m in x, 0.5 m in y; index floor(v / cell) + size / 2, clipped.
    height, density, intensity = image[0]
    assert height[4, 4] == 127  # highest of the two points in cell (4, 4): z 1.0 of 0..2
    assert density[4, 4] == math.floor(math.log(3) / math.log(64) * 255)
    assert height[0, 0] == 0 and density[0, 0] == math.floor(math.log(2) / math.log(64) * 255)
    assert height[7, 7] == 255  # x = 4 -> row 8 clipped to 7; y = 2 -> column 8 clipped to 7
    assert int((density > 0).sum()) == 3 and float(intensity.abs().sum()) == 0.0
    model = OverlapTransformer(projection="bev", height=32, width=16).eval()
    with torch.no_grad():
        out = model(_cloud(2, 300))
    assert out.shape == (2, 256)
    assert model.project(_cloud(1, 10)).shape == (1, 3, 32, 16)


# ------------------------------------------------------------------ LOGG3D's sparse convolutions
def _sparse_grid(size: int, channels: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Random active voxels of one scan on a size^3 grid: coords (M, 4), dense (1, C, s, s, s)."""
    gen = torch.Generator().manual_seed(seed)
    active = torch.rand(size, size, size, generator=gen) < 0.3
    xyz = torch.nonzero(active)
    coords = torch.cat([torch.zeros(len(xyz), 1, dtype=torch.int64), xyz], dim=1)
    dense = torch.zeros(1, channels, size, size, size)
    feats = torch.randn(len(xyz), channels, generator=gen)
    dense[0, :, xyz[:, 0], xyz[:, 1], xyz[:, 2]] = feats.T
    return coords, dense


def _dense_kernel(conv: SparseConv3d, kernel: int, transposed: bool) -> torch.Tensor:
    """The (k^3, C_in, C_out) sparse weight laid out as torch's dense conv weight."""
    weight = conv.weight.detach()
    values = range(-(kernel // 2), kernel - kernel // 2) if kernel % 2 else range(kernel)
    c_in, c_out = weight.shape[1:]
    shape = (c_in, c_out) if transposed else (c_out, c_in)
    dense = torch.zeros(*shape, kernel, kernel, kernel)
    for k, offset in enumerate(itertools.product(values, repeat=3)):
        i, j, m = (o - values[0] for o in offset)
        dense[:, :, i, j, m] = weight[k] if transposed else weight[k].T
    return dense


def test_submanifold_conv_equals_dense_conv_at_active_sites() -> None:
    torch.manual_seed(4)
    coords, dense = _sparse_grid(7, 5, seed=7)
    feats = dense[0, :, coords[:, 1], coords[:, 2], coords[:, 3]].T.contiguous()
    conv = SparseConv3d(5, 6, 3)
    ctx = _Context()
    ctx.coords[1] = coords
    out = conv(SparseVoxels(feats, coords, 1), ctx)
    expected = F.conv3d(dense, _dense_kernel(conv, 3, False), padding=1)
    expected = expected[0, :, coords[:, 1], coords[:, 2], coords[:, 3]].T
    torch.testing.assert_close(out.feats, expected, atol=1e-5, rtol=1e-5)


def test_strided_and_transposed_convs_equal_dense_ones() -> None:
    torch.manual_seed(5)
    coords, dense = _sparse_grid(8, 4, seed=8)
    feats = dense[0, :, coords[:, 1], coords[:, 2], coords[:, 3]].T.contiguous()
    ctx = _Context()
    ctx.coords[1] = coords
    down = SparseConv3d(4, 3, 2, stride=2)
    coarse = down(SparseVoxels(feats, coords, 1), ctx)
    assert coarse.stride == 2
    dense_down = F.conv3d(dense, _dense_kernel(down, 2, False), stride=2)
    cells = coarse.coords[:, 1:] // 2
    expected = dense_down[0, :, cells[:, 0], cells[:, 1], cells[:, 2]].T
    torch.testing.assert_close(coarse.feats, expected, atol=1e-5, rtol=1e-5)

    up = SparseConv3d(3, 2, 2, stride=2, transposed=True)
    fine = up(coarse, ctx)
    assert fine.stride == 1 and torch.equal(fine.coords, coords)
    grid = torch.zeros(1, 3, 4, 4, 4)
    grid[0, :, cells[:, 0], cells[:, 1], cells[:, 2]] = coarse.feats.detach().T
    dense_up = F.conv_transpose3d(grid, _dense_kernel(up, 2, True), stride=2)
    expected_up = dense_up[0, :, coords[:, 1], coords[:, 2], coords[:, 3]].T
    torch.testing.assert_close(fine.feats, expected_up, atol=1e-5, rtol=1e-5)


def test_second_order_pool_is_the_normalised_matrix_square_root() -> None:
    gen = torch.Generator().manual_seed(9)
    features = torch.randn(40, 4, generator=gen)
    batch = torch.cat([torch.zeros(25, dtype=torch.int64), torch.ones(15, dtype=torch.int64)])
    pooled = second_order_pool(features, batch, 2)
    assert pooled.shape == (2, 16)
    torch.testing.assert_close(pooled.norm(dim=1), torch.ones(2), atol=1e-6, rtol=0)
    for b, rows in ((0, features[:25]), (1, features[25:])):
        mean = (rows.T @ rows / len(rows)).double()
        root = pooled[b].reshape(4, 4).double()
        square = root @ root
        torch.testing.assert_close(square / square.norm(), mean / mean.norm(), atol=1e-5, rtol=0)


def test_sequence_sensor_reads_the_synthetic_metadata(tmp_path: Path) -> None:
    from pnpgap.training.models.overlap_transformer import sequence_sensor

    extracted = tmp_path / "field" / "extracted"
    extracted.mkdir(parents=True)
    assert sequence_sensor(tmp_path / "field") is None
    (extracted / "synth_info.json").write_text('{"config": {"sensor": "os0-128"}}')
    sensor = sequence_sensor(tmp_path / "field")
    assert sensor == "os0-128"
    model = OverlapTransformer(width=8, sensor=sensor)
    assert (model.height, model.fov_up_deg) == (128, pytest.approx(45.354, abs=1e-3))
    (extracted / "synth_info.json").write_text("{}")
    with pytest.raises(ValueError, match=r"config\.sensor"):
        sequence_sensor(extracted)
