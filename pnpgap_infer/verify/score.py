"""The fixed, calibrated map from match evidence to ``Match.score`` in [0, 1].

Both maps are logistic functions fitted once (logistic regression, true match = within 10 m
and in the same row segment) on the top-1 answers of the robot loop over held-out synthetic
fields (orchard, cherry, strawberry-tunnel; seeds 7001-7003, never used in training) with the
shipped default model, 200 stage-1 candidates and 20 x 60 Scan Contexts to 50 m. The
constants are fixed, so a score means the same in every database and can be compared with one
threshold; a model trained elsewhere may want its own fit.

- stage 1 only: ``sigmoid(STAGE1_BIAS + STAGE1_SLOPE * similarity)``. The shipped model's
  similarities of true and false top-1 matches overlap (both near 0.99), so this score stays
  low and flat: stage 1 alone cannot tell a loop closure;
- after stage 2: ``sigmoid(STAGE2_BIAS + STAGE2_SLOPE * evidence)`` with
  ``evidence = STAGE2_SIMILARITY_WEIGHT * similarity - scan_context_distance``, the quantity
  stage 2 ranks by (weight chosen by recall@1 on the same fields), so ranking by score and by
  evidence agree.
"""

from __future__ import annotations

import math

__all__ = [
    "STAGE1_BIAS",
    "STAGE1_SLOPE",
    "STAGE2_BIAS",
    "STAGE2_SIMILARITY_WEIGHT",
    "STAGE2_SLOPE",
    "VERIFY_MIN_SCORE",
    "stage1_score",
    "stage2_evidence",
    "stage2_score",
]

STAGE1_BIAS = -11.9881
STAGE1_SLOPE = 11.8917
STAGE2_SIMILARITY_WEIGHT = 0.5
STAGE2_BIAS = -4.4342
STAGE2_SLOPE = 15.4183
#: ``Match.verified`` needs at least this stage-2 score: single-query precision 0.986 / 0.987
#: (recall 0.83 / 0.72) on the orchard / cherry fields above.
VERIFY_MIN_SCORE = 0.7


def _sigmoid(value: float) -> float:
    if value >= 0:
        return 1.0 / (1.0 + math.exp(-value))
    exp = math.exp(value)
    return exp / (1.0 + exp)


def stage1_score(similarity: float) -> float:
    """Score of a descriptor-only match from its inner-product similarity."""
    return _sigmoid(STAGE1_BIAS + STAGE1_SLOPE * similarity)


def stage2_evidence(similarity: float, scan_context_distance: float) -> float:
    """What stage 2 ranks candidates by: higher is more alike."""
    return STAGE2_SIMILARITY_WEIGHT * similarity - scan_context_distance


def stage2_score(similarity: float, scan_context_distance: float) -> float:
    """Score of a verified candidate from its similarity and Scan Context distance."""
    return _sigmoid(STAGE2_BIAS + STAGE2_SLOPE * stage2_evidence(similarity, scan_context_distance))
