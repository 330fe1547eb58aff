"""Check a serialised FAISS index before FAISS reads it.

``faiss.deserialize_index`` sizes each array from a length field in the file and allocates it
before reading: a 20 KB file claiming 2**31 floats made it allocate 8 GB (measured) and then
fail. This walker reads the same layout for the three index kinds pnpgap writes
(``IndexFlatIP``, ``IndexHNSWFlat``, ``IndexIVFFlat``; FAISS ``impl/index_read.cpp``) and
checks every length against the bytes that are really there, and the graph and list contents
that searches index by (so a crafted file cannot make a search read out of bounds), without
allocating more than the file itself.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import numpy.typing as npt

from .errors import IndexMismatchError

__all__ = ["check_faiss_bytes"]

_FLAT, _HNSW, _IVF = b"IxFI", b"IHNf", b"IwFl"
_KINDS = {_FLAT: "IndexFlatIP", _HNSW: "IndexHNSWFlat", _IVF: "IndexIVFFlat"}
_METRIC_INNER_PRODUCT = 0


class _Reader:
    def __init__(self, path: Path, data: bytes) -> None:
        self.path = path
        self.data = data
        self.offset = 0

    def fail(self, what: str) -> IndexMismatchError:
        return IndexMismatchError(
            f"{self.path}: not a valid FAISS index written by pnpgap ({what})"
        )

    def take(self, count: int, what: str) -> bytes:
        if count < 0 or count > len(self.data) - self.offset:
            raise self.fail(
                f"{what} claims {count} bytes at offset {self.offset}, the file has "
                f"{len(self.data) - self.offset} left"
            )
        start = self.offset
        self.offset += count
        return self.data[start : self.offset]

    def skip(self, count: int, what: str) -> None:
        """Step over ``count`` bytes (vector data) without copying them."""
        if count < 0 or count > len(self.data) - self.offset:
            raise self.fail(
                f"{what} claims {count} bytes at offset {self.offset}, the file has "
                f"{len(self.data) - self.offset} left"
            )
        self.offset += count

    def unpack(self, layout: str, what: str) -> tuple[int | float, ...]:
        return struct.unpack(layout, self.take(struct.calcsize(layout), what))

    def integer(self, layout: str, what: str) -> int:
        return int(self.unpack(layout, what)[0])

    def vector(self, dtype: str, what: str) -> npt.NDArray[np.generic]:
        """A FAISS ``READVECTOR``: a uint64 element count, then the elements."""
        count = self.integer("<Q", f"{what} length")
        itemsize = np.dtype(dtype).itemsize
        if count > (len(self.data) - self.offset) // itemsize:
            raise self.fail(
                f"{what} claims {count} elements of {itemsize} bytes, the file has "
                f"{len(self.data) - self.offset} bytes left"
            )
        return np.frombuffer(self.take(count * itemsize, what), dtype=dtype)


def check_faiss_bytes(path: Path, data: bytes, dim: int, count: int) -> None:
    """Check that ``data`` is a well-formed pnpgap FAISS index of ``count`` ``dim``-d vectors.

    Raises:
        IndexMismatchError: another index kind, a length beyond the file's bytes, or
            contents inconsistent with the header (the message names ``path``).
    """
    reader = _Reader(path, data)
    _index(reader, dim, count, allowed=(_FLAT, _HNSW, _IVF))


def _header(reader: _Reader, dim: int, count: int, kind: str) -> None:
    d = reader.integer("<i", "dimension")
    ntotal = reader.integer("<q", "vector count")
    reader.take(16, "header")
    reader.take(1, "is_trained flag")
    metric = reader.integer("<i", "metric")
    if d != dim or metric != _METRIC_INNER_PRODUCT:
        raise IndexMismatchError(
            f"{reader.path}: FAISS {kind} is {d}-d with metric {metric}, the manifest says "
            f"{dim}-d inner product ({_METRIC_INNER_PRODUCT})"
        )
    if ntotal != count:
        raise IndexMismatchError(
            f"{reader.path}: holds {ntotal} descriptors, the manifest says {count}"
        )


def _index(reader: _Reader, dim: int, count: int, allowed: tuple[bytes, ...]) -> None:
    fourcc = reader.take(4, "index kind")
    if fourcc not in allowed:
        names = ", ".join(_KINDS[kind] for kind in allowed)
        raise reader.fail(f"index kind {fourcc!r}, expected {names}")
    _header(reader, dim, count, _KINDS[fourcc])
    if fourcc == _FLAT:
        floats = reader.integer("<Q", "vector data length")
        if floats != count * dim:
            raise reader.fail(f"vector data of {floats} floats, expected {count} x {dim}")
        reader.skip(4 * floats, "vector data")
    elif fourcc == _HNSW:
        _hnsw(reader, count)
        _index(reader, dim, count, allowed=(_FLAT,))
    else:
        _ivf(reader, dim, count)


def _hnsw(reader: _Reader, count: int) -> None:
    reader.vector("<f8", "HNSW level probabilities")
    per_level = reader.vector("<i4", "HNSW neighbours per level").astype(np.int64)
    levels = reader.vector("<i4", "HNSW levels").astype(np.int64)
    offsets = reader.vector("<u8", "HNSW offsets")
    neighbors = reader.vector("<i4", "HNSW neighbours")
    entry_point, max_level, ef_construction, ef_search, _ = reader.unpack("<5i", "HNSW settings")
    if len(levels) != count or len(offsets) != count + 1 or len(per_level) < 2:
        raise reader.fail(f"HNSW graph of {len(levels)} nodes, {len(offsets)} offsets")
    if count and (levels.min() < 1 or levels.max() >= len(per_level)):
        raise reader.fail("HNSW node levels out of range")
    slots = per_level[levels] if count else np.zeros(0, np.int64)
    if offsets[0] != 0 or not np.array_equal(np.diff(offsets.astype(np.int64)), slots):
        raise reader.fail("HNSW offsets disagree with the node levels")
    if int(offsets[-1]) != len(neighbors):
        raise reader.fail(f"HNSW {len(neighbors)} neighbour slots, offsets say {offsets[-1]}")
    if len(neighbors) and (neighbors.min() < -1 or neighbors.max() >= count):
        raise reader.fail("HNSW neighbour ids out of range")
    top = int(levels.max()) - 1 if count else -1
    if (count and not 0 <= int(entry_point) < count) or int(max_level) != top:
        raise reader.fail(f"HNSW entry point {entry_point} / top level {max_level}")
    if int(ef_construction) < 1 or int(ef_search) < 1:
        raise reader.fail("HNSW beam widths must be >= 1")


def _ivf(reader: _Reader, dim: int, count: int) -> None:
    nlist = reader.integer("<Q", "IVF list count")
    reader.integer("<Q", "IVF nprobe")
    if not 1 <= nlist <= len(reader.data):
        raise reader.fail(f"IVF list count {nlist}")
    _index(reader, dim, nlist, allowed=(_FLAT,))  # the quantiser: one centroid per list
    if reader.integer("<B", "IVF direct map type") != 0 or len(reader.vector("<i8", "map")):
        raise reader.fail("IVF direct map (pnpgap writes none)")
    if reader.take(4, "inverted lists kind") != b"ilar":
        raise reader.fail("inverted lists are not in-memory array lists")
    lists = reader.integer("<Q", "inverted list count")
    code_size = reader.integer("<Q", "code size")
    if lists != nlist or code_size != 4 * dim:
        raise reader.fail(f"{lists} inverted lists of {code_size}-byte codes")
    layout = reader.take(4, "list sizes layout")
    if layout == b"full":
        sizes = reader.vector("<u8", "list sizes")
        if len(sizes) != nlist:
            raise reader.fail(f"{len(sizes)} list sizes for {nlist} lists")
    elif layout == b"sprs":
        pairs = reader.vector("<u8", "sparse list sizes")
        if len(pairs) % 2 or (len(pairs) and int(pairs[0::2].max()) >= nlist):
            raise reader.fail("sparse list sizes")
        sizes = np.zeros(nlist, np.uint64)
        sizes[pairs[0::2].astype(np.int64)] = pairs[1::2]
    else:
        raise reader.fail(f"list sizes layout {layout!r}")
    if int(sizes.sum(dtype=np.float64)) != count:
        raise reader.fail(f"inverted lists hold {int(sizes.sum())} vectors, expected {count}")
    ids = []
    for size in sizes.tolist():
        if size:
            reader.skip(size * code_size, "inverted list codes")
            ids.append(np.frombuffer(reader.take(8 * size, "inverted list ids"), "<i8"))
    if count and not np.array_equal(np.sort(np.concatenate(ids)), np.arange(count)):
        raise reader.fail("inverted list ids are not the rows 0..count-1, each once")
