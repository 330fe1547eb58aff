"""Losses of PointNetPGAP-SLC: LazyTriplet (paper Eq. 5), segment NLL (Eq. 4), their mix (Eq. 6).

Distances follow the authors' ``LazyTripletLoss`` with metric "L2": the plain (not squared)
Euclidean distance with a small epsilon *inside* the square root, so the gradient stays finite
when two descriptors coincide.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = [
    "DISTANCE_EPS",
    "batched_lazy_triplet_loss",
    "combined_loss",
    "descriptor_distance",
    "lazy_triplet_loss",
    "segment_loss",
]

DISTANCE_EPS = 1e-8


def descriptor_distance(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """sqrt(sum((u - v)^2) + eps) over the last axis (broadcasting), clamped below at eps."""
    return torch.sqrt((u - v).pow(2).sum(dim=-1) + DISTANCE_EPS).clamp(min=DISTANCE_EPS)


def lazy_triplet_loss(
    anchor: torch.Tensor, positive: torch.Tensor, negatives: torch.Tensor, margin: float = 0.5
) -> torch.Tensor:
    """LazyTriplet loss of one tuple: max(d(a, p) - min_j d(a, n_j) + margin, 0).

    Args:
        anchor: (d,) descriptor.
        positive: (d,) descriptor of the closest positive.
        negatives: (m, d) descriptors; only the hardest (closest) one counts.
        margin: the triplet margin (paper: 0.5).

    Returns:
        Scalar loss.
    """
    if anchor.ndim != 1 or positive.shape != anchor.shape:
        raise ValueError(f"anchor/positive must be (d,), got {anchor.shape}, {positive.shape}")
    if negatives.ndim != 2 or negatives.shape[0] < 1 or negatives.shape[1] != anchor.shape[0]:
        raise ValueError(f"negatives must be (m>=1, {anchor.shape[0]}), got {negatives.shape}")
    d_ap = descriptor_distance(anchor, positive)
    d_an = descriptor_distance(anchor[None, :], negatives).min()
    return F.relu(d_ap - d_an + margin)


def batched_lazy_triplet_loss(
    anchors: torch.Tensor,
    positives: torch.Tensor,
    pool: torch.Tensor,
    negative_mask: torch.Tensor,
    margin: float = 0.5,
    *,
    hardest: bool = True,
) -> torch.Tensor:
    """LazyTriplet over T tuples that share one pool of candidate negatives.

    Each tuple t uses as negatives the pool members with ``negative_mask[t]`` set (its own mined
    negatives plus any other in-batch scan the mining rule allows), and only the hardest counts.

    Reduction: the **mean** over the tuples that have at least one allowed negative (tuples with
    none are left out; 0 when no tuple has one). The authors sum per-tuple gradients over an
    optimiser step of 5 tuples; with AdamW the overall gradient scale hardly matters, and the
    mean keeps the loss comparable across batch sizes and presets.

    Args:
        anchors: (T, d) descriptors.
        positives: (T, d) descriptors.
        pool: (P, d) candidate negative descriptors.
        negative_mask: (T, P) bool.
        margin: the triplet margin.
        hardest: ``True`` (LazyTriplet): only the closest allowed negative counts; ``False``:
            the mean hinge over all allowed negatives, a softer signal for the first epochs of a
            hard-negative schedule.

    Returns:
        Scalar loss.
    """
    if anchors.ndim != 2 or positives.shape != anchors.shape:
        raise ValueError(
            f"anchors/positives must be (T, d), got {anchors.shape}, {positives.shape}"
        )
    if pool.ndim != 2 or pool.shape[1] != anchors.shape[1]:
        raise ValueError(f"pool must be (P, {anchors.shape[1]}), got {pool.shape}")
    if (
        negative_mask.shape != (anchors.shape[0], pool.shape[0])
        or negative_mask.dtype != torch.bool
    ):
        raise ValueError(
            f"negative_mask must be bool ({anchors.shape[0]}, {pool.shape[0]}), "
            f"got {negative_mask.dtype} {tuple(negative_mask.shape)}"
        )
    d_ap = descriptor_distance(anchors, positives)  # (T,)
    d_all = descriptor_distance(anchors[:, None, :], pool[None, :, :])  # (T, P)
    has_negative = negative_mask.any(dim=1)
    if not bool(has_negative.any()):
        return anchors.sum() * 0.0
    if hardest:
        d_an = d_all.masked_fill(~negative_mask, float("inf")).min(dim=1).values
        losses = F.relu(d_ap[has_negative] - d_an[has_negative] + margin)
        return losses.mean()
    hinges = F.relu(d_ap[:, None] - d_all + margin) * negative_mask
    per_tuple = hinges.sum(dim=1) / negative_mask.sum(dim=1).clamp(min=1)
    return per_tuple[has_negative].mean()


def segment_loss(log_probs: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """SLC loss: NLL of the segment labels, mean over samples whose label is not -1.

    Args:
        log_probs: (B, L) log-probabilities (the SLC head ends in log_softmax).
        labels: (B,) integer labels in [0, L) or -1 for "outside every segment".

    Returns:
        Scalar loss; 0 (still attached to the graph) when every label is -1.
    """
    if log_probs.ndim != 2 or labels.shape != (log_probs.shape[0],):
        raise ValueError(
            f"expected log_probs (B, L) and labels (B,), got {log_probs.shape}, {labels.shape}"
        )
    labels = labels.long()
    valid = labels >= 0
    if not bool(valid.any()):
        return log_probs.sum() * 0.0
    if int(labels.max()) >= log_probs.shape[1]:
        raise ValueError(
            f"segment label {int(labels.max())} >= number of classes {log_probs.shape[1]}"
        )
    return F.nll_loss(log_probs[valid], labels[valid], reduction="mean")


def combined_loss(
    triplet: torch.Tensor, segment: torch.Tensor | None, alpha: float = 0.5
) -> torch.Tensor:
    """Final loss alpha * L_T + (1 - alpha) * L_S; without SLC (``segment=None``) just L_T."""
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    if segment is None:
        return triplet
    return alpha * triplet + (1.0 - alpha) * segment
