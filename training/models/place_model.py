"""PlaceModel: the descriptor network plus the optional training-only SLC head."""

from __future__ import annotations

import torch
from torch import nn

from .slc_head import SLCHead

__all__ = ["PlaceModel"]


class PlaceModel(nn.Module):
    """Holds ``descriptor`` (exported) and ``slc_head`` (training only, may be ``None``).

    Keeping the two as separate attributes makes stripping the head structural: export takes
    ``model.descriptor`` and never filters state-dict keys.
    """

    def __init__(self, descriptor: nn.Module, slc_head: SLCHead | None = None) -> None:
        super().__init__()
        self.descriptor = descriptor
        self.slc_head = slc_head

    def forward(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """points (B, N, 3) -> (descriptors (B, d), segment log-probs (B, L) or None)."""
        descriptors = self.descriptor(points)
        log_probs = self.slc_head(descriptors) if self.slc_head is not None else None
        return descriptors, log_probs
