"""OverlapTransformer (Ma et al., RA-L 2022): range image, height-only CNN, transformer, NetVLAD.

The model takes the contract's points (B, N, 3) and builds the range image inside ``forward``
(spherical projection as in OverlapNet/OverlapTransformer: 64 x 900, fov +3 deg / -25 deg,
max range 50 m, nearest return wins, empty pixels -1), so it trains and is timed like the
other models. Architecture (paper Sec. III-B, Fig. 2, and the KITTI model of the authors' code):

* 11 convolutions with (k, 1) kernels that only shrink the height, 64 -> 1, no BN, ReLU:
  1-16 (5,1)/1, 16-32 (3,1)/2, 32-64 (3,1)/2, 64-64 (3,1)/2, 64-128 (2,1)/2, then six
  128-128 (1,1)/2 layers; every one of the 900 columns (yaw bins) is processed on its own;
* 1x1 conv 128 -> 256 + ReLU, one transformer encoder layer (d 256, 4 heads, FFN 1024, no
  dropout, no positional encoding), concatenation [conv, transformer] (512), 1x1 conv -> 1024 +
  ReLU, L2 over channels;
* NetVLAD over the 900 column features (64 clusters, no BN: a learnt bias instead), FC to 256,
  context gating, L2.

Without positional encoding every step after the projection treats the 900 columns as a set,
so the descriptor is invariant to a yaw rotation by whole columns (the paper's yaw invariance).

Layers that the authors' class builds but never calls (bn1-bn11, bnLast1/2, linear1-3, bnl1-3,
the 29.49 M ``Linear(128*900, 256)``, NetVLAD's bn2) are left out; see ``REFERENCE_PARAMS``.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["REFERENCE_PARAMS", "OverlapTransformer", "range_image"]

# Parameter count of the authors' class as built by the PointNetPGAP factory (shared notes,
# section h), including the unused layers listed in the module docstring.
REFERENCE_PARAMS = 48_151_440

# (out_channels, kernel height, stride height) of the 11 height-compressing convolutions.
_CONV_LAYERS = (
    (16, 5, 1),
    (32, 3, 2),
    (64, 3, 2),
    (64, 3, 2),
    (128, 2, 2),
    *((128, 1, 2),) * 6,
)


def range_image(
    points: torch.Tensor,
    height: int,
    width: int,
    fov_up_deg: float,
    fov_down_deg: float,
    max_range_m: float,
) -> torch.Tensor:
    """Spherical projection, vectorised over the batch: (B, N, 3) -> (B, 1, height, width).

    Each pixel keeps the smallest range that falls in it (what sorting by decreasing range and
    overwriting does in the authors' numpy code); pixels with no return hold -1. Points with
    range 0 or >= ``max_range_m`` are dropped.
    """
    b = points.shape[0]
    x, y, z = points.unbind(dim=-1)
    depth = torch.linalg.vector_norm(points, dim=-1)  # (B, N)
    valid = (depth > 0) & (depth < max_range_m)
    safe_depth = torch.where(valid, depth, torch.ones_like(depth))
    yaw = -torch.atan2(y, x)
    pitch = torch.asin(torch.clamp(z / safe_depth, -1.0, 1.0))
    fov_down = math.radians(fov_down_deg)
    fov = math.radians(fov_up_deg) - fov_down
    col = torch.floor(0.5 * (yaw / math.pi + 1.0) * width).clamp(0, width - 1)
    row = torch.floor((1.0 - (pitch - fov_down) / fov) * height).clamp(0, height - 1)
    pixels = height * width
    batch_offset = torch.arange(b, device=points.device).unsqueeze(1) * pixels
    flat = (batch_offset + (row * width + col).long()).reshape(-1)
    # Invalid points go to one extra dump slot that is cut off afterwards.
    flat = torch.where(valid.reshape(-1), flat, torch.full_like(flat, b * pixels))
    image = torch.full((b * pixels + 1,), math.inf, dtype=points.dtype, device=points.device)
    image = image.scatter_reduce(0, flat, depth.reshape(-1), reduce="amin", include_self=True)
    image = image[: b * pixels]
    image = torch.where(torch.isinf(image), torch.full_like(image, -1.0), image)
    return image.reshape(b, 1, height, width)


class _ContextGating(nn.Module):
    """y * sigmoid(y W + b): the no-BN gating the authors use for OverlapTransformer."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.randn(dim, dim) / math.sqrt(dim))
        self.bias = nn.Parameter(torch.randn(dim) / math.sqrt(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, d) -> (B, d)
        return x * torch.sigmoid(x @ self.weight + self.bias)


class _NetVLADNoBN(nn.Module):
    """NetVLAD with a learnt assignment bias (add_batch_norm=False in the authors' code)."""

    def __init__(self, feature_dim: int, clusters: int, output_dim: int) -> None:
        super().__init__()
        scale = 1.0 / math.sqrt(feature_dim)
        self.clusters = clusters
        self.cluster_weights = nn.Parameter(torch.randn(feature_dim, clusters) * scale)
        self.cluster_bias = nn.Parameter(torch.randn(clusters) * scale)
        self.centroids = nn.Parameter(torch.randn(1, feature_dim, clusters) * scale)
        self.hidden_weights = nn.Parameter(torch.randn(clusters * feature_dim, output_dim) * scale)
        self.gating = _ContextGating(output_dim)

    def forward(self, features: torch.Tensor) -> torch.Tensor:  # (B, S, D) -> (B, out)
        b, _, d = features.shape
        assignment = torch.softmax(features @ self.cluster_weights + self.cluster_bias, dim=-1)
        vlad = torch.bmm(features.transpose(1, 2), assignment)  # (B, D, K)
        vlad = vlad - assignment.sum(dim=1, keepdim=True) * self.centroids
        vlad = F.normalize(vlad, p=2.0, dim=1)
        vlad = F.normalize(vlad.reshape(b, d * self.clusters), p=2.0, dim=1)
        gated: torch.Tensor = self.gating(vlad @ self.hidden_weights)
        return gated


class OverlapTransformer(nn.Module):
    """OverlapTransformer: (B, N, 3) points -> (B, descriptor_dim) unit descriptors.

    Args:
        descriptor_dim: output size (paper: 256).
        height, width: range-image size (KITTI HDL-64: 64 x 900; the conv stack needs 64 rows).
        fov_up_deg, fov_down_deg: vertical field of view of the projection.
        max_range_m: returns at or beyond this range are dropped.
        clusters: NetVLAD clusters (64).
        feature_dim: channels entering NetVLAD (1024).
    """

    def __init__(
        self,
        descriptor_dim: int = 256,
        height: int = 64,
        width: int = 900,
        fov_up_deg: float = 3.0,
        fov_down_deg: float = -25.0,
        max_range_m: float = 50.0,
        clusters: int = 64,
        feature_dim: int = 1024,
    ) -> None:
        super().__init__()
        if height != 64:
            raise ValueError(
                f"height must be 64 (the conv stack reduces 64 rows to 1), got {height}"
            )
        if width < 1 or descriptor_dim < 1 or clusters < 1 or feature_dim < 1:
            raise ValueError("width, descriptor_dim, clusters and feature_dim must be >= 1")
        if not fov_up_deg > fov_down_deg:
            raise ValueError(f"fov_up_deg ({fov_up_deg}) must exceed fov_down_deg ({fov_down_deg})")
        if max_range_m <= 0:
            raise ValueError(f"max_range_m must be > 0, got {max_range_m}")
        self.descriptor_dim = descriptor_dim
        self.height = height
        self.width = width
        self.fov_up_deg = fov_up_deg
        self.fov_down_deg = fov_down_deg
        self.max_range_m = max_range_m
        self.clusters = clusters
        self.feature_dim = feature_dim
        convs: list[nn.Module] = []
        channels = 1
        for out_channels, kernel, stride in _CONV_LAYERS:
            convs += [
                nn.Conv2d(channels, out_channels, (kernel, 1), stride=(stride, 1), bias=False),
                nn.ReLU(),
            ]
            channels = out_channels
        self.encoder = nn.Sequential(*convs)
        self.expand = nn.Conv2d(channels, 256, 1, bias=False)
        self.transformer = nn.TransformerEncoder(
            nn.TransformerEncoderLayer(
                d_model=256, nhead=4, dim_feedforward=1024, dropout=0.0, batch_first=True
            ),
            num_layers=1,
            enable_nested_tensor=False,
        )
        self.fuse = nn.Conv2d(512, feature_dim, 1, bias=False)
        self.netvlad = _NetVLADNoBN(feature_dim, clusters, descriptor_dim)

    def project(self, points: torch.Tensor) -> torch.Tensor:
        """(B, N, 3) -> range image (B, 1, height, width)."""
        return range_image(
            points, self.height, self.width, self.fov_up_deg, self.fov_down_deg, self.max_range_m
        )

    def forward_range_image(self, image: torch.Tensor) -> torch.Tensor:
        """(B, 1, 64, W) range image -> (B, descriptor_dim) unit descriptors."""
        columns = self.encoder(image)  # (B, 128, 1, W)
        columns = F.relu(self.expand(columns))  # (B, 256, 1, W)
        tokens = columns.squeeze(2).transpose(1, 2)  # (B, W, 256)
        attended = self.transformer(tokens).transpose(1, 2).unsqueeze(2)  # (B, 256, 1, W)
        fused = F.relu(self.fuse(torch.cat([columns, attended], dim=1)))  # (B, 1024, 1, W)
        fused = F.normalize(fused, p=2.0, dim=1)
        pooled = self.netvlad(fused.squeeze(2).transpose(1, 2))  # (B, W, 1024) -> (B, d)
        return F.normalize(pooled, p=2.0, dim=-1, eps=1e-12)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """points: (B, N, 3) float32 -> descriptors (B, descriptor_dim), unit L2 norm."""
        return self.forward_range_image(self.project(points))

    def hparams(self) -> dict[str, object]:
        """Constructor arguments, saved in checkpoints so a model rebuilds without guessing."""
        return {
            "descriptor_dim": self.descriptor_dim,
            "height": self.height,
            "width": self.width,
            "fov_up_deg": self.fov_up_deg,
            "fov_down_deg": self.fov_down_deg,
            "max_range_m": self.max_range_m,
            "clusters": self.clusters,
            "feature_dim": self.feature_dim,
        }
