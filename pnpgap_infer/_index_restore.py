"""Decoding one saved generation of the place database from its verified file bytes.

:func:`restore_generation` turns the payloads that ``read_data_files`` checked (size and
sha256) into the in-memory parts: the FAISS index, the place ids, the metadata columns and the
stage-2 signatures, checking every length against the manifest before anything is allocated.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ._faiss_check import check_faiss_bytes
from ._index_files import parse_ids
from ._index_metadata import MetadataColumns, parse_metadata
from ._index_npz import check_npz
from .errors import IndexMismatchError
from .verify.store import SignatureStore, VerificationSpec

__all__ = ["RestoredGeneration", "restore_generation"]


@dataclass(frozen=True)
class RestoredGeneration:
    """The decoded parts of one generation."""

    index: Any
    ids: list[str]
    columns: MetadataColumns
    signatures: SignatureStore | None


def restore_generation(
    faiss: Any,
    manifest_path: Path,
    manifest: dict[str, Any],
    payloads: dict[str, bytes],
    dim: int,
    verification: VerificationSpec | None,
) -> RestoredGeneration:
    """Decode a generation's payloads (keys ``faiss``, ``ids``, ``metadata``, ``signatures``).

    Raises:
        IndexMismatchError: a file that disagrees with the manifest or cannot be decoded (the
            file is named).
    """
    count = int(manifest["count"])
    version = int(manifest["format_version"])
    files = manifest["files"]
    folder = manifest_path.parent
    index = _faiss_index(faiss, folder / files["faiss"]["name"], payloads["faiss"], dim, count)
    ids = parse_ids(folder / files["ids"]["name"], payloads["ids"], count, version)
    columns = parse_metadata(
        folder / files["metadata"]["name"], payloads["metadata"], count, version
    )
    signatures: SignatureStore | None = None
    if verification is not None:
        signature_path = folder / files["signatures"]["name"]
        cells = (count, verification.scan_context.num_rings, verification.scan_context.num_sectors)
        check_npz(
            signature_path,
            payloads["signatures"],
            {
                "contexts": ("u", cells),
                "present": ("b", (count,)),
                "offsets": ("i", (count + 1,)),
                "points": ("i", (None, 3)),
            },
        )
        signatures = SignatureStore.decode(
            signature_path, payloads["signatures"], count, verification
        )
    return RestoredGeneration(index, ids, columns, signatures)


def _faiss_index(faiss: Any, faiss_path: Path, data: bytes, dim: int, count: int) -> Any:
    # Every length in the file is checked against its real bytes before FAISS allocates.
    check_faiss_bytes(faiss_path, data, dim, count)
    try:
        index = faiss.deserialize_index(np.frombuffer(data, dtype=np.uint8))
    except (RuntimeError, MemoryError) as err:
        raise IndexMismatchError(f"{faiss_path}: not a readable FAISS index ({err})") from err
    if index.d != dim or index.metric_type != faiss.METRIC_INNER_PRODUCT:
        raise IndexMismatchError(
            f"{faiss_path}: FAISS index is {index.d}-d with metric {index.metric_type}, the "
            f"manifest says {dim}-d inner product"
        )
    if index.ntotal != count:
        raise IndexMismatchError(
            f"{faiss_path}: holds {index.ntotal} descriptors, the manifest says {count}"
        )
    return index
