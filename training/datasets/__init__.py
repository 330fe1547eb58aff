"""Torch datasets over :class:`pnpgap_infer.sequences.SequenceData`, fed from a scan cache.

One dataset per file, same interface (``__len__``/``__getitem__`` built from sequences + caches):
``TupleDataset`` (training tuples with a shared negative pool) and ``ScanDataset`` (every scan of
a sequence, for validation). ``cache.py`` preprocesses scans once through the shared contract.
"""

from .cache import ScanCache, build_scan_cache
from .scans import ScanDataset
from .tuples import TupleBatch, TupleDataset, segment_classes, to_torch_batch

__all__ = [
    "ScanCache",
    "ScanDataset",
    "TupleBatch",
    "TupleDataset",
    "build_scan_cache",
    "segment_classes",
    "to_torch_batch",
]
