"""The segment-level consistency (SLC) head, used in training only (paper Sec. III-C, B2).

An MLP on the L2-normalised descriptor predicts the segment class; the layer sizes follow
the paper (256, 64, L) and the authors' code (ReLU between layers, no BatchNorm, no dropout).
It is a separate module: the descriptor network never depends on it, and export drops it by
exporting ``PlaceModel.descriptor`` only.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["SLCHead"]


class SLCHead(nn.Module):
    """descriptors (B, d) -> log-probabilities over L segment classes (B, L)."""

    def __init__(
        self, num_segments: int, descriptor_dim: int = 256, hidden: tuple[int, int] = (256, 64)
    ) -> None:
        super().__init__()
        if num_segments < 1:
            raise ValueError(f"num_segments must be >= 1, got {num_segments}")
        self.num_segments = num_segments
        self.classifier = nn.Sequential(
            nn.Linear(descriptor_dim, hidden[0]),
            nn.ReLU(),
            nn.Linear(hidden[0], hidden[1]),
            nn.ReLU(),
            nn.Linear(hidden[1], num_segments),
        )

    def forward(self, descriptors: torch.Tensor) -> torch.Tensor:
        """descriptors (B, d) -> log_softmax logits (B, L)."""
        return F.log_softmax(self.classifier(descriptors), dim=-1)
