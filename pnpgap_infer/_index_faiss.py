"""The place database's FAISS side: building the index, growing it, and one filtered search.

Kept apart from :mod:`pnpgap_infer.index` so the database class deals in rows and metadata
while this module holds every FAISS call and its tuning (IVF training, HNSW ``efSearch``,
OpenMP threads), and faiss stays imported on first use only.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
import numpy.typing as npt

from ._index_spec import IndexSpec
from .hints import needs

__all__ = ["add_vectors", "faiss_module", "new_index", "search_index", "storage_of"]

logger = logging.getLogger(__name__)

SINGLE_THREAD_MAX_PLACES = 200_000
FAISS_HINT = needs("the place database", "faiss", packages=["faiss-cpu"])


def faiss_module() -> Any:
    """faiss, imported on first use so ``import pnpgap_infer`` and ``pnpgap --help`` stay fast."""
    try:
        import faiss
    except ImportError as err:
        raise ImportError(FAISS_HINT) from err
    return faiss


def storage_of(index: Any) -> str:
    """The kind of a live FAISS index: ``"hnsw"``, ``"ivf"`` or ``"flat"``."""
    faiss = faiss_module()
    if isinstance(index, faiss.IndexHNSW):
        return "hnsw"
    if isinstance(index, faiss.IndexIVF):
        return "ivf"
    return "flat"


def new_index(spec: IndexSpec, dim: int, *, trained_ivf: bool) -> Any:
    """An empty inner-product index for ``spec``; IVF starts flat until it has enough places
    to train on (``trained_ivf=False``)."""
    faiss = faiss_module()
    if spec.index_type == "hnsw":
        index = faiss.IndexHNSWFlat(dim, spec.hnsw_m, faiss.METRIC_INNER_PRODUCT)
        index.hnsw.efConstruction = spec.hnsw_ef_construction
        return index
    if spec.index_type == "ivf" and trained_ivf:
        quantizer = faiss.IndexFlatIP(dim)
        return faiss.IndexIVFFlat(quantizer, dim, spec.ivf_nlist, faiss.METRIC_INNER_PRODUCT)
    return faiss.IndexFlatIP(dim)


def add_vectors(index: Any, spec: IndexSpec, vectors: npt.NDArray[np.float32]) -> Any:
    """Add ``vectors`` (M, D) to ``index``; returns the index to keep, a newly trained IVF one
    once a flat stand-in reaches ``spec.ivf_train_size`` places."""
    index.add(vectors)
    if spec.index_type == "ivf" and storage_of(index) == "flat":
        total = index.ntotal
        if total >= spec.ivf_train_size:
            staged = index.reconstruct_n(0, total)
            trained = new_index(spec, index.d, trained_ivf=True)
            trained.train(staged)
            trained.add(staged)
            logger.debug("trained IVF (%d cells) on %d places", spec.ivf_nlist, total)
            return trained
    return index


def search_index(
    index: Any,
    spec: IndexSpec,
    query: npt.NDArray[np.float32],
    k: int,
    allowed: int | npt.NDArray[np.bool_],
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.int64]]:
    """Similarities and rows of the ``k`` best of ``allowed`` rows for one query (1, D).

    ``allowed`` is either a row count (rows ``0..allowed-1``) or a boolean mask over all rows;
    rows are ``-1`` where fewer than ``k`` qualify.
    """
    faiss = faiss_module()
    keep_alive: Any = None
    selector: Any = None
    if isinstance(allowed, np.ndarray):
        keep_alive = np.packbits(allowed, bitorder="little")
        selector = faiss.IDSelectorBitmap(len(allowed), faiss.swig_ptr(keep_alive))
    elif allowed < index.ntotal:
        selector = faiss.IDSelectorRange(0, allowed)
    storage = storage_of(index)
    if storage == "hnsw":
        params = faiss.SearchParametersHNSW(efSearch=max(spec.hnsw_ef_search, k))
    elif storage == "ivf":
        params = faiss.SearchParametersIVF(nprobe=spec.ivf_nprobe)
    else:
        params = faiss.SearchParameters()
    if selector is not None:
        params.sel = selector
    if index.ntotal <= SINGLE_THREAD_MAX_PLACES:
        # One query: OpenMP start-up costs more than the scan itself (12 ms on 2 threads vs
        # 1.7 ms on one at 10k places, measured). The setting is the calling thread's.
        faiss.omp_set_num_threads(1)
    similarities, rows = index.search(query, k, params=params)
    del keep_alive  # the bitmap must outlive the search call above
    return similarities[0], rows[0]
