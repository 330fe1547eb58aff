"""Torch embedders for evaluation: same scans, preprocessing and protocol as the ONNX path.

The torch-free machinery lives in :mod:`pnpgap.training.evaluation` (the runner and the
orchestration of models and folds); this module only adds an
:class:`~pnpgap.training.evaluation.runner.Embedder` over a torch descriptor network or a
checkpoint. The fold protocols are re-exported here for callers that already import torch.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt
import torch
from pnpgap.training.evaluation.orchestration import (
    FoldResults,
    evaluate_cross_domain,
    evaluate_cross_validation,
)
from pnpgap.training.evaluation.runner import Embedder

from pnpgap_infer.contract import PreprocessConfig

from .checkpoint import load_checkpoint

__all__ = [
    "FoldResults",
    "checkpoint_embedder",
    "evaluate_cross_domain",
    "evaluate_cross_validation",
    "torch_embedder",
]


def torch_embedder(
    descriptor: torch.nn.Module,
    preprocess: PreprocessConfig,
    *,
    name: str,
    device: str = "cpu",
) -> Embedder:
    """An Embedder over a torch descriptor network (eval mode, no grad), e.g. during training."""
    target = torch.device(device)
    descriptor = descriptor.to(target).eval()

    def embed(batch: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        with torch.no_grad():
            out = descriptor(torch.from_numpy(np.ascontiguousarray(batch)).to(target))
        return np.ascontiguousarray(out.detach().cpu().numpy(), dtype=np.float32)

    return Embedder(name=name, preprocess=preprocess, embed=embed, source="checkpoint")


def checkpoint_embedder(
    path: str | Path, *, name: str | None = None, device: str = "cpu"
) -> Embedder:
    """An Embedder over a pnpgap or authors' checkpoint (only its descriptor network is used)."""
    loaded = load_checkpoint(path, map_location=device)
    return torch_embedder(
        loaded.model.descriptor, loaded.preprocess, name=name or Path(path).stem, device=device
    )
