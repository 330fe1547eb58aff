"""The compared models: contract (shape, unit norm), invariances, parameter counts, sparse conv."""

from __future__ import annotations

import itertools
import math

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
from pnpgap.training.models.overlap_transformer import OverlapTransformer, range_image  # noqa: E402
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
    descriptors.sum().backward()
    grads = [p.grad for p in model.parameters() if p.requires_grad]
    assert any(g is not None and g.abs().sum() > 0 for g in grads)
    model.eval()
    with torch.no_grad():
        single = model(points[:1])
    assert single.shape == (1, 256)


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


def test_overlap_transformer_full_size_accounts_for_reference() -> None:
    # The authors' class also builds layers it never calls; with those (and a 3-channel first
    # conv, their factory's BEV input) the count is the reference 48,151,440 exactly.
    unused = 128 * 900 * 256 + 256  # Linear(128*900, 256)
    unused += 3 * (256 * 256 + 256)  # linear1-3
    unused += 2 * (16 + 32 + 64 + 64 + 7 * 128)  # bn1-bn11
    unused += 2 * 256 + 2 * 1024 + 3 * 2 * 256  # bnLast1, bnLast2, bnl1-3
    unused += 2 * 256  # NetVLAD bn2
    three_channel_stem = 2 * 16 * 5  # conv1 with 3 input channels instead of 1
    ours = _count(OverlapTransformer())
    assert ours == 18_455_696
    assert ours + unused + three_channel_stem == OT_REFERENCE == 48_151_440
    assert math.isclose(OT_REFERENCE / 1e6, 48.2, abs_tol=0.05)  # the paper's 48.2 M


def test_logg3d_full_size_accounts_for_reference() -> None:
    # Reference 8,834,583 = ours + the SOP head's unused fc1/fc2 (256-128-64) + the stem's
    # fourth (intensity) input channel, 3^3 x 1 x 20.
    ours = _count(LOGG3D())
    unused_fc = (256 * 128 + 128) + (128 * 64 + 64)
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


def test_overlap_transformer_rejects_other_heights() -> None:
    with pytest.raises(ValueError, match="height must be 64"):
        OverlapTransformer(height=32)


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
