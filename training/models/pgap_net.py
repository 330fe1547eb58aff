"""PointNetPGAP: PointNet without T-Net, c=16 local features, GAP + PFI, FC to d, L2 norm.

Paper Sec. III-B; layer layout as in the authors' code:
pointwise 3-64-64 | 64-128-c, each Linear + BatchNorm + ReLU (ReLU after the last one too),
aggregator, Linear to d (no activation), L2 normalisation.

The pointwise MLP is written as ``nn.Linear`` over (B*N, C) instead of ``Conv1d(k=1)`` over
(B, C, N): same maths, about twice as fast on CPU, and it exports to plain MatMul/Gemm.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from .aggregators import build_aggregator

__all__ = ["PGAPNet", "PointwiseMLP"]

BN_EPS = 1e-5
BN_MOMENTUM = 0.1


class PointwiseMLP(nn.Module):
    """Shared per-point MLP: (P, in) -> (P, out) with Linear + BatchNorm1d + ReLU per layer."""

    def __init__(self, widths: Sequence[int]) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for width_in, width_out in itertools.pairwise(widths):
            layers += [
                nn.Linear(width_in, width_out),
                nn.BatchNorm1d(width_out, eps=BN_EPS, momentum=BN_MOMENTUM),
                # In place: BatchNorm's backward needs its input, not its output, so the ReLU
                # may overwrite it; bit-identical results, one (P, width) buffer less per layer.
                nn.ReLU(inplace=True),
            ]
        self.layers = nn.Sequential(*layers)

    def forward(self, points: torch.Tensor) -> torch.Tensor:  # (P, in) -> (P, out)
        return self.layers(points)


class PGAPNet(nn.Module):
    """The descriptor network Theta = varphi o phi: (B, N, 3) points -> (B, d) unit descriptors.

    Args:
        local_dim: c, the local feature size (paper: 16).
        descriptor_dim: d, the descriptor size (paper: 256).
        aggregator: "gap+pfi" (PointNetPGAP), "gap", "pfi" (ablation), "gem" or "mac".
        gram_divisor: ``None`` divides F^T F by the actual N (paper); the authors' code uses
            the fixed ``num_points - 1`` (9999), needed to reproduce their checkpoints.
        widths: hidden widths of the PointNet backbone, in two blocks as in PointNet.
    """

    def __init__(
        self,
        local_dim: int = 16,
        descriptor_dim: int = 256,
        aggregator: str = "gap+pfi",
        gram_divisor: float | None = None,
        widths: Sequence[int] = (64, 64, 64, 128),
    ) -> None:
        super().__init__()
        if local_dim < 1 or descriptor_dim < 1:
            raise ValueError(
                f"local_dim and descriptor_dim must be >= 1, got {local_dim}, {descriptor_dim}"
            )
        if gram_divisor is not None and gram_divisor <= 0:
            raise ValueError(f"gram_divisor must be > 0 or None, got {gram_divisor}")
        self.local_dim = local_dim
        self.descriptor_dim = descriptor_dim
        self.aggregator_name = aggregator
        self.gram_divisor = gram_divisor
        self.widths = tuple(widths)
        self.backbone = PointwiseMLP((3, *self.widths, local_dim))
        self.aggregator = build_aggregator(aggregator, local_dim, gram_divisor)
        self.fc = nn.Linear(self.aggregator.out_dim, descriptor_dim)

    def local_features(self, points: torch.Tensor) -> torch.Tensor:
        """phi: (B, N, 3) -> F (B, N, c), each feature >= 0 (ReLU after the last layer)."""
        b, n, _ = points.shape
        return self.backbone(points.reshape(b * n, 3)).reshape(b, n, self.local_dim)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """points: (B, N, 3) float32 -> descriptors (B, d), unit L2 norm."""
        features = self.local_features(points)
        pooled = self.aggregator(features)
        return F.normalize(self.fc(pooled), p=2.0, dim=-1, eps=1e-12)

    def hparams(self) -> dict[str, object]:
        """Constructor arguments, saved in checkpoints so a model rebuilds without guessing."""
        return {
            "local_dim": self.local_dim,
            "descriptor_dim": self.descriptor_dim,
            "aggregator": self.aggregator_name,
            "gram_divisor": self.gram_divisor,
            "widths": list(self.widths),
        }
