"""PointNetVLAD (Uy & Lee, CVPR 2018): PointNet with T-Nets, NetVLAD, context gating, L2.

Layer sizes follow the paper (Sec. 4 and its network figure: PointNet up to the layer before max
pooling, 1024-d local features, NetVLAD with K = 64 clusters, a fully connected compression to
the output size, context gating) and the implementation the PointNetPGAP authors compared
against (19,787,081 parameters as their factory builds it):

* input T-Net (k=3) and feature T-Net (k=64): shared MLP k-64-128-1024, max pool, FC 1024-512-256,
  FC 256 -> k*k. Uy & Lee (like PointNet) zero only that last layer, so each transform starts as
  the identity (added eye) while the layers before it keep torch's default init and learn once
  the last layer has moved. The compared implementation zeroes every T-Net parameter, BatchNorm
  scales included; then every hidden activation stays 0 and only the last bias ever gets a
  gradient. ``tnet_init="authors"`` reproduces that;
* PointNet trunk: shared MLP 3-64-64 | feature transform | 64-64-128-1024, each Linear + BN + ReLU
  (ReLU after the last layer too);
* NetVLADLoupe: soft assignment x W_c -> BN -> softmax, residuals sum_i a_ik (x_i - c_k), intra-
  normalisation, global L2, "hidden1" weights (K*1024) x 256, BN, context gating
  (y * sigmoid(BN(y W_g))), final L2 normalisation.

Pointwise layers are ``nn.Linear`` over (B*N, C), the same maths as ``Conv1d(k=1)``.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["TNET_INITS", "ContextGating", "NetVLAD", "PointNetVLAD", "TNet"]

#: T-Net initialisations: "uy-lee" zeroes the final transform layer only; "authors" zeroes
#: every T-Net parameter as the compared implementation does (the T-Nets then never learn).
TNET_INITS = ("uy-lee", "authors")


def _mlp(widths: Sequence[int]) -> nn.Sequential:
    """Linear + BatchNorm1d + ReLU per layer, on (P, C) rows."""
    layers: list[nn.Module] = []
    for width_in, width_out in itertools.pairwise(widths):
        layers += [nn.Linear(width_in, width_out), nn.BatchNorm1d(width_out), nn.ReLU()]
    return nn.Sequential(*layers)


class TNet(nn.Module):
    """Predicts a k x k transform from a point set: (B, N, k) -> (B, k, k), identity at init."""

    def __init__(self, k: int, init: str = "uy-lee") -> None:
        super().__init__()
        if init not in TNET_INITS:
            raise ValueError(f"unknown T-Net init {init!r}; choose one of {', '.join(TNET_INITS)}")
        self.k = k
        self.pointwise = _mlp((k, 64, 128, 1024))
        self.head = _mlp((1024, 512, 256))
        self.transform = nn.Linear(256, k * k)
        # A zero last layer makes the first transform exactly eye(k) under either init.
        zeroed: list[nn.Module] = [self.transform]
        if init == "authors":
            zeroed += [self.pointwise, self.head]
        for param in itertools.chain.from_iterable(m.parameters() for m in zeroed):
            nn.init.zeros_(param)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, N, k) -> (B, k, k)
        b, n, k = x.shape
        pooled = self.pointwise(x.reshape(b * n, k)).reshape(b, n, 1024).amax(dim=1)
        eye = torch.eye(k, dtype=x.dtype, device=x.device)
        matrix: torch.Tensor = self.transform(self.head(pooled))
        return matrix.reshape(b, k, k) + eye


class ContextGating(nn.Module):
    """y * sigmoid(BN(y W)) (Miech et al. 2017), used after the NetVLAD compression."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.randn(dim, dim) / math.sqrt(dim))
        self.bn = nn.BatchNorm1d(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, d) -> (B, d)
        return x * torch.sigmoid(self.bn(x @ self.weight))


class NetVLAD(nn.Module):
    """NetVLAD "loupe" with BN on the assignments, FC compression and context gating.

    (B, N, D) local features -> (B, output_dim), not yet L2-normalised (the model does that).
    """

    def __init__(self, feature_dim: int, clusters: int, output_dim: int, gating: bool) -> None:
        super().__init__()
        scale = 1.0 / math.sqrt(feature_dim)
        self.feature_dim = feature_dim
        self.clusters = clusters
        self.cluster_weights = nn.Parameter(torch.randn(feature_dim, clusters) * scale)
        self.centroids = nn.Parameter(torch.randn(1, feature_dim, clusters) * scale)
        self.hidden_weights = nn.Parameter(torch.randn(clusters * feature_dim, output_dim) * scale)
        self.assignment_bn = nn.BatchNorm1d(clusters)
        self.output_bn = nn.BatchNorm1d(output_dim)
        self.gating = ContextGating(output_dim) if gating else None

    def forward(self, features: torch.Tensor) -> torch.Tensor:  # (B, N, D) -> (B, out)
        b, n, d = features.shape
        logits = self.assignment_bn((features @ self.cluster_weights).reshape(b * n, -1))
        assignment = torch.softmax(logits.reshape(b, n, self.clusters), dim=-1)  # (B, N, K)
        # sum_i a_ik x_i - (sum_i a_ik) c_k, as (B, D, K)
        vlad = torch.bmm(features.transpose(1, 2), assignment)
        vlad = vlad - assignment.sum(dim=1, keepdim=True) * self.centroids
        vlad = F.normalize(vlad, p=2.0, dim=1)  # intra-normalisation per cluster
        vlad = F.normalize(vlad.reshape(b, d * self.clusters), p=2.0, dim=1)
        out: torch.Tensor = self.output_bn(vlad @ self.hidden_weights)
        if self.gating is None:
            return out
        gated: torch.Tensor = self.gating(out)
        return gated


class PointNetVLAD(nn.Module):
    """PointNetVLAD: (B, N, 3) points -> (B, descriptor_dim) unit descriptors.

    Args:
        descriptor_dim: output size (paper: 256).
        local_dim: PointNet local feature size (paper: 1024).
        clusters: NetVLAD clusters K (paper: 64).
        use_tnet: input and feature T-Nets (on in the paper and the compared code).
        gating: context gating after the compression (on).
        tnet_init: "uy-lee" (only the final transform layer zeroed, so the T-Nets learn) or
            "authors" (every T-Net parameter zeroed, as the compared implementation).
    """

    def __init__(
        self,
        descriptor_dim: int = 256,
        local_dim: int = 1024,
        clusters: int = 64,
        use_tnet: bool = True,
        gating: bool = True,
        tnet_init: str = "uy-lee",
    ) -> None:
        super().__init__()
        if tnet_init not in TNET_INITS:
            raise ValueError(
                f"unknown tnet_init {tnet_init!r}; choose one of {', '.join(TNET_INITS)}"
            )
        if min(descriptor_dim, local_dim, clusters) < 1:
            raise ValueError(
                "descriptor_dim, local_dim and clusters must be >= 1, got "
                f"{descriptor_dim}, {local_dim}, {clusters}"
            )
        self.descriptor_dim = descriptor_dim
        self.local_dim = local_dim
        self.clusters = clusters
        self.use_tnet = use_tnet
        self.use_gating = gating
        self.tnet_init = tnet_init
        self.input_tnet = TNet(3, tnet_init) if use_tnet else None
        self.trunk1 = _mlp((3, 64, 64))
        self.feature_tnet = TNet(64, tnet_init) if use_tnet else None
        self.trunk2 = _mlp((64, 64, 128, local_dim))
        self.netvlad = NetVLAD(local_dim, clusters, descriptor_dim, gating)

    def local_features(self, points: torch.Tensor) -> torch.Tensor:
        """(B, N, 3) -> (B, N, local_dim), after both learnt alignments."""
        b, n, _ = points.shape
        x = points
        if self.input_tnet is not None:
            x = torch.bmm(x, self.input_tnet(x).transpose(1, 2))  # T x per point
        x = self.trunk1(x.reshape(b * n, 3)).reshape(b, n, 64)
        if self.feature_tnet is not None:
            x = torch.bmm(x, self.feature_tnet(x).transpose(1, 2))
        local: torch.Tensor = self.trunk2(x.reshape(b * n, 64))
        return local.reshape(b, n, self.local_dim)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """points: (B, N, 3) float32 -> descriptors (B, descriptor_dim), unit L2 norm."""
        pooled = self.netvlad(self.local_features(points))
        return F.normalize(pooled, p=2.0, dim=-1, eps=1e-12)

    def hparams(self) -> dict[str, object]:
        """Constructor arguments, saved in checkpoints so a model rebuilds without guessing."""
        return {
            "descriptor_dim": self.descriptor_dim,
            "local_dim": self.local_dim,
            "clusters": self.clusters,
            "use_tnet": self.use_tnet,
            "gating": self.use_gating,
            "tnet_init": self.tnet_init,
        }
