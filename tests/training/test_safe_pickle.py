"""Restricted unpickling of dataset files and numpy-1.x-compatible writing."""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np
import pytest
from pnpgap.training.safe_pickle import dumps_numpy1, load_restricted_pickle, write_pickle_atomic

from pnpgap_infer.errors import DatasetError


class _Evil:
    def __reduce__(self) -> tuple[object, tuple[str]]:
        return (os.system, ("echo pwned",))


def _layout_objects() -> dict[str, object]:
    return {
        "labels": np.array([-1, 0, 0, 1, 2], dtype=np.int32),
        "triplet": {
            "anchors": [np.int64(5), np.int64(9)],
            "positives": [np.array([1], dtype=np.int64), np.array([2], dtype=np.int64)],
            "negatives": [np.arange(20, dtype=np.int64), np.arange(20, 40, dtype=np.int64)],
        },
        "eval": {"anchors": [3, 4], "positives": [np.array([0, 1]), np.array([1])]},
        "plain": {"a": (1, 2.5, "x", b"y", True, None), "b": [np.float32(1.5)]},
    }


@pytest.mark.parametrize("key", ["labels", "triplet", "eval", "plain"])
def test_round_trip_of_layout_objects(tmp_path: Path, key: str) -> None:
    obj = _layout_objects()[key]
    path = write_pickle_atomic(tmp_path / f"{key}.pkl", obj)
    loaded = load_restricted_pickle(path)
    # Same structure and values as a plain (trusted) load of the same bytes.
    reference = pickle.loads(path.read_bytes())
    assert type(loaded) is type(obj)
    if isinstance(obj, np.ndarray):
        assert isinstance(loaded, np.ndarray) and loaded.dtype == np.int32
        np.testing.assert_array_equal(loaded, obj)
    else:
        assert isinstance(loaded, dict) and isinstance(reference, dict)
        assert loaded.keys() == obj.keys()  # type: ignore[union-attr]
        for name, value in obj.items():  # type: ignore[union-attr]
            for got, want in zip(loaded[name], value, strict=True):
                np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    assert [p.name for p in tmp_path.iterdir()] == [f"{key}.pkl"]  # no temp files left


def test_written_pickles_name_numpy1_modules() -> None:
    data = dumps_numpy1(_layout_objects())
    assert b"numpy._core" not in data
    assert b"numpy.core.multiarray" in data
    assert data[:2] == b"\x80\x04"  # protocol 4


def test_reads_numpy2_native_pickles(tmp_path: Path) -> None:
    path = tmp_path / "native.pkl"
    path.write_bytes(pickle.dumps({"anchors": [np.int64(1)], "x": np.ones((2, 3))}, protocol=5))
    loaded = load_restricted_pickle(path)
    assert isinstance(loaded, dict)
    np.testing.assert_array_equal(loaded["x"], np.ones((2, 3)))


def test_malicious_pickle_is_refused_with_path(tmp_path: Path) -> None:
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps(_Evil()))
    with pytest.raises(DatasetError) as info:
        load_restricted_pickle(path)
    message = str(info.value)
    assert str(path) in message
    assert "system" in message and "refused" in message


def test_refuses_non_container_builtins(tmp_path: Path) -> None:
    path = tmp_path / "eval.pkl"
    path.write_bytes(b"cbuiltins\neval\n(S'1+1'\ntR.")
    with pytest.raises(DatasetError, match=r"builtins.eval"):
        load_restricted_pickle(path)


def test_truncated_file_is_a_dataset_error(tmp_path: Path) -> None:
    full = dumps_numpy1({"anchors": [np.int64(3)] * 10})
    path = tmp_path / "cut.pkl"
    path.write_bytes(full[: len(full) // 2])
    with pytest.raises(DatasetError, match=r"cut.pkl"):
        load_restricted_pickle(path)


def test_garbage_and_missing_files(tmp_path: Path) -> None:
    garbage = tmp_path / "garbage.pkl"
    garbage.write_bytes(b"this is not a pickle")
    with pytest.raises(DatasetError, match=r"garbage.pkl"):
        load_restricted_pickle(garbage)
    with pytest.raises(DatasetError, match=r"not found"):
        load_restricted_pickle(tmp_path / "absent.pkl")
