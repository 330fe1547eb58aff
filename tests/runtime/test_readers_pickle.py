"""The restricted dataset unpickler on hostile bytes: a DatasetError, never another exception.

Crafted pickles that use only the allowed globals used to escape as AttributeError or
MemoryError, or allocate what their header declared (BINBYTES8, ``bytes(n)``, arrays).
"""

from __future__ import annotations

import pickle
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pnpgap.training.safe_pickle import load_restricted_pickle

from pnpgap_infer.errors import DatasetError, PnpgapError

BUDGET_BYTES = 64 << 20

CRAFTED = {
    # BUILD on an int: AttributeError before.
    "build_on_int": b"\x80\x04K\x01}\x94b.",
    # bytes(2**48) and bytes(2**30): MemoryError, or a 1 GiB string from 30 bytes.
    "bytes_of_2_48": b"\x80\x04cbuiltins\nbytes\n\x8a\x06\x00\x00\x00\x00\x00\x01\x85R.",
    "bytes_of_2_30": b"\x80\x04cbuiltins\nbytes\nJ\x00\x00\x00\x40\x85R.",
    # A BINBYTES8 of 2**62 bytes holding 3: MemoryError before.
    "binbytes8": b"\x80\x04\x8e" + (2**62).to_bytes(8, "little") + b"abc.",
    # numpy.ndarray(2**40): MemoryError before.
    "ndarray_2_40": b"\x80\x04cnumpy\nndarray\n\x8a\x06\x00\x00\x00\x00\x00\x01\x85R.",
    # _reconstruct(ndarray, (2**27,), 'f8'): a 1 GiB array from a tiny file.
    "reconstruct_1gib": (
        b"\x80\x04cnumpy._core.multiarray\n_reconstruct\ncnumpy\nndarray\n"
        b"J\x00\x00\x00\x08\x85C\x02f8\x87R."
    ),
    "missing_memo": b"\x80\x04h\x05.",
    "long4_beyond_the_end": b"\x80\x04\x8b" + (2**31 - 1).to_bytes(4, "little") + b".",
}


def load_bounded(path: Path) -> object:
    tracemalloc.start()
    try:
        return load_restricted_pickle(path)
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        assert peak < BUDGET_BYTES, f"{path.name}: peak {peak} bytes"


@pytest.mark.parametrize("name", sorted(CRAFTED))
def test_crafted_pickles_are_one_dataset_error(tmp_path: Path, name: str) -> None:
    path = tmp_path / f"{name}.pkl"
    path.write_bytes(CRAFTED[name])
    with pytest.raises(DatasetError) as caught:
        load_bounded(path)
    assert str(path) in str(caught.value) and "\n" not in str(caught.value)


def test_real_dataset_pickles_still_load(tmp_path: Path) -> None:
    labels = np.arange(-1, 5000, dtype=np.int64)
    path = tmp_path / "labels.pkl"
    for protocol in (4, 5):
        path.write_bytes(pickle.dumps({"rows": labels, "pairs": [(1, 2.5)]}, protocol=protocol))
        loaded = load_bounded(path)
        assert isinstance(loaded, dict)
        np.testing.assert_array_equal(loaded["rows"], labels)


def test_special_files_are_refused(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="special file"):
        load_restricted_pickle("/dev/zero")


@settings(
    max_examples=80,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(
    data=st.one_of(
        st.binary(max_size=256),
        st.binary(max_size=64).map(lambda tail: pickle.dumps(np.arange(6.0)) + tail),
        st.integers(0, 200).map(lambda cut: pickle.dumps({"a": np.ones(9)}, protocol=4)[:cut]),
        st.lists(st.integers(0, 255), max_size=40).map(
            lambda ops: b"\x80\x04cnumpy\nndarray\n" + bytes(ops) + b"."
        ),
    )
)
def test_any_bytes_give_an_object_or_a_pnpgap_error(tmp_path: Path, data: bytes) -> None:
    path = tmp_path / "fuzz.pkl"
    path.write_bytes(data)
    try:
        load_bounded(path)
    except PnpgapError as err:
        assert isinstance(err, DatasetError) and str(path) in str(err)
