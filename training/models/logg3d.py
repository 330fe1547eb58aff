"""LOGG3D-Net (Vidanapathirana et al., ICRA 2022): sparse-voxel SPVCNN, second-order pooling.

Architecture as in the paper (Sec. III: an SPVCNN backbone giving 16-d local features, second-
order pooling with eigenvalue power normalisation) and the code the PointNetPGAP authors
compared against (8,834,583 parameters as their factory builds it):

* SPVCNN with channel ratio cr = 0.64: widths int(0.64 * [32, 32, 64, 128, 256, 256, 128, 96,
  96]) = [20, 20, 40, 81, 163, 163, 81, 61, 61]; a stem of two 3^3 convs; four down stages (2^3
  stride-2 conv, two residual blocks of 3^3 convs); four up stages (2^3 transposed conv, concat
  with the skip, two residual blocks); three point branches (Linear + BN + ReLU) that carry
  per-point features past the encoder, up1-up2 and up3-up4, mixed back by trilinear
  voxel-to-point interpolation and point-to-voxel averaging; dropout 0.3 before up1 and up3;
  a Linear to 16.
* SOP: per scan, the mean outer product of the 16-d local features (16 x 16), its matrix square
  root (power normalisation, SVD in float64), flattened to 256, L2-normalised.

Sparse convolution backend: pure torch on a voxel hash (sorted int64 keys + searchsorted;
per kernel offset a gather, a matmul and an index_add), the same gather-GEMM-scatter that
torchsparse/spconv run. ``pip install spconv`` (2.3.8, the CPU wheel) does install here and its
forward runs, but its backward calls ``torch.cuda.current_stream()`` and fails with CPU-only
torch ("Torch not compiled with CUDA enabled"), so it cannot train here; torchsparse is not on
PyPI and MinkowskiEngine's PyPI release (0.5.4, 2021) needs a native build (not tried). The
pure-torch version trains on CPU and CUDA alike and needs no extra package. Weights are laid
out like torchsparse's (k^3, C_in, C_out), no bias.

Differences from the authors' setting: the contract gives x, y, z only, so the stem takes 3
input features (they used x, y, z, intensity: 540 parameters fewer here); a voxel's input
feature is the mean of its points (torchsparse keeps the first point: order-dependent); and the
SOP head's fc1/fc2 (41,152 parameters), built but never called, are left out.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["LOGG3D", "REFERENCE_PARAMS", "SparseConv3d", "SparseVoxels", "second_order_pool"]

REFERENCE_PARAMS = 8_834_583
BASE_WIDTHS = (32, 32, 64, 128, 256, 256, 128, 96, 96)
# Keys pack [batch (9 bits), x, y, z (18 bits each)] into one int64. Voxel indices are offset by
# a fixed origin (never by a data-dependent minimum, which would make a scan's coarse grids, and
# so its descriptor, depend on the other scans of the batch).
_COORD_BITS = 18
_MAX_BATCH = 1 << (63 - 3 * _COORD_BITS)
_GRID_ORIGIN = 1 << (_COORD_BITS - 1)
_GRID_MARGIN = 64  # room for neighbour look-ups at the coarsest strides
_GRID_SPAN = _GRID_ORIGIN - _GRID_MARGIN  # voxels each side of the sensor
_IDENTITY = torch.empty(0, dtype=torch.int64)  # marker: this kernel tap is the identity map


# ----------------------------------------------------------------------------- hashing helpers
def _encode(coords: torch.Tensor) -> torch.Tensor:
    """(M, 4) int64 [batch, x, y, z], x, y, z in [0, 2^18) -> unique int64 keys (M,)."""
    key = coords[:, 0]
    for axis in range(1, 4):
        key = (key << _COORD_BITS) | coords[:, axis]
    return key


def _decode(keys: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`_encode`: (M,) keys -> (M, 4) coordinates."""
    mask = (1 << _COORD_BITS) - 1
    axes = [(keys >> (_COORD_BITS * shift)) & mask for shift in (2, 1, 0)]
    return torch.stack([keys >> (3 * _COORD_BITS), *axes], dim=1)


def _unique_coords(coords: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Sorted unique rows of (M, 4) coordinates and the inverse map, via 1-D keys (much faster
    than ``torch.unique(dim=0)``)."""
    keys, inverse = torch.unique(_encode(coords), return_inverse=True)
    return _decode(keys), inverse


class _HashTable:
    """Sorted keys of one coordinate set, answering "which row holds this voxel?"."""

    def __init__(self, coords: torch.Tensor) -> None:
        keys = _encode(coords)
        self.sorted_keys, self.order = torch.sort(keys)

    def lookup(self, coords: torch.Tensor) -> torch.Tensor:
        """(Q, 4) -> row index (Q,), -1 where the voxel is absent."""
        keys = _encode(coords)
        pos = torch.searchsorted(self.sorted_keys, keys).clamp(max=self.sorted_keys.numel() - 1)
        found = self.sorted_keys[pos] == keys
        return torch.where(found, self.order[pos], torch.full_like(pos, -1))


def _offsets(kernel: int, device: torch.device) -> torch.Tensor:
    """Kernel offsets (k^3, 3): {-1, 0, 1}^3 for k = 3, {0, 1}^3 for k = 2, {0}^3 for k = 1."""
    values = range(-(kernel // 2), kernel - kernel // 2) if kernel % 2 else range(kernel)
    grid = list(itertools.product(values, repeat=3))
    return torch.tensor(grid, dtype=torch.int64, device=device)


@dataclass
class SparseVoxels:
    """Features on active voxels: ``coords`` (M, 4) int64 [batch, x, y, z], multiples of
    ``stride`` (in base-voxel units, as torchsparse stores them), ``feats`` (M, C)."""

    feats: torch.Tensor
    coords: torch.Tensor
    stride: int

    def replace(self, feats: torch.Tensor) -> SparseVoxels:
        return SparseVoxels(feats, self.coords, self.stride)


class _Context:
    """Per-forward cache of coordinate sets, hash tables and kernel maps (torchsparse keeps the
    same cache on its tensors), so every layer at one stride reuses the same neighbour lists."""

    def __init__(self) -> None:
        self.coords: dict[int, torch.Tensor] = {}
        self.tables: dict[int, _HashTable] = {}
        self.maps: dict[tuple[str, int, int], list[tuple[torch.Tensor, torch.Tensor]]] = {}

    def table(self, stride: int) -> _HashTable:
        if stride not in self.tables:
            self.tables[stride] = _HashTable(self.coords[stride])
        return self.tables[stride]

    def kernel_map(
        self, kind: str, src_stride: int, dst_stride: int, kernel: int
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per offset k, the (src_row, dst_row) pairs with src = dst + offset_k * scale."""
        key = (kind, src_stride, dst_stride)
        if key not in self.maps:
            dst = self.coords[dst_stride]
            table = self.table(src_stride)
            # Submanifold / down conv step by the finer stride; a transposed conv looks back.
            step = min(src_stride, dst_stride)
            sign = -1 if kind == "transposed" else 1
            pairs = []
            for offset in _offsets(kernel, dst.device):
                if kind == "subm" and not bool(offset.any()):
                    # The centre tap of a submanifold conv maps every voxel to itself.
                    pairs.append((_IDENTITY, _IDENTITY))
                    continue
                query = dst.clone()
                query[:, 1:] += sign * offset * step
                src_rows = table.lookup(query)
                hit = src_rows >= 0
                pairs.append((src_rows[hit], torch.nonzero(hit).squeeze(1)))
            self.maps[key] = pairs
        return self.maps[key]


def _downsample_coords(coords: torch.Tensor, stride: int) -> torch.Tensor:
    """Coordinates of the coarser grid (stride 2s) that covers ``coords`` (stride s)."""
    coarse = coords.clone()
    coarse[:, 1:] = torch.div(coarse[:, 1:], 2 * stride, rounding_mode="floor") * (2 * stride)
    return _unique_coords(coarse)[0]


# ----------------------------------------------------------------------------- building blocks
class SparseConv3d(nn.Module):
    """Sparse 3-D convolution: submanifold (stride 1), down (stride 2) or transposed (stride 2).

    ``kernel=1`` is a per-voxel Linear without bias. Weight shape (k^3, C_in, C_out).
    """

    def __init__(
        self, in_ch: int, out_ch: int, kernel: int, stride: int = 1, transposed: bool = False
    ) -> None:
        super().__init__()
        if stride not in (1, 2) or (stride == 2 and kernel != 2):
            raise ValueError(
                f"supported: stride 1, or kernel 2 with stride 2; got {kernel}/{stride}"
            )
        self.kernel = kernel
        self.stride = stride
        self.transposed = transposed
        volume = kernel**3
        self.weight = nn.Parameter(torch.empty(volume, in_ch, out_ch))
        # torchsparse's init: U(-b, b), b = 1 / sqrt(fan), fan = C_out (transposed) or C_in * k^3.
        bound = 1.0 / math.sqrt((out_ch if transposed else in_ch) * volume)
        nn.init.uniform_(self.weight, -bound, bound)

    def forward(self, x: SparseVoxels, ctx: _Context) -> SparseVoxels:
        if self.kernel == 1:
            return x.replace(x.feats @ self.weight[0])
        if self.stride == 1:
            kind, out_stride = "subm", x.stride
        elif self.transposed:
            kind, out_stride = "transposed", x.stride // 2
        else:
            kind, out_stride = "down", x.stride * 2
            if out_stride not in ctx.coords:
                ctx.coords[out_stride] = _downsample_coords(ctx.coords[x.stride], x.stride)
        out_coords = ctx.coords[out_stride]
        out = x.feats.new_zeros(out_coords.shape[0], self.weight.shape[2])
        for k, (src, dst) in enumerate(ctx.kernel_map(kind, x.stride, out_stride, self.kernel)):
            if src is _IDENTITY:
                out = out + x.feats @ self.weight[k]
            elif src.numel():
                out.index_add_(0, dst, x.feats[src] @ self.weight[k])
        return SparseVoxels(out, out_coords, out_stride)


class _ConvBNReLU(nn.Module):
    def __init__(
        self, in_ch: int, out_ch: int, kernel: int, stride: int = 1, transposed: bool = False
    ) -> None:
        super().__init__()
        self.conv = SparseConv3d(in_ch, out_ch, kernel, stride, transposed)
        self.bn = nn.BatchNorm1d(out_ch)

    def forward(self, x: SparseVoxels, ctx: _Context) -> SparseVoxels:
        y: SparseVoxels = self.conv(x, ctx)
        feats: torch.Tensor = self.bn(y.feats)
        return y.replace(F.relu(feats))


class _ResidualBlock(nn.Module):
    """conv-BN-ReLU-conv-BN plus a 1x1 conv-BN shortcut when the width changes, then ReLU."""

    def __init__(self, in_ch: int, out_ch: int) -> None:
        super().__init__()
        self.conv1 = SparseConv3d(in_ch, out_ch, 3)
        self.bn1 = nn.BatchNorm1d(out_ch)
        self.conv2 = SparseConv3d(out_ch, out_ch, 3)
        self.bn2 = nn.BatchNorm1d(out_ch)
        self.shortcut = None if in_ch == out_ch else nn.ModuleList([SparseConv3d(in_ch, out_ch, 1)])
        self.shortcut_bn = None if in_ch == out_ch else nn.BatchNorm1d(out_ch)

    def forward(self, x: SparseVoxels, ctx: _Context) -> SparseVoxels:
        y = F.relu(self.bn1(self.conv1(x, ctx).feats))
        y = self.bn2(self.conv2(x.replace(y), ctx).feats)
        skip = x.feats
        if self.shortcut is not None and self.shortcut_bn is not None:
            skip = self.shortcut_bn(self.shortcut[0](x, ctx).feats)
        return x.replace(F.relu(y + skip))


class _Stage(nn.Module):
    """Down stage: stride-2 conv then two residual blocks."""

    def __init__(self, in_ch: int, out_ch: int) -> None:
        super().__init__()
        self.down = _ConvBNReLU(in_ch, in_ch, 2, stride=2)
        self.block1 = _ResidualBlock(in_ch, out_ch)
        self.block2 = _ResidualBlock(out_ch, out_ch)

    def forward(self, x: SparseVoxels, ctx: _Context) -> SparseVoxels:
        out: SparseVoxels = self.block2(self.block1(self.down(x, ctx), ctx), ctx)
        return out


class _UpStage(nn.Module):
    """Up stage: transposed conv, concatenation with the skip, two residual blocks."""

    def __init__(self, in_ch: int, out_ch: int, skip_ch: int) -> None:
        super().__init__()
        self.up = _ConvBNReLU(in_ch, out_ch, 2, stride=2, transposed=True)
        self.block1 = _ResidualBlock(out_ch + skip_ch, out_ch)
        self.block2 = _ResidualBlock(out_ch, out_ch)

    def forward(self, x: SparseVoxels, skip: SparseVoxels, ctx: _Context) -> SparseVoxels:
        y = self.up(x, ctx)
        y = y.replace(torch.cat([y.feats, skip.feats], dim=1))
        out: SparseVoxels = self.block2(self.block1(y, ctx), ctx)
        return out


def _point_mlp(in_ch: int, out_ch: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_ch, out_ch), nn.BatchNorm1d(out_ch), nn.ReLU())


def _voxel_to_point(x: SparseVoxels, point_coords: torch.Tensor, ctx: _Context) -> torch.Tensor:
    """Trilinear interpolation of voxel features at the points (torchsparse, nearest=False):
    the 8 surrounding voxels of the stride-s grid, missing ones weigh 0, weights renormalised."""
    s = x.stride
    if s == 1:
        return x.feats  # stride-1 voxels are the points themselves, in the same order
    scaled = point_coords[:, 1:].to(x.feats.dtype) / s
    base = torch.floor(scaled)
    frac = scaled - base
    table = ctx.table(s)
    weights, rows = [], []
    for corner in itertools.product((0, 1), repeat=3):
        c = torch.tensor(corner, dtype=frac.dtype, device=frac.device)
        w = torch.prod(torch.where(c > 0, frac, 1.0 - frac), dim=1)
        query = torch.cat([point_coords[:, :1], ((base + c) * s).to(torch.int64)], dim=1)
        row = table.lookup(query)
        weights.append(torch.where(row >= 0, w, torch.zeros_like(w)))
        rows.append(row.clamp(min=0))
    weight = torch.stack(weights, dim=1)  # (P, 8)
    weight = weight / (weight.sum(dim=1, keepdim=True) + 1e-8)
    gathered = torch.stack([x.feats[r] for r in rows], dim=1)  # (P, 8, C)
    return (gathered * weight.unsqueeze(-1)).sum(dim=1)


def _point_to_voxel(
    x: SparseVoxels, point_coords: torch.Tensor, point_feats: torch.Tensor, ctx: _Context
) -> SparseVoxels:
    """Mean of the point features that fall in each voxel of ``x``'s grid."""
    s = x.stride
    query = point_coords.clone()
    query[:, 1:] = torch.div(query[:, 1:], s, rounding_mode="floor") * s
    rows = ctx.table(s).lookup(query)
    if bool((rows < 0).any()):
        raise RuntimeError("point_to_voxel: a point fell outside the voxel grid it came from")
    total = point_feats.new_zeros(x.coords.shape[0], point_feats.shape[1]).index_add(
        0, rows, point_feats
    )
    count = point_feats.new_zeros(x.coords.shape[0]).index_add(
        0, rows, torch.ones_like(rows, dtype=point_feats.dtype)
    )
    return x.replace(total / count.clamp(min=1).unsqueeze(1))


def second_order_pool(features: torch.Tensor, batch: torch.Tensor, batch_size: int) -> torch.Tensor:
    """SOP with eigen-value power normalisation: (M, c) + batch ids (M,) -> (B, c*c), unit norm.

    The mean outer product per scan, its matrix square root (SVD in float64, as the authors'
    code), flattened and L2-normalised. Their zero padding to the longest scan only rescales
    each scan's matrix, which the final L2 normalisation removes.
    """
    m, c = features.shape
    outer = (features.unsqueeze(2) * features.unsqueeze(1)).reshape(m, c * c)
    total = features.new_zeros(batch_size, c * c).index_add(0, batch, outer)
    count = features.new_zeros(batch_size).index_add(0, batch, torch.ones_like(features[:, 0]))
    mean = (total / count.clamp(min=1).unsqueeze(1)).reshape(batch_size, c, c).double()
    u, s, vh = torch.linalg.svd(mean)
    root = u @ torch.diag_embed(s.clamp(min=0).sqrt()) @ vh
    return F.normalize(root.reshape(batch_size, c * c).float(), p=2.0, dim=-1, eps=1e-12)


# ----------------------------------------------------------------------------- the model
class LOGG3D(nn.Module):
    """LOGG3D-Net: (B, N, 3) points -> (B, local_dim**2) unit descriptors (256 for c = 16).

    Args:
        voxel_size_m: edge of the base voxel (0.1 m, LOGG3D-Net's KITTI setting as we recall it;
            the PointNetPGAP repository's LOGG3D example quantises at 0.05 m).
        local_dim: c, the local feature size; the descriptor has c*c values (paper: 16 -> 256).
        channel_ratio: SPVCNN width multiplier cr (paper: 0.64).
        widths: the nine SPVCNN base widths before the ratio is applied.
        in_channels: input features per voxel (3: mean x, y, z of its points).
        dropout: dropout before the up1 and up3 stages, in training only (0.3).
    """

    def __init__(
        self,
        voxel_size_m: float = 0.1,
        local_dim: int = 16,
        channel_ratio: float = 0.64,
        widths: Sequence[int] = BASE_WIDTHS,
        in_channels: int = 3,
        dropout: float = 0.3,
    ) -> None:
        super().__init__()
        if not (math.isfinite(voxel_size_m) and voxel_size_m > 0):
            raise ValueError(f"voxel_size_m must be a finite value > 0, got {voxel_size_m}")
        if len(widths) != 9 or min(widths) < 1 or channel_ratio <= 0:
            raise ValueError(f"widths must be 9 values >= 1 and channel_ratio > 0, got {widths}")
        if in_channels != 3:
            raise ValueError(f"in_channels must be 3 (x, y, z per the contract), got {in_channels}")
        if local_dim < 1 or not 0.0 <= dropout < 1.0:
            raise ValueError(
                f"local_dim must be >= 1 and dropout in [0, 1), got {local_dim}, {dropout}"
            )
        self.voxel_size_m = voxel_size_m
        self.local_dim = local_dim
        self.descriptor_dim = local_dim * local_dim
        self.channel_ratio = channel_ratio
        self.widths = tuple(int(w) for w in widths)
        self.in_channels = in_channels
        self.dropout_p = dropout
        cs = [int(channel_ratio * w) for w in self.widths]
        self.stem1 = _ConvBNReLU(in_channels, cs[0], 3)
        self.stem2 = _ConvBNReLU(cs[0], cs[0], 3)
        self.stage1 = _Stage(cs[0], cs[1])
        self.stage2 = _Stage(cs[1], cs[2])
        self.stage3 = _Stage(cs[2], cs[3])
        self.stage4 = _Stage(cs[3], cs[4])
        self.up1 = _UpStage(cs[4], cs[5], cs[3])
        self.up2 = _UpStage(cs[5], cs[6], cs[2])
        self.up3 = _UpStage(cs[6], cs[7], cs[1])
        self.up4 = _UpStage(cs[7], cs[8], cs[0])
        self.point_mlps = nn.ModuleList(
            [_point_mlp(cs[0], cs[4]), _point_mlp(cs[4], cs[6]), _point_mlp(cs[6], cs[8])]
        )
        self.classifier = nn.Linear(cs[8], local_dim)
        self.dropout = nn.Dropout(dropout)

    def voxelize(self, points: torch.Tensor) -> SparseVoxels:
        """(B, N, 3) metres -> unique base voxels with the mean x, y, z of their points."""
        b, n, _ = points.shape
        if b > _MAX_BATCH:
            raise ValueError(f"LOGG3D takes at most {_MAX_BATCH} scans per batch, got {b}")
        grid = torch.floor(points.reshape(b * n, 3) / self.voxel_size_m).to(torch.int64)
        if n and int(grid.abs().max()) >= _GRID_SPAN:
            raise ValueError(
                f"points lie {_GRID_SPAN} or more voxels of {self.voxel_size_m} m from the "
                "sensor; crop the range (max_range_m) or use a larger voxel_size_m"
            )
        grid = grid + _GRID_ORIGIN
        batch = torch.arange(b, device=points.device).repeat_interleave(n).unsqueeze(1)
        coords, inverse = _unique_coords(torch.cat([batch, grid], dim=1))
        total = points.new_zeros(coords.shape[0], 3).index_add(0, inverse, points.reshape(b * n, 3))
        count = points.new_zeros(coords.shape[0]).index_add(
            0, inverse, torch.ones(b * n, dtype=points.dtype, device=points.device)
        )
        return SparseVoxels(total / count.unsqueeze(1), coords, 1)

    def local_features(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, N, 3) -> (per-voxel features (M, c), batch index (M,))."""
        return self.voxel_features(self.voxelize(points))

    def voxel_features(self, x: SparseVoxels) -> tuple[torch.Tensor, torch.Tensor]:
        """Base voxels from :meth:`voxelize` -> (per-voxel features (M, c), batch index (M,))."""
        ctx = _Context()
        ctx.coords[1] = x.coords
        pc = x.coords  # the "points" of SPVCNN are the base voxels, as in LOGG3D-Net
        x0 = self.stem2(self.stem1(x, ctx), ctx)
        z0 = _voxel_to_point(x0, pc, ctx)
        x1 = self.stage1(_point_to_voxel(x0, pc, z0, ctx), ctx)
        x2 = self.stage2(x1, ctx)
        x3 = self.stage3(x2, ctx)
        x4 = self.stage4(x3, ctx)
        z1 = _voxel_to_point(x4, pc, ctx) + self.point_mlps[0](z0)
        y1 = _point_to_voxel(x4, pc, z1, ctx)
        y1 = self.up1(y1.replace(self.dropout(y1.feats)), x3, ctx)
        y2 = self.up2(y1, x2, ctx)
        z2 = _voxel_to_point(y2, pc, ctx) + self.point_mlps[1](z1)
        y3 = _point_to_voxel(y2, pc, z2, ctx)
        y3 = self.up3(y3.replace(self.dropout(y3.feats)), x1, ctx)
        y4 = self.up4(y3, x0, ctx)
        z3 = _voxel_to_point(y4, pc, ctx) + self.point_mlps[2](z2)
        return self.classifier(z3), pc[:, 0]

    def forward_voxels(self, x: SparseVoxels, batch_size: int) -> torch.Tensor:
        """The network after voxelisation (timed apart from it): voxels -> (B, d) descriptors."""
        features, batch = self.voxel_features(x)
        return second_order_pool(features, batch, batch_size)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """points: (B, N, 3) float32 -> descriptors (B, local_dim**2), unit L2 norm."""
        return self.forward_voxels(self.voxelize(points), points.shape[0])

    def hparams(self) -> dict[str, object]:
        """Constructor arguments, saved in checkpoints so a model rebuilds without guessing."""
        return {
            "voxel_size_m": self.voxel_size_m,
            "local_dim": self.local_dim,
            "channel_ratio": self.channel_ratio,
            "widths": list(self.widths),
            "in_channels": self.in_channels,
            "dropout": self.dropout_p,
        }
