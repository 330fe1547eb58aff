"""Score several methods on the same sequences, queries and protocol, with time per query.

One pass over each sequence's scans feeds every method (each scan is read once); then each
method's ranked lists go through the paper's recall protocol (protocol queries) and the
precision-recall over every scan whose database is not empty.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from pnpgap.training.evaluation.baselines import Method
from pnpgap.training.evaluation.precision_recall import (
    PRECISION_LEVELS,
    PrecisionRecall,
    Top1Matches,
    every_scan_queries,
    label_top1,
    precision_recall,
)
from pnpgap.training.evaluation.protocol import (
    RetrievalResult,
    evaluate_ranked_lists,
    ranking_depth,
)
from pnpgap.training.evaluation.runner import DEFAULT_WINDOW_FRAMES, eval_queries_for
from pnpgap.training.sequences import SequenceData

from pnpgap_infer.io import read_scan
from pnpgap_infer.progress import track

__all__ = ["MethodResult", "evaluate_methods", "methods_summary"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class MethodResult:
    """One method on one sequence.

    Attributes:
        name, kind: the method's run name and family (descriptor, handcrafted, peer, ...).
        result: the recall protocol's figures on the protocol queries.
        pr: precision-recall over every scan.
        top1: every scan's labelled top-1 (for the score histogram).
        timing: describe_ms (per scan), search_ms and ms_per_query (per query).
    """

    name: str
    kind: str
    result: RetrievalResult
    pr: PrecisionRecall
    top1: Top1Matches
    timing: dict[str, float]

    def to_dict(self, *, include_curve: bool = True) -> dict[str, Any]:
        """JSON-ready (nan timings become null)."""
        return {
            "name": self.name,
            "kind": self.kind,
            "recall": self.result.to_dict(include_matches=False),
            "precision_recall": self.pr.to_dict(include_curve=include_curve),
            "timing": {k: (None if np.isnan(v) else float(v)) for k, v in self.timing.items()},
        }


def _window(sequence: SequenceData, window_frames: int | None) -> int:
    if window_frames is not None:
        return window_frames
    if sequence.eval_window_frames is not None:
        return sequence.eval_window_frames
    return DEFAULT_WINDOW_FRAMES


def evaluate_methods(
    sequences: Sequence[SequenceData],
    make_methods: Callable[[], Sequence[Method]],
    *,
    window_frames: int | None = None,
    radius_m: float = 10.0,
    top_k: int = 25,
    use_segments: bool = True,
    show_progress: bool = False,
) -> dict[str, dict[str, MethodResult]]:
    """Every method on every sequence: recall protocol, precision-recall and timing.

    Args:
        sequences: loaded sequences.
        make_methods: builds fresh methods (called once per sequence, so no state leaks).
        window_frames, radius_m, top_k, use_segments: protocol settings (see
            :func:`~.protocol.evaluate_place_recognition`); ``window_frames=None`` takes the
            sequence's own window, else 600.
        show_progress: a progress bar over each sequence's scans.

    Returns:
        method name -> {sequence name -> MethodResult}.

    Raises:
        ValueError: two methods share a name.
    """
    results: dict[str, dict[str, MethodResult]] = {}
    for sequence in sequences:
        methods = list(make_methods())
        names = [m.name for m in methods]
        if len(set(names)) != len(names):
            raise ValueError(f"method names must be unique, got {names}")
        window = _window(sequence, window_frames)
        count = len(sequence)
        depth = ranking_depth(count, top_k)
        for method in methods:
            method.start(count, sequence.positions, window)
            method.set_depth(depth)
        for index, path in track(
            enumerate(sequence.scan_paths),
            description=f"methods on {sequence.name}",
            total=count,
            show_progress=show_progress,
        ):
            points = read_scan(path)
            for method in methods:
                method.observe(index, points)
        queries = every_scan_queries(count, window)
        protocol_queries = eval_queries_for(
            sequence, window_frames=window, radius_m=radius_m, use_segments=use_segments
        )
        for method in methods:
            ranked, scores = method.ranked(queries, depth)
            result = evaluate_ranked_lists(
                queries,
                ranked,
                sequence.positions,
                sequence.segments,
                protocol_queries,
                window_frames=window,
                radius_m=radius_m,
                top_k=top_k,
                use_segments=use_segments,
            )
            top1 = label_top1(
                sequence.positions,
                sequence.segments,
                queries,
                ranked[:, 0] if depth else np.full(len(queries), -1),
                scores[:, 0] if depth else np.full(len(queries), -np.inf),
                window_frames=window,
                radius_m=radius_m,
                use_segments=use_segments,
            )
            results.setdefault(method.name, {})[sequence.name] = MethodResult(
                name=method.name,
                kind=method.kind,
                result=result,
                pr=precision_recall(top1),
                top1=top1,
                timing=method.timing(),
            )
            logger.info(
                "%s on %s: R@1 %.3f, F1max %.3f, %.2f ms/query",
                method.name,
                sequence.name,
                result.recall_at_1,
                results[method.name][sequence.name].pr.f1_max,
                method.timing()["ms_per_query"],
            )
    return results


def _mean(values: Sequence[float]) -> float:
    finite = [v for v in values if not np.isnan(v)]
    return float(np.mean(finite)) if finite else float("nan")


def methods_summary(
    results: Mapping[str, Mapping[str, MethodResult]], *, include_curve: bool = False
) -> dict[str, Any]:
    """JSON-ready: per method and sequence, plus the unweighted MEAN over sequences."""
    mean: dict[str, dict[str, float]] = {}
    for name, per_seq in results.items():
        rows = list(per_seq.values())
        mean[name] = {
            "recall_at_1": _mean([r.result.recall_at_1 for r in rows]),
            "recall_at_1pct": _mean([r.result.recall_at_1pct for r in rows]),
            "f1_max": _mean([r.pr.f1_max for r in rows]),
            **{
                f"recall_at_{round(100 * level)}p": _mean(
                    [r.pr.recall_at_precision[level] for r in rows]
                )
                for level in PRECISION_LEVELS
            },
            "ms_per_query": _mean([r.timing["ms_per_query"] for r in rows]),
        }
    return {
        "methods": {
            name: {seq: r.to_dict(include_curve=include_curve) for seq, r in per_seq.items()}
            for name, per_seq in results.items()
        },
        "mean": mean,
    }
