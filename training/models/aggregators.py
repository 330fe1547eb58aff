"""Global aggregators that turn local features F (B, N, c) into one vector per scan.

The paper's PointNetPGAP uses GAP + PFI (Sec. III-B, Eq. 1-2); GAP-only and PFI-only are its
ablation (Table "Ablation study"); GeM and MAC are common references from image retrieval.
Every aggregator is invariant to point order and works for any B >= 1 and N >= 1.
"""

from __future__ import annotations

import torch
from torch import nn

from ..names import AGGREGATORS

__all__ = ["AGGREGATORS", "GAP", "GAPPFI", "MAC", "PFI", "GeM", "build_aggregator"]


def _gram(features: torch.Tensor, divisor: float | None) -> torch.Tensor:
    """Pairwise feature interactions F^T F / n, flattened row-major: (B, N, c) -> (B, c*c).

    ``divisor=None`` divides by the actual point count (paper, Eq. 2); a fixed value reproduces
    the authors' code, which divides by the configured ``num_points - 1`` whatever N is.
    """
    b, n, c = features.shape
    gram = torch.bmm(features.transpose(1, 2), features)  # (B, c, c)
    # `n` straight from the shape (never float(n)) keeps the point count dynamic when traced.
    scale = n if divisor is None else divisor
    return (gram / scale).reshape(b, c * c)


class GAP(nn.Module):
    """Global average pooling: mean of the local features (paper Eq. 1)."""

    def __init__(self, local_dim: int) -> None:
        super().__init__()
        self.out_dim = local_dim

    def forward(self, features: torch.Tensor) -> torch.Tensor:  # (B, N, c) -> (B, c)
        return features.mean(dim=1)


class PFI(nn.Module):
    """Pairwise feature interactions only (paper Eq. 2, flattened to c*c values)."""

    def __init__(self, local_dim: int, gram_divisor: float | None = None) -> None:
        super().__init__()
        self.out_dim = local_dim * local_dim
        self.gram_divisor = gram_divisor

    def forward(self, features: torch.Tensor) -> torch.Tensor:  # (B, N, c) -> (B, c*c)
        return _gram(features, self.gram_divisor)


class GAPPFI(nn.Module):
    """PointNetPGAP's aggregator: [mean (c), vec(F^T F / n) (c*c)].

    The concatenation order follows the authors' code ([mean, Gram]) rather than the paper's
    text ([G', mean]) so that their checkpoints' FC weights load unchanged; the two orders
    are the same model up to a permutation of the FC input columns.
    """

    def __init__(self, local_dim: int, gram_divisor: float | None = None) -> None:
        super().__init__()
        self.out_dim = local_dim + local_dim * local_dim
        self.gram_divisor = gram_divisor

    def forward(self, features: torch.Tensor) -> torch.Tensor:  # (B, N, c) -> (B, c + c*c)
        return torch.cat([features.mean(dim=1), _gram(features, self.gram_divisor)], dim=1)


class MAC(nn.Module):
    """Maximum activation of convolutions: max over points (PointNet's own pooling)."""

    def __init__(self, local_dim: int) -> None:
        super().__init__()
        self.out_dim = local_dim

    def forward(self, features: torch.Tensor) -> torch.Tensor:  # (B, N, c) -> (B, c)
        return features.amax(dim=1)


class GeM(nn.Module):
    """Generalised mean pooling (Radenovic et al. 2018) with a learnt exponent p (init 3)."""

    def __init__(self, local_dim: int, p: float = 3.0, eps: float = 1e-6) -> None:
        super().__init__()
        self.out_dim = local_dim
        self.p = nn.Parameter(torch.tensor([p]))
        self.eps = eps

    def forward(self, features: torch.Tensor) -> torch.Tensor:  # (B, N, c) -> (B, c)
        clamped = features.clamp(min=self.eps)
        return clamped.pow(self.p).mean(dim=1).pow(1.0 / self.p)


def build_aggregator(name: str, local_dim: int, gram_divisor: float | None = None) -> nn.Module:
    """Build an aggregator by name; an unknown name lists the valid ones."""
    if name == "gap+pfi":
        return GAPPFI(local_dim, gram_divisor)
    if name == "gap":
        return GAP(local_dim)
    if name == "pfi":
        return PFI(local_dim, gram_divisor)
    if name == "gem":
        return GeM(local_dim)
    if name == "mac":
        return MAC(local_dim)
    raise ValueError(f"unknown aggregator {name!r}; choose one of {', '.join(AGGREGATORS)}")
