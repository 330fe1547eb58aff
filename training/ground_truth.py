"""Ground-truth containers shared by tuple mining, the evaluation protocol and the file layout.

Indices are 0-based scan positions within one sequence (its sorted scan list).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = ["EvalGroundTruth", "TrainingTuples"]


@dataclass(frozen=True)
class TrainingTuples:
    """Training tuples (anchor, closest positive, m negatives), as in the paper's Sec. III-C B1.

    Attributes:
        anchors: (T,) int64 anchor scan indices.
        positives: (T, P) int64, the closest positive(s) of each anchor (P = 1 in the paper).
        negatives: (T, M) int64, the negatives of each anchor (M = 20 in the paper).
    """

    anchors: npt.NDArray[np.int64]
    positives: npt.NDArray[np.int64]
    negatives: npt.NDArray[np.int64]

    def __post_init__(self) -> None:
        count = len(self.anchors)
        if self.anchors.ndim != 1:
            raise ValueError(f"anchors must be 1-D, got shape {self.anchors.shape}")
        for name in ("positives", "negatives"):
            array = getattr(self, name)
            if array.ndim != 2 or array.shape[0] != count:
                raise ValueError(f"{name} must have shape ({count}, k), got {array.shape}")

    def __len__(self) -> int:
        return len(self.anchors)


@dataclass(frozen=True)
class EvalGroundTruth:
    """Evaluation queries (revisit anchors) and, for information, their true revisits.

    Attributes:
        anchors: (Q,) int64 query scan indices.
        positives: one int64 array per query with its true revisits (may differ in length).
    """

    anchors: npt.NDArray[np.int64]
    positives: tuple[npt.NDArray[np.int64], ...]

    def __post_init__(self) -> None:
        if self.anchors.ndim != 1:
            raise ValueError(f"anchors must be 1-D, got shape {self.anchors.shape}")
        if len(self.positives) != len(self.anchors):
            raise ValueError(
                f"{len(self.anchors)} anchors but {len(self.positives)} positive lists"
            )

    def __len__(self) -> int:
        return len(self.anchors)
