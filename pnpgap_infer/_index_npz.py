"""Checking an NPZ of plain arrays before numpy reads it (the place database's metadata files).

Kept apart from :mod:`pnpgap_infer._index_files` (one concept per module).
"""

from __future__ import annotations

import io
import tokenize
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .errors import IndexMismatchError
from .io.npy import read_npy_header

__all__ = ["check_npz"]


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else f"{text[:77]}..."


def check_npz(
    path: Path, data: bytes, expected: Mapping[str, tuple[str, tuple[int | None, ...]]]
) -> None:
    """Check an NPZ of plain arrays before numpy allocates anything for it.

    ``expected`` maps each array name to its allowed dtype kinds (``"f"``, ``"iu"``, ``"b"``)
    and shape (``None``: any length on that axis). pnpgap writes NPZs uncompressed, so a
    compressed member (a zip bomb) is refused, and each member's ``.npy`` header must
    describe exactly the bytes the member holds: numpy then allocates no more than the
    file's own size.

    Raises:
        IndexMismatchError: a bad zip, other members, compression, strings or objects, or a
            shape that disagrees with ``expected`` or with the member's size.
    """
    wanted = {f"{name}.npy": name for name in expected}
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as archive:
            members = archive.infolist()
            names = sorted(info.filename for info in members)
            if names != sorted(wanted):
                raise IndexMismatchError(
                    f"{path}: holds {_short(names[:8])}, expected the arrays {sorted(expected)}"
                )
            for info in members:
                name = wanted[info.filename]
                if info.compress_type != zipfile.ZIP_STORED or info.file_size != info.compress_size:
                    raise IndexMismatchError(
                        f"{path}: array {name!r} is compressed; pnpgap writes NPZs uncompressed"
                    )
                with archive.open(info) as member:
                    shape, _, dtype = read_npy_header(member)
                    header_bytes = member.tell()
                    while member.read(1 << 20):  # to the end, so zipfile checks the CRC-32
                        pass
                _check_npy_member(path, name, shape, dtype, info.file_size - header_bytes, expected)
    except IndexMismatchError:
        raise
    except _NPZ_ERRORS as err:
        raise IndexMismatchError(f"{path}: not a readable NPZ archive ({err!r})") from err


# What zipfile and numpy's .npy header parser (tokenize + ast.literal_eval) raise on bad bytes
_NPZ_ERRORS = (
    zipfile.BadZipFile,
    zipfile.LargeZipFile,
    ValueError,
    OSError,
    EOFError,
    KeyError,
    NotImplementedError,
    RuntimeError,
    TypeError,
    OverflowError,
    SyntaxError,
    tokenize.TokenError,
    RecursionError,
    MemoryError,
)


def _check_npy_member(
    path: Path,
    name: str,
    shape: tuple[int, ...],
    dtype: np.dtype[Any],
    body_bytes: int,
    expected: Mapping[str, tuple[str, tuple[int | None, ...]]],
) -> None:
    kinds, expected_shape = expected[name]
    if dtype.hasobject or dtype.kind not in kinds or dtype.fields is not None:
        raise IndexMismatchError(
            f"{path}: array {name!r} holds {dtype}, expected {_kind_names(kinds)}"
        )
    if len(shape) != len(expected_shape) or any(
        want is not None and got != want for got, want in zip(shape, expected_shape, strict=True)
    ):
        shown = tuple("N" if want is None else want for want in expected_shape)
        raise IndexMismatchError(f"{path}: {name} has shape {shape}, expected {shown}")
    needed = int(np.prod(shape, dtype=np.float64)) * dtype.itemsize
    if needed != body_bytes:
        raise IndexMismatchError(
            f"{path}: array {name!r} claims {needed} bytes but holds {body_bytes}"
        )


def _kind_names(kinds: str) -> str:
    names = {"f": "floats", "i": "integers", "u": "unsigned integers", "b": "booleans"}
    return " or ".join(names[kind] for kind in kinds)
