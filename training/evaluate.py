"""Evaluation from torch checkpoints: same scans, preprocessing and protocol as the ONNX path.

The torch-free machinery lives in :mod:`pnpgap_infer.evaluation.runner`; this module only adds an
:class:`~pnpgap_infer.evaluation.runner.Embedder` over a checkpoint's descriptor network and the
paper's fold protocols: leave-one-sequence-out cross-validation (one checkpoint per held-out
sequence) and cross-domain evaluation (one checkpoint, sequences of another dataset).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from pnpgap.training.evaluation.protocol import RetrievalResult
from pnpgap.training.evaluation.report import METRICS, mean_over_folds
from pnpgap.training.evaluation.runner import (
    Embedder,
    evaluate_folds,
    evaluate_runs,
    expand_sequences,
)
from pnpgap.training.sequences import SequenceData, load_sequence

from pnpgap_infer.contract import PreprocessConfig

from .checkpoint import load_checkpoint

__all__ = [
    "FoldResults",
    "checkpoint_embedder",
    "evaluate_cross_domain",
    "evaluate_cross_validation",
    "torch_embedder",
]

logger = logging.getLogger(__name__)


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


@dataclass(frozen=True)
class FoldResults:
    """Results of one model family over folds: held-out sequence name -> result."""

    name: str
    results: dict[str, RetrievalResult]

    def mean(self, metric: str = "recall_at_1") -> float:
        """Unweighted mean over folds (the paper's MEAN column)."""
        return mean_over_folds(self.results, metric)

    def to_dict(self, *, include_matches: bool = False) -> dict[str, Any]:
        """JSON-ready: per-fold results plus the MEAN of every reported metric."""
        return {
            "name": self.name,
            "folds": {
                seq: r.to_dict(include_matches=include_matches) for seq, r in self.results.items()
            },
            "mean": {metric: self.mean(metric) for metric in METRICS},
        }


def evaluate_cross_validation(
    fold_checkpoints: Mapping[str | Path, str | Path],
    *,
    name: str = "model",
    window_frames: int | None = None,
    radius_m: float = 10.0,
    top_k: int = 25,
    use_segments: bool = True,
    batch_size: int = 16,
    device: str = "cpu",
    show_progress: bool = False,
) -> FoldResults:
    """Leave-one-sequence-out: each held-out sequence is evaluated with its own checkpoint.

    Args:
        fold_checkpoints: held-out sequence folder -> checkpoint trained on the other sequences.
        name: run name (e.g. "PNPGAP-SLC").
        window_frames, radius_m, top_k, use_segments: protocol settings.
        batch_size, device, show_progress: embedding settings.

    Returns:
        FoldResults keyed by sequence name.
    """
    sequences = [load_sequence(path) for path in fold_checkpoints]
    embedders = {
        seq.name: checkpoint_embedder(checkpoint, name=name, device=device)
        for seq, checkpoint in zip(sequences, fold_checkpoints.values(), strict=True)
    }
    results = evaluate_folds(
        sequences,
        embedders,
        window_frames=window_frames,
        radius_m=radius_m,
        top_k=top_k,
        use_segments=use_segments,
        batch_size=batch_size,
        show_progress=show_progress,
    )
    for seq_name, result in results.items():
        logger.info("%s on %s: R@1 %.3f", name, seq_name, result.recall_at_1)
    return FoldResults(name=name, results=results)


def evaluate_cross_domain(
    checkpoint: str | Path,
    sequences: Sequence[str | Path | SequenceData],
    *,
    name: str | None = None,
    window_frames: int | None = None,
    radius_m: float = 10.0,
    top_k: int = 25,
    use_segments: bool = False,
    batch_size: int = 16,
    device: str = "cpu",
    show_progress: bool = False,
) -> FoldResults:
    """One checkpoint (trained on one dataset) on every sequence of another (e.g. KITTI).

    ``use_segments`` defaults to False: the paper's cross-domain protocol has no segment rule.
    """
    embedder = checkpoint_embedder(checkpoint, name=name, device=device)
    loaded = [s for s in sequences if isinstance(s, SequenceData)]
    loaded += expand_sequences([s for s in sequences if not isinstance(s, SequenceData)])
    results = evaluate_runs(
        [embedder],
        loaded,
        window_frames=window_frames,
        radius_m=radius_m,
        top_k=top_k,
        use_segments=use_segments,
        batch_size=batch_size,
        show_progress=show_progress,
    )
    return FoldResults(name=embedder.name, results=results[embedder.name])
