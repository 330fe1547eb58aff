"""Place-recognition evaluation: the paper's protocol, sequence runs, result tables and plots.

Numpy only. ``plots`` imports matplotlib inside its functions and ``runner`` imports
onnxruntime only when an ONNX model is loaded, so importing this package stays light.
"""

from __future__ import annotations

from pnpgap.training.evaluation.protocol import (
    RetrievalResult,
    authors_one_percent_k,
    evaluate_place_recognition,
    one_percent_k,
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
    "RetrievalResult",
    "authors_one_percent_k",
    "compute_descriptors",
    "evaluate_folds",
    "evaluate_place_recognition",
    "evaluate_runs",
    "evaluate_sequence",
    "one_percent_k",
    "onnx_embedder",
]
