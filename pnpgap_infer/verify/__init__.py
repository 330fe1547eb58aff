"""Stage-2 verification of place candidates: Scan Context signatures and scan registration."""

from __future__ import annotations

from .scan_context import (
    ScanContextConfig,
    ScanContextIndex,
    ScanContextMatch,
    normalize_columns,
    ring_key,
    scan_context,
    scan_context_distance,
    scan_context_distances,
    search_scan_contexts,
)

__all__ = [
    "ScanContextConfig",
    "ScanContextIndex",
    "ScanContextMatch",
    "normalize_columns",
    "ring_key",
    "scan_context",
    "scan_context_distance",
    "scan_context_distances",
    "search_scan_contexts",
]
