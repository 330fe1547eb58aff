"""Restricted reading and numpy-1.x-compatible writing of the dataset's ``.pkl`` files.

HORTO-3DLM ships its labels and ground truth as pickles. A plain ``pickle.load`` runs whatever a
file names, so a downloaded dataset could execute code; :func:`load_restricted_pickle` only
rebuilds numpy arrays, scalars, dtypes and plain containers. :func:`write_pickle_atomic` writes
files that numpy 1.x (the authors' tooling) can read: numpy 2 names ``numpy._core`` in its
pickles, which numpy < 1.26 cannot import, so those globals are written under their old
``numpy.core`` names.
"""

from __future__ import annotations

import io
import logging
import pickle
from pathlib import Path
from typing import Any

import numpy as np

from pnpgap_infer.atomic import write_bytes_atomic
from pnpgap_infer.errors import DatasetError

__all__ = ["PICKLE_PROTOCOL", "load_restricted_pickle", "write_pickle_atomic"]

logger = logging.getLogger(__name__)

#: Protocol 4 is read by every Python >= 3.4 and so by every numpy 1.x environment of the authors.
PICKLE_PROTOCOL = 4

_NUMPY_GLOBALS = frozenset(
    {
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "scalar"),
        ("numpy.core.numeric", "_frombuffer"),
        ("numpy._core.numeric", "_frombuffer"),
    }
)
# Plain containers only: nothing that can call, import or touch files.
_BUILTIN_GLOBALS = frozenset(
    {"list", "tuple", "dict", "set", "frozenset", "int", "float", "complex", "bool", "str", "bytes"}
)
# numpy 2 module names mapped back to numpy 1.x names when writing.
_WRITE_AS_NUMPY1 = {
    "numpy._core.multiarray": "numpy.core.multiarray",
    "numpy._core.numeric": "numpy.core.numeric",
}


def _resolve_numpy(module: str, name: str) -> Any:
    """Find an allowed numpy global without importing the deprecated ``numpy.core`` alias."""
    if module == "numpy":
        return getattr(np, name)
    submodule = module.rsplit(".", 1)[1]
    core = getattr(np, "_core", None)
    if core is None:  # numpy 1.x
        core = np.core
    return getattr(getattr(core, submodule), name)


class _RestrictedUnpickler(pickle.Unpickler):
    """An unpickler whose ``find_class`` refuses every global except numpy arrays and containers."""

    def __init__(self, file: io.BufferedIOBase, path: Path) -> None:
        super().__init__(file)
        self._path = path

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _NUMPY_GLOBALS:
            return _resolve_numpy(module, name)
        if module == "builtins" and name in _BUILTIN_GLOBALS:
            return super().find_class(module, name)
        raise DatasetError(
            f"{self._path}: refused to load global '{module}.{name}'; dataset pickles may only "
            "hold numpy arrays, numpy scalars and plain lists/tuples/dicts"
        )


def load_restricted_pickle(path: str | Path) -> object:
    """Load a dataset pickle that may hold only numpy arrays/scalars/dtypes and plain containers.

    Args:
        path: the ``.pkl`` file.

    Returns:
        The unpickled object.

    Raises:
        DatasetError: the file is missing, truncated, not a pickle, or names a refused global.
    """
    path = Path(path)
    try:
        with path.open("rb") as handle:
            return _RestrictedUnpickler(handle, path).load()
    except DatasetError:
        raise
    except FileNotFoundError as err:
        raise DatasetError(f"{path}: file not found (expected a pickle file)") from err
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, IndexError) as err:
        raise DatasetError(
            f"{path}: not a readable pickle (truncated or corrupt?): {type(err).__name__}: {err}"
        ) from err
    except OSError as err:
        raise DatasetError(f"{path}: cannot read: {err}") from err


class _Numpy1Pickler(pickle._Pickler):  # the pure-Python pickler: save_global can be overridden
    """Pure-Python pickler that writes numpy 2 globals under their numpy 1.x module names."""

    def save_global(self, obj: Any, name: str | None = None) -> None:
        module = getattr(obj, "__module__", None)
        qualname = name if name is not None else getattr(obj, "__qualname__", None)
        if module in _WRITE_AS_NUMPY1 and isinstance(qualname, str):
            # GLOBAL (text) opcode: valid in every protocol, read by numpy 1.x and 2.x alike.
            old = _WRITE_AS_NUMPY1[module]
            pickler: Any = self  # typeshed does not describe _Pickler's internals
            pickler.write(pickle.GLOBAL + f"{old}\n{qualname}\n".encode("ascii"))
            pickler.memoize(obj)
            return
        pickle._Pickler.save_global(self, obj, name)  # type: ignore[attr-defined]


def dumps_numpy1(obj: object) -> bytes:
    """Pickle ``obj`` (protocol :data:`PICKLE_PROTOCOL`) so numpy 1.x and 2.x both read it."""
    buffer = io.BytesIO()
    _Numpy1Pickler(buffer, protocol=PICKLE_PROTOCOL).dump(obj)
    return buffer.getvalue()


def write_pickle_atomic(path: str | Path, obj: object) -> Path:
    """Atomically write ``obj`` as a pickle that the authors' numpy 1.x tooling can read.

    Args:
        path: destination ``.pkl`` file (parent folders are created).
        obj: numpy arrays/scalars inside plain containers.

    Returns:
        The written path.
    """
    path = write_bytes_atomic(path, dumps_numpy1(obj))
    logger.debug("wrote %s", path)
    return path
