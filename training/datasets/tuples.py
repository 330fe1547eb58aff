"""Training tuples over one or more sequences, batched with a shared pool of negatives.

Several sequences are joined by offsetting scan indices (sequence k's scan i is global index
``offset[k] + i``). Segment labels become SLC classes in one of two ways:

* ``"offset"`` (default): sequence k's label s becomes ``label_offset[k] + s``, so every
  (sequence, segment) pair is its own class; L = the sum of the sequences' segment counts.
* ``"shared"``: labels are used as they are (the authors' code: row i of every field is class i);
  L = the largest segment count.

Label -1 (outside every segment) stays -1 and is ignored by the SLC loss.

A batch of T tuples is one forward pass over a pool of unique scans: the T anchors, the T
positives and ``pool_negatives`` of each tuple's own mined negatives. Every anchor then uses as
negatives every pool member that the mining rule allows for it (checked with
:func:`pnpgap_infer.mining.is_negative_matrix`), always including its own sampled negatives.
This makes each forward count on a CPU: a pool of ~40 scans gives every anchor ~30 negatives.
With ``pool_negatives=0`` a tuple brings only its anchor and positive, and the other tuples'
scans are its negatives (about 2 scans forwarded per tuple).

With ``in_batch_negatives=False`` an anchor uses only its own mined negatives (the paper's
LazyTriplet: the hardest of its m negatives); the other tuples' scans are still forwarded in the
same pass but never enter its loss.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import torch
from pnpgap.training.ground_truth import TrainingTuples
from pnpgap.training.mining import is_negative_matrix, mine_training_tuples
from pnpgap.training.sequences import SequenceData
from torch.utils.data import Dataset

from .cache import ScanCache

__all__ = ["TupleBatch", "TupleDataset", "segment_classes", "to_torch_batch"]

logger = logging.getLogger(__name__)


def segment_classes(
    sequences: Sequence[SequenceData], labelling: str = "offset"
) -> tuple[list[npt.NDArray[np.int64]], int]:
    """Per-sequence SLC class labels and the class count L (see the module docstring)."""
    labels: list[npt.NDArray[np.int64]] = []
    offset = 0
    for seq in sequences:
        raw = seq.segments.astype(np.int64)
        if labelling == "offset":
            labels.append(np.where(raw >= 0, raw + offset, -1))
            offset += seq.num_segments
        elif labelling == "shared":
            labels.append(raw.copy())
        else:
            raise ValueError(f"unknown segment labelling {labelling!r}; choose offset or shared")
    if labelling == "offset":
        return labels, offset
    return labels, max((s.num_segments for s in sequences), default=0)


@dataclass(frozen=True)
class TupleBatch:
    """One training step's input.

    Attributes:
        points: (P, num_points, 3) float32, the pool of unique scans (not yet augmented).
        labels: (P,) int64 SLC classes (-1 ignored).
        anchors: (T,) positions of the anchors in the pool.
        positives: (T,) positions of the positives in the pool.
        negative_mask: (T, P) bool, which pool members are negatives of each anchor.
        scan_ids: (P,) global scan indices of the pool.
    """

    points: npt.NDArray[np.float32]
    labels: npt.NDArray[np.int64]
    anchors: npt.NDArray[np.int64]
    positives: npt.NDArray[np.int64]
    negative_mask: npt.NDArray[np.bool_]
    scan_ids: npt.NDArray[np.int64]


class TupleDataset(Dataset[int]):
    """The training tuples of several sequences; item i is the tuple index i itself.

    A sampler (e.g. ``DistributedSampler``) shuffles and shards tuple indices;
    :meth:`make_batch` turns a list of them into a :class:`TupleBatch`.
    """

    def __init__(
        self,
        sequences: Sequence[SequenceData],
        caches: Sequence[ScanCache],
        *,
        num_negatives: int = 20,
        pool_negatives: int | None = None,
        positive_radius_m: float = 2.0,
        negative_radius_m: float = 10.0,
        roi_frames: int = 100,
        anchor_spacing_m: float = 0.5,
        negative_rule: str = "paper",
        negative_sampling: str = "random",
        use_shipped_tuples: bool = True,
        segment_labelling: str = "offset",
        cross_sequence_negatives: bool = False,
        in_batch_negatives: bool = True,
        warmup_frames: int = 0,
        seed: int = 0,
    ) -> None:
        if len(sequences) != len(caches) or not sequences:
            raise ValueError(f"need one cache per sequence, got {len(sequences)}/{len(caches)}")
        if not in_batch_negatives and pool_negatives == 0:
            raise ValueError(
                "pool_negatives = 0 with in_batch_negatives off leaves no negative at all; "
                "set pool_negatives to None (all m) or > 0"
            )
        self.sequences = list(sequences)
        self.caches = list(caches)
        self.pool_negatives = pool_negatives
        self.positive_radius_m = positive_radius_m
        self.negative_radius_m = negative_radius_m
        self.negative_rule = negative_rule
        self.cross_sequence_negatives = cross_sequence_negatives
        self.in_batch_negatives = in_batch_negatives
        sizes = [len(s) for s in sequences]
        self.offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        self.sequence_of = np.repeat(np.arange(len(sequences)), sizes)
        class_labels, self.num_classes = segment_classes(sequences, segment_labelling)
        self.labels = np.concatenate(class_labels)
        anchors, positives, negatives = [], [], []
        for k, seq in enumerate(sequences):
            tuples = seq.training_tuples if use_shipped_tuples else None
            if tuples is None:
                tuples = mine_training_tuples(
                    seq.positions,
                    seq.segments,
                    positive_radius_m=positive_radius_m,
                    negative_radius_m=negative_radius_m,
                    roi_frames=roi_frames,
                    anchor_spacing_m=anchor_spacing_m,
                    num_negatives=num_negatives,
                    warmup_frames=warmup_frames,
                    negative_rule=negative_rule,
                    negative_sampling=negative_sampling,
                    seed=seed + k,
                )
            else:
                logger.info("%s: using its %d shipped training tuples", seq.name, len(tuples))
            if len(tuples) == 0:
                logger.warning("%s: no training tuples (no revisits within the radius?)", seq.name)
                continue
            offset = self.offsets[k]
            anchors.append(tuples.anchors + offset)
            positives.append(tuples.positives[:, 0] + offset)
            negatives.append(_fixed_width(tuples, num_negatives) + offset)
        if not anchors:
            names = ", ".join(s.name for s in sequences)
            raise ValueError(
                f"no training tuples in {names}: no scan has an earlier pass within "
                f"{positive_radius_m} m outside the last {roi_frames} frames"
            )
        self.anchors = np.concatenate(anchors)
        self.positives = np.concatenate(positives)
        self.negatives = np.concatenate(negatives)
        self.tuple_sequence = self.sequence_of[self.anchors]

    def __len__(self) -> int:
        return len(self.anchors)

    def __getitem__(self, index: int) -> int:
        return index

    def _local(self, global_ids: npt.NDArray[np.int64]) -> tuple[npt.NDArray[np.int64], ...]:
        seq = self.sequence_of[global_ids]
        return seq, global_ids - self.offsets[seq]

    def make_batch(self, tuple_indices: Sequence[int], rng: np.random.Generator) -> TupleBatch:
        """Build the pool, masks and labels of one step; draws resamplings and negatives."""
        idx = np.asarray(tuple_indices, dtype=np.int64)
        own = self.negatives[idx]  # (T, m)
        if self.pool_negatives == 0:
            own = own[:, :0]  # in-batch negatives only: the other tuples' anchors and positives
        elif self.pool_negatives is not None and self.pool_negatives < own.shape[1]:
            picks = np.argsort(rng.random(own.shape), axis=1)[:, : self.pool_negatives]
            own = np.take_along_axis(own, picks, axis=1)
        anchors, positives = self.anchors[idx], self.positives[idx]
        scan_ids, inverse = np.unique(
            np.concatenate([anchors, positives, own.reshape(-1)]), return_inverse=True
        )
        count = len(idx)
        anchor_pos = inverse[:count]
        positive_pos = inverse[count : 2 * count]
        own_pos = inverse[2 * count :].reshape(own.shape)
        if self.in_batch_negatives:
            mask = self._negative_mask(anchors, scan_ids)
        else:
            mask = np.zeros((count, len(scan_ids)), dtype=bool)
        mask[np.arange(count)[:, None], own_pos] = True  # mined negatives always count
        mask[np.arange(count), anchor_pos] = False
        mask[np.arange(count), positive_pos] = False
        seq_ids, local = self._local(scan_ids)
        points = np.empty((len(scan_ids), self.caches[0].num_points, 3), dtype=np.float32)
        for k in np.unique(seq_ids):
            rows = np.flatnonzero(seq_ids == k)
            cache = self.caches[int(k)]
            resampling = rng.integers(0, cache.resamplings, size=len(rows))
            points[rows] = cache.take(local[rows], resampling)
        return TupleBatch(
            points=points,
            labels=self.labels[scan_ids],
            anchors=anchor_pos.astype(np.int64),
            positives=positive_pos.astype(np.int64),
            negative_mask=mask,
            scan_ids=scan_ids.astype(np.int64),
        )

    def _negative_mask(
        self, anchors: npt.NDArray[np.int64], scan_ids: npt.NDArray[np.int64]
    ) -> npt.NDArray[np.bool_]:
        """(T, P): may pool member p serve as a negative of anchor t (mining rule, per sequence)."""
        mask = np.zeros((len(anchors), len(scan_ids)), dtype=bool)
        anchor_seq, anchor_local = self._local(anchors)
        pool_seq, pool_local = self._local(scan_ids)
        for k in np.unique(anchor_seq):
            rows = np.flatnonzero(anchor_seq == k)
            cols = np.flatnonzero(pool_seq == k)
            seq = self.sequences[int(k)]
            if len(cols):
                mask[np.ix_(rows, cols)] = is_negative_matrix(
                    seq.positions,
                    seq.segments,
                    anchor_local[rows],
                    pool_local[cols],
                    positive_radius_m=self.positive_radius_m,
                    negative_radius_m=self.negative_radius_m,
                    negative_rule=self.negative_rule,
                )
            if self.cross_sequence_negatives:
                mask[np.ix_(rows, np.flatnonzero(pool_seq != k))] = True
        return mask


def _fixed_width(tuples: TrainingTuples, width: int) -> npt.NDArray[np.int64]:
    """Negatives with exactly ``width`` columns (shipped files may hold another count)."""
    negatives = tuples.negatives
    if negatives.shape[1] == 0:
        raise ValueError("training tuples without negatives")
    if negatives.shape[1] >= width:
        return negatives[:, :width]
    reps = int(np.ceil(width / negatives.shape[1]))
    return np.tile(negatives, (1, reps))[:, :width]


def to_torch_batch(
    batch: TupleBatch, device: torch.device
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(points, labels, anchors, positives, negative_mask) on ``device``."""
    return (
        torch.from_numpy(batch.points).to(device, non_blocking=True),
        torch.from_numpy(batch.labels).to(device),
        torch.from_numpy(batch.anchors).to(device),
        torch.from_numpy(batch.positives).to(device),
        torch.from_numpy(batch.negative_mask).to(device),
    )
