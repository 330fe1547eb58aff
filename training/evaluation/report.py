"""Rich tables of retrieval results: runs, per-segment Recall@1, fold tables with a MEAN column."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from pnpgap.training.evaluation.protocol import RetrievalResult
from rich.console import Console
from rich.table import Table

__all__ = [
    "METRICS",
    "fold_table",
    "mean_over_folds",
    "methods_mean_table",
    "methods_table",
    "print_results",
    "results_table",
    "segment_table",
]

# Metric name -> column title; the authors' "1%" is labelled with what it really is.
METRICS = {
    "recall_at_1": "R@1",
    "recall_at_1pct": "R@1%",
    "recall_at_authors_1pct": 'R@max(25,1%) (authors\' "1%")',
}


def _pct(value: float) -> str:
    return "-" if np.isnan(value) else f"{100 * value:.1f}"


def results_table(results: Mapping[str, RetrievalResult], *, title: str = "Retrieval") -> Table:
    """One row per run: counted queries, Recall@1, the true Recall@1%, the authors' variant."""
    table = Table(title=title)
    table.add_column("run")
    table.add_column("queries (counted/total)", justify="right")
    table.add_column("R@1 %", justify="right")
    table.add_column("R@1% %", justify="right")
    table.add_column("k", justify="right")
    table.add_column("R@max(25,1%) %", justify="right")
    table.add_column("k", justify="right")
    for name, result in results.items():
        table.add_row(
            name,
            f"{result.num_counted}/{result.num_queries}",
            _pct(result.recall_at_1),
            _pct(result.recall_at_1pct),
            str(result.recall_at_1pct_k),
            _pct(result.recall_at_authors_1pct),
            str(result.authors_1pct_k),
        )
    table.caption = (
        "R@1%: k = round(1% of the sequence's scans); R@max(25,1%): the value the authors "
        "report as Recall@1%"
    )
    return table


def segment_table(
    results: Mapping[str, RetrievalResult], *, title: str = "R@1 per segment (%)"
) -> Table:
    """Per-segment Recall@1, one row per run, one column per segment label (S1 = label 0)."""
    labels = sorted({label for r in results.values() for label in r.per_segment_recall_at_1})
    table = Table(title=title)
    table.add_column("run")
    for label in labels:
        table.add_column(f"S{label + 1}" if label >= 0 else "none", justify="right")
    for name, result in results.items():
        table.add_row(
            name,
            *[_pct(result.per_segment_recall_at_1.get(label, float("nan"))) for label in labels],
        )
    return table


def mean_over_folds(folds: Mapping[str, RetrievalResult], metric: str = "recall_at_1") -> float:
    """Unweighted mean of a metric over folds (held-out sequences), as the paper's MEAN column."""
    if metric not in METRICS:
        raise ValueError(f"unknown metric {metric!r}; choose one of {sorted(METRICS)}")
    if not folds:
        return float("nan")
    return float(np.mean([getattr(result, metric) for result in folds.values()]))


def fold_table(
    runs: Mapping[str, Mapping[str, RetrievalResult]],
    *,
    metric: str = "recall_at_1",
    title: str | None = None,
) -> Table:
    """The paper's cross-validation/cross-domain table: runs x held-out sequences, plus MEAN.

    Args:
        runs: run name -> {held-out sequence name -> its result}.
        metric: one of :data:`METRICS`.
        title: table title; defaults to the metric's name.
    """
    if metric not in METRICS:
        raise ValueError(f"unknown metric {metric!r}; choose one of {sorted(METRICS)}")
    sequences: list[str] = []
    for folds in runs.values():
        sequences.extend(name for name in folds if name not in sequences)
    table = Table(title=title or f"{METRICS[metric]} (%)")
    table.add_column("run")
    for name in sequences:
        table.add_column(name, justify="right")
    table.add_column("MEAN", justify="right", style="bold")
    for run, folds in runs.items():
        cells = [_pct(getattr(folds[name], metric)) if name in folds else "-" for name in sequences]
        table.add_row(run, *cells, _pct(mean_over_folds(folds, metric)))
    return table


def print_results(
    results: Mapping[str, RetrievalResult], *, console: Console | None = None
) -> None:
    """Print the summary table and, when there are segment labels, the per-segment table."""
    out = console or Console()
    out.print(results_table(results))
    if any(len(r.per_segment_recall_at_1) > 1 for r in results.values()):
        out.print(segment_table(results))


def _ms(value: float) -> str:
    return "-" if np.isnan(value) else f"{value:.2f}"


def methods_table(results: Mapping[str, Any], *, title: str = "Methods") -> Table:
    """One row per method on one sequence: recall protocol, precision-recall and time.

    Args:
        results: method name -> :class:`~.baselines_eval.MethodResult`.
    """
    table = Table(title=title)
    for column in (
        "method",
        "queries (counted/total)",
        "R@1 %",
        "R@1% %",
        "F1max",
        "R@95%P %",
        "R@100%P %",
        "ms/query",
    ):
        table.add_column(column, justify="left" if column == "method" else "right")
    for name, item in results.items():
        result, pr = item.result, item.pr
        table.add_row(
            name,
            f"{result.num_counted}/{result.num_queries}",
            _pct(result.recall_at_1),
            _pct(result.recall_at_1pct),
            f"{pr.f1_max:.3f}",
            _pct(pr.recall_at_precision[0.95]),
            _pct(pr.recall_at_precision[1.0]),
            _ms(item.timing["ms_per_query"]),
        )
    table.caption = (
        "R@1, R@1%: the paper's protocol; F1max, R@xx%P: precision-recall over every scan "
        "(an accepted top-1 of a scan without a revisit is a false positive); ms/query: "
        "describing one scan plus searching, on this machine"
    )
    return table


def methods_mean_table(summary: Mapping[str, Any], *, title: str = "MEAN over sequences") -> Table:
    """The ``mean`` block of :func:`~.baselines_eval.methods_summary` as a table."""
    table = Table(title=title)
    for column in ("method", "R@1 %", "R@1% %", "F1max", "R@95%P %", "R@100%P %", "ms/query"):
        table.add_column(column, justify="left" if column == "method" else "right")
    for name, mean in summary["mean"].items():
        table.add_row(
            name,
            _pct(mean["recall_at_1"]),
            _pct(mean["recall_at_1pct"]),
            f"{mean['f1_max']:.3f}",
            _pct(mean["recall_at_95p"]),
            _pct(mean["recall_at_100p"]),
            _ms(mean["ms_per_query"]),
        )
    return table
