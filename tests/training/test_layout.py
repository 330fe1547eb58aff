"""Readers and writers of the HORTO-3DLM files."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
from pnpgap.training.ground_truth import EvalGroundTruth, TrainingTuples
from pnpgap.training.layout import (
    list_scan_files,
    read_eval_ground_truth,
    read_kitti_poses,
    read_positions,
    read_segment_labels,
    read_training_tuples,
    scan_file_name,
    segment_labels_from_rectangles,
    write_eval_ground_truth,
    write_positions,
    write_scan_bin,
    write_segment_labels,
    write_training_tuples,
)
from pnpgap.training.safe_pickle import load_restricted_pickle

from pnpgap_infer.errors import DatasetError


def test_list_scan_files_only_bin_sorted(tmp_path: Path) -> None:
    for name in ("0000002.bin", "0000000.bin", "0000001.bin", "notes.txt", "0000003.pcd"):
        (tmp_path / name).write_bytes(b"")
    (tmp_path / "sub.bin").mkdir()
    assert [p.name for p in list_scan_files(tmp_path)] == [
        "0000000.bin",
        "0000001.bin",
        "0000002.bin",
    ]
    with pytest.raises(DatasetError, match=r"missing"):
        list_scan_files(tmp_path / "missing")


def test_scan_file_name_is_seven_digits() -> None:
    assert scan_file_name(42) == "0000042.bin"


def test_read_positions_pads_and_skips_blank_lines(tmp_path: Path) -> None:
    path = tmp_path / "positions.txt"
    path.write_text("1 2 3\n\n4 5\n6\n7 8 9 10\n")
    np.testing.assert_array_equal(
        read_positions(path), [[1, 2, 3], [4, 5, 0], [6, 0, 0], [7, 8, 9]]
    )


def test_read_positions_names_bad_line(tmp_path: Path) -> None:
    path = tmp_path / "positions.txt"
    path.write_text("1 2 3\n1 two 3\n")
    with pytest.raises(DatasetError) as info:
        read_positions(path)
    assert str(path) in str(info.value) and "line 2" in str(info.value)
    with pytest.raises(DatasetError, match=r"not found"):
        read_positions(tmp_path / "absent.txt")


def test_positions_round_trip(tmp_path: Path) -> None:
    positions = np.array([[1.23456, -2.5, 0.01], [100.0, 200.125, -3.0]])
    path = write_positions(tmp_path / "positions.txt", positions)
    np.testing.assert_allclose(read_positions(path), positions, atol=5e-5)
    assert path.read_text().splitlines()[0] == "1.2346 -2.5000 0.0100"


def test_read_kitti_poses_reorders_translation(tmp_path: Path) -> None:
    path = tmp_path / "poses.txt"
    # Row-major 3x4: translation at indices 3 (tx), 7 (ty), 11 (tz).
    path.write_text("1 0 0 10 0 1 0 20 0 0 1 30\n1 0 0 -1 0 1 0 -2 0 0 1 -3\n")
    np.testing.assert_array_equal(read_kitti_poses(path), [[10, 30, 20], [-1, -3, -2]])
    path.write_text("1 0 0 10 0 1 0 20\n")
    with pytest.raises(DatasetError, match=r"line 1.*12 numbers"):
        read_kitti_poses(path)


def test_segment_labels_round_trip_as_bare_int32_array(tmp_path: Path) -> None:
    labels = np.array([-1, 0, 1, 1, 4])
    path = write_segment_labels(tmp_path / "point_row_labels.pkl", labels)
    raw = load_restricted_pickle(path)
    assert isinstance(raw, np.ndarray) and raw.dtype == np.int32  # the real files' shape
    read = read_segment_labels(path)
    assert read.dtype == np.int32
    np.testing.assert_array_equal(read, labels)


def test_segment_labels_accept_float_zeros_and_reject_dicts(tmp_path: Path) -> None:
    path = tmp_path / "labels.pkl"
    path.write_bytes(pickle.dumps(np.zeros(3)))  # KITTI-style float zeros
    np.testing.assert_array_equal(read_segment_labels(path), [0, 0, 0])
    path.write_bytes(pickle.dumps({"labels": [1, 2]}))
    with pytest.raises(DatasetError, match=r"labels.pkl.*1-D integer array"):
        read_segment_labels(path)


def test_training_tuples_round_trip_in_real_file_shape(tmp_path: Path) -> None:
    tuples = TrainingTuples(
        anchors=np.array([10, 12], dtype=np.int64),
        positives=np.array([[1], [2]], dtype=np.int64),
        negatives=np.arange(40, dtype=np.int64).reshape(2, 20),
    )
    path = write_training_tuples(tmp_path / "triplet" / "gt.pkl", tuples)
    raw = load_restricted_pickle(path)
    assert isinstance(raw, dict) and sorted(raw) == ["anchors", "negatives", "positives"]
    assert all(isinstance(a, np.integer) for a in raw["anchors"])
    assert raw["anchors"][0].item() == 10  # the authors' loader calls .item()
    assert raw["positives"][1].dtype == np.int64 and raw["negatives"][0].shape == (20,)
    read = read_training_tuples(path)
    for name in ("anchors", "positives", "negatives"):
        np.testing.assert_array_equal(getattr(read, name), getattr(tuples, name))


def test_training_tuples_errors_name_the_file(tmp_path: Path) -> None:
    path = tmp_path / "t.pkl"
    path.write_bytes(pickle.dumps({"anchors": [1], "positives": [np.array([2])]}))
    with pytest.raises(DatasetError, match=r"t.pkl.*missing keys.*negatives"):
        read_training_tuples(path)
    path.write_bytes(
        pickle.dumps(
            {
                "anchors": [1, 2],
                "positives": [np.array([2]), np.array([3])],
                "negatives": [np.arange(3), np.arange(4)],
            }
        )
    )
    with pytest.raises(DatasetError, match=r"different lengths"):
        read_training_tuples(path)


def test_eval_ground_truth_round_trip_with_ragged_positives(tmp_path: Path) -> None:
    truth = EvalGroundTruth(
        anchors=np.array([5, 9], dtype=np.int64),
        positives=(np.array([0, 1, 2], dtype=np.int64), np.array([3], dtype=np.int64)),
    )
    path = write_eval_ground_truth(tmp_path / "eval" / "gt.pkl", truth)
    read = read_eval_ground_truth(path)
    np.testing.assert_array_equal(read.anchors, truth.anchors)
    assert [p.tolist() for p in read.positives] == [[0, 1, 2], [3]]


def test_segment_labels_from_rectangles_half_open_later_wins() -> None:
    rectangles = [(0.0, 10.0, 0.0, 2.0), (10.0, 20.0, 0.0, 2.0), (5.0, 6.0, 0.0, 2.0)]
    positions = np.array(
        [[0.0, 0.0, 0], [9.99, 1.0, 0], [10.0, 1.0, 0], [5.5, 1.0, 0], [20.0, 1.0, 0], [1, 2.0, 0]]
    )
    np.testing.assert_array_equal(
        segment_labels_from_rectangles(positions, rectangles), [0, 0, 1, 2, -1, -1]
    )


def test_write_scan_bin_round_trip(tmp_path: Path) -> None:
    points = np.array([[1, 2, 3, 0.5], [4, 5, 6, 1.0]], dtype=np.float64)
    path = write_scan_bin(tmp_path / "0000000.bin", points)
    assert path.stat().st_size == 2 * 16
    np.testing.assert_array_equal(np.fromfile(path, dtype="<f4").reshape(-1, 4), points)
    with pytest.raises(ValueError, match=r"\(N, 4\)"):
        write_scan_bin(tmp_path / "bad.bin", points[:, :3])
