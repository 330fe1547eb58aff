"""Place-recognition evaluation: the paper's protocol, sequence runs, result tables and plots.

Numpy only. Baselines (``baselines``, ``baselines_eval``, ``baselines_mapclosures``) are
imported from their modules, so this package does not load Scan Context or MapClosures.
``plots`` imports matplotlib inside its functions and ``runner`` imports onnxruntime only when
an ONNX model is loaded, so importing this package stays light.
"""

from __future__ import annotations

from pnpgap.training.evaluation.precision_recall import (
    PrecisionRecall,
    Top1Matches,
    descriptor_top1,
    every_scan_queries,
    label_top1,
    precision_recall,
)
from pnpgap.training.evaluation.protocol import (
    RetrievalResult,
    authors_one_percent_k,
    evaluate_place_recognition,
    evaluate_ranked_lists,
    one_percent_k,
    ranking_depth,
)
from pnpgap.training.evaluation.runner import (
    Embedder,
    compute_descriptors,
    evaluate_folds,
    evaluate_runs,
    evaluate_sequence,
    onnx_embedder,
)

__all__ = [
    "Embedder",
    "PrecisionRecall",
    "RetrievalResult",
    "Top1Matches",
    "authors_one_percent_k",
    "compute_descriptors",
    "descriptor_top1",
    "evaluate_folds",
    "evaluate_place_recognition",
    "evaluate_ranked_lists",
    "evaluate_runs",
    "evaluate_sequence",
    "every_scan_queries",
    "label_top1",
    "one_percent_k",
    "onnx_embedder",
    "precision_recall",
    "ranking_depth",
]
