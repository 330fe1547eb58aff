"""Which FAISS index backs the place database (:class:`IndexSpec`), as stored in its manifest."""

from __future__ import annotations

import numbers
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

__all__ = ["INDEX_TYPES", "IndexSpec"]

INDEX_TYPES = ("flat", "hnsw", "ivf")
# Bounds on manifest values that size allocations before any data file is read
_MAX_SPEC_VALUE = 1 << 20


@dataclass(frozen=True)
class IndexSpec:
    """Which FAISS index backs the database, and its tuning knobs.

    Attributes:
        index_type: ``"flat"`` (exact inner product, the default), ``"hnsw"`` (graph, fast
            approximate search for large maps) or ``"ivf"`` (inverted lists; exact flat search
            until ``ivf_train_size`` places exist, then trained once on them).
        hnsw_m: HNSW neighbours per node.
        hnsw_ef_construction: HNSW build-time beam width.
        hnsw_ef_search: HNSW query-time beam width (recall vs speed).
        ivf_nlist: IVF cells.
        ivf_nprobe: IVF cells visited per query.
    """

    index_type: str = "flat"
    hnsw_m: int = 32
    hnsw_ef_construction: int = 80
    hnsw_ef_search: int = 64
    ivf_nlist: int = 64
    ivf_nprobe: int = 8

    def __post_init__(self) -> None:
        if self.index_type not in INDEX_TYPES:
            raise ValueError(
                f"index_type must be one of {list(INDEX_TYPES)}, got {self.index_type!r}"
            )
        for name in ("hnsw_m", "hnsw_ef_construction", "hnsw_ef_search", "ivf_nlist", "ivf_nprobe"):
            value = getattr(self, name)
            # FAISS takes C ints: 32.5 or True would fail (or truncate) inside SWIG
            if not isinstance(value, numbers.Integral) or isinstance(value, (bool, np.bool_)):
                raise ValueError(f"{name} must be an integer, got {value!r}")
            value = int(value)
            object.__setattr__(self, name, value)
            if not 1 <= value <= _MAX_SPEC_VALUE:
                raise ValueError(f"{name} must be in 1..{_MAX_SPEC_VALUE}, got {value}")
        if not 1 <= self.ivf_nprobe <= self.ivf_nlist:
            raise ValueError(
                f"ivf_nprobe must be in 1..ivf_nlist ({self.ivf_nlist}), got {self.ivf_nprobe}"
            )

    @property
    def ivf_train_size(self) -> int:
        """Places needed before the IVF quantiser is trained (FAISS asks for ~39 per cell)."""
        return 39 * self.ivf_nlist

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict, as stored in the manifest."""
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> IndexSpec:
        """Inverse of :meth:`to_dict`; an unknown key is an error naming it."""
        unknown = sorted(set(values) - set(cls.__dataclass_fields__))
        if unknown:
            raise ValueError(f"unknown index_spec key(s) {unknown}")
        return cls(**values)
