"""All scans of one sequence in index order, preprocessed: what validation and evaluation embed."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from pnpgap.training.sequences import SequenceData
from torch.utils.data import Dataset

from .cache import ScanCache

__all__ = ["ScanDataset"]


class ScanDataset(Dataset[npt.NDArray[np.float32]]):
    """Item i is scan i as the runtime would feed it: (num_points, 3) float32, resampling 0.

    Resampling 0 of the cache uses the contract's own seed, so descriptors computed here equal
    those of the exported model run through ``pnpgap_infer`` on the same scan files.
    """

    def __init__(self, sequence: SequenceData, cache: ScanCache) -> None:
        if len(cache) != len(sequence):
            raise ValueError(
                f"{sequence.name}: cache {cache.path} holds {len(cache)} scans, "
                f"the sequence {len(sequence)}"
            )
        self.sequence = sequence
        self.cache = cache

    def __len__(self) -> int:
        return len(self.cache)

    def __getitem__(self, index: int) -> npt.NDArray[np.float32]:
        points: npt.NDArray[np.float32] = self.cache.take([index])[0]
        return points

    def batches(self, batch_size: int) -> list[npt.NDArray[np.int64]]:
        """Consecutive index chunks covering every scan (the last one may be shorter, even 1)."""
        return [
            np.arange(start, min(start + batch_size, len(self)), dtype=np.int64)
            for start in range(0, len(self), batch_size)
        ]
