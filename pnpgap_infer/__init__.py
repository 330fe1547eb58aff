"""pnpgap_infer: the torch-free runtime of pnpgap (numpy + onnxruntime + faiss-cpu).

Robot software uses :class:`PlaceRecognizer`; everything else here supports it.
"""

from __future__ import annotations

from .contract import DESCRIPTOR_DIM, INPUT_NAME, NUM_POINTS, OUTPUT_NAME, PreprocessConfig
from .errors import (
    DatasetError,
    EmptyScanError,
    IndexMismatchError,
    ModelContractError,
    ModelFileError,
    PnpgapError,
    ProviderError,
    ScanFormatError,
)
from .index import Match
from .preprocess import preprocess_batch, preprocess_scan
from .recognizer import PlaceRecognizer

__version__ = "0.1.0"

__all__ = [
    "DESCRIPTOR_DIM",
    "INPUT_NAME",
    "NUM_POINTS",
    "OUTPUT_NAME",
    "DatasetError",
    "EmptyScanError",
    "IndexMismatchError",
    "Match",
    "ModelContractError",
    "ModelFileError",
    "PlaceRecognizer",
    "PnpgapError",
    "PreprocessConfig",
    "ProviderError",
    "ScanFormatError",
    "__version__",
    "preprocess_batch",
    "preprocess_scan",
]
