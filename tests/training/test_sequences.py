"""load_sequence over the HORTO-3DLM, KITTI and generic folder formats."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pnpgap.training.ground_truth import EvalGroundTruth, TrainingTuples
from pnpgap.training.layout import (
    EVAL_GT_FILE,
    TRIPLET_GT_FILE,
    write_eval_ground_truth,
    write_positions,
    write_scan_bin,
    write_segment_labels,
    write_training_tuples,
)
from pnpgap.training.sequences import (
    SEQUENCE_FORMATS,
    detect_format,
    list_sequences,
    load_sequence,
)

from pnpgap_infer.errors import DatasetError


def _scan(i: int) -> np.ndarray:
    return np.full((5, 4), float(i), dtype=np.float32)


def _horto(seq: Path, count: int = 4, labels: int | None = None) -> Path:
    root = seq / "extracted"
    for i in range(count):
        write_scan_bin(root / "point_cloud" / f"{i:07d}.bin", _scan(i))
    (root / "point_cloud" / "README.txt").write_text("stray file, must be ignored")
    write_positions(root / "positions.txt", np.arange(count * 3).reshape(count, 3))
    write_segment_labels(root / "point_row_labels.pkl", np.arange(labels or count) % 3 - 1)
    return root


def test_horto_sequence_from_seq_or_extracted(tmp_path: Path) -> None:
    root = _horto(tmp_path / "ON22")
    tuples = TrainingTuples(np.array([3]), np.array([[0]]), np.array([[1, 2]]))
    write_training_tuples(root / TRIPLET_GT_FILE, tuples)
    write_eval_ground_truth(root / EVAL_GT_FILE, EvalGroundTruth(np.array([3]), (np.array([0]),)))
    for path in (tmp_path / "ON22", root):
        seq = load_sequence(path)
        assert seq.format == "horto" and seq.name == "ON22" and seq.root == root
        assert [p.name for p in seq.scan_paths] == [f"{i:07d}.bin" for i in range(4)]
        np.testing.assert_array_equal(seq.segments, [-1, 0, 1, -1])
        assert seq.segments.dtype == np.int32 and seq.positions.dtype == np.float64
        assert seq.num_segments == 2 and len(seq) == 4
        assert seq.training_tuples is not None and seq.training_tuples.negatives.shape == (1, 2)
        assert seq.eval_ground_truth is not None and seq.eval_ground_truth.anchors.tolist() == [3]
        assert seq.eval_window_frames is None


def test_horto_count_mismatch_names_file_and_counts(tmp_path: Path) -> None:
    _horto(tmp_path / "OJ22", count=4, labels=5)
    with pytest.raises(DatasetError) as info:
        load_sequence(tmp_path / "OJ22")
    message = str(info.value)
    assert "point_row_labels.pkl has 5 entries" in message and "4 scans" in message
    assert "OJ22" in message


def test_horto_missing_positions(tmp_path: Path) -> None:
    root = _horto(tmp_path / "SJ23")
    (root / "positions.txt").unlink()
    with pytest.raises(DatasetError, match=r"positions.txt"):
        load_sequence(tmp_path / "SJ23", format="horto")


def _kitti(seq: Path, count: int = 3, poses: int | None = None) -> None:
    for i in range(count):
        write_scan_bin(seq / "velodyne" / f"{i:06d}.bin", _scan(i))
    lines = [f"1 0 0 {i} 0 1 0 {10 * i} 0 0 1 {100 * i}" for i in range(poses or count)]
    (seq / "poses.txt").write_text("\n".join(lines) + "\n")


def test_kitti_sequence(tmp_path: Path) -> None:
    _kitti(tmp_path / "00")
    seq = load_sequence(tmp_path / "00")
    assert seq.format == "kitti" and seq.num_segments == 1
    np.testing.assert_array_equal(seq.positions[2], [2, 200, 20])  # (tx, tz, ty)
    np.testing.assert_array_equal(seq.segments, [0, 0, 0])


def test_kitti_poses_beside_sequences_folder(tmp_path: Path) -> None:
    _kitti(tmp_path / "sequences" / "05")
    (tmp_path / "sequences" / "05" / "poses.txt").rename(tmp_path / "05.txt")
    (tmp_path / "poses").mkdir()
    (tmp_path / "05.txt").rename(tmp_path / "poses" / "05.txt")
    assert len(load_sequence(tmp_path / "sequences" / "05")) == 3


def test_kitti_missing_or_wrong_poses(tmp_path: Path) -> None:
    _kitti(tmp_path / "02", count=3, poses=2)
    with pytest.raises(DatasetError, match=r"poses.txt has 2 entries but there are 3 scans"):
        load_sequence(tmp_path / "02")
    (tmp_path / "02" / "poses.txt").unlink()
    with pytest.raises(DatasetError, match=r"no poses found.*poses.txt"):
        load_sequence(tmp_path / "02")


def test_generic_folder_with_scans_dir_and_segments(tmp_path: Path) -> None:
    seq = tmp_path / "field"
    (seq / "scans").mkdir(parents=True)
    for i in range(3):
        np.save(seq / "scans" / f"scan_{i:03d}.npy", _scan(i)[:, :3])
    (seq / "positions.txt").write_text("0 0 0\n1 0 0\n2 0 0\n")
    (seq / "segments.txt").write_text("0\n1\n1\n")
    data = load_sequence(seq)
    assert data.format == "folder" and data.num_segments == 2
    assert [p.suffix for p in data.scan_paths] == [".npy"] * 3
    (seq / "segments.txt").write_text("0\n1\n")
    with pytest.raises(DatasetError, match=r"segments.txt has 2 entries but there are 3 scans"):
        load_sequence(seq)
    (seq / "segments.txt").write_text("0\nx\n1\n")
    with pytest.raises(DatasetError, match=r"segments.txt, line 2"):
        load_sequence(seq)


def test_generic_folder_flat_with_kitti_poses(tmp_path: Path) -> None:
    for i in range(2):
        write_scan_bin(tmp_path / f"{i}.bin", _scan(i))
    (tmp_path / "poses.txt").write_text("1 0 0 1 0 1 0 2 0 0 1 3\n1 0 0 4 0 1 0 5 0 0 1 6\n")
    data = load_sequence(tmp_path, format="folder")
    np.testing.assert_array_equal(data.positions, [[1, 3, 2], [4, 6, 5]])
    assert data.segments.tolist() == [0, 0]


def test_generic_folder_without_positions_names_expected_files(tmp_path: Path) -> None:
    write_scan_bin(tmp_path / "0.bin", _scan(0))
    with pytest.raises(DatasetError) as info:
        load_sequence(tmp_path)
    assert "positions.txt" in str(info.value) and "poses.txt" in str(info.value)
    assert str(tmp_path) in str(info.value)


def test_unknown_format_lists_valid_ones(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match=r"unknown sequence format 'rosbag'.*horto"):
        load_sequence(tmp_path, format="rosbag")
    assert sorted(SEQUENCE_FORMATS) == ["folder", "horto", "kitti"]


def test_detect_format_and_list_sequences(tmp_path: Path) -> None:
    _horto(tmp_path / "B")
    _horto(tmp_path / "A")
    _kitti(tmp_path / "C")
    (tmp_path / "empty").mkdir()
    assert detect_format(tmp_path / "A") == "horto" and detect_format(tmp_path / "C") == "kitti"
    assert [p.name for p in list_sequences(tmp_path)] == ["A", "B", "C"]
    assert list_sequences(tmp_path / "A") == [tmp_path / "A"]
    with pytest.raises(DatasetError, match=r"no sequences found"):
        list_sequences(tmp_path / "empty")
    with pytest.raises(DatasetError, match=r"no such folder"):
        list_sequences(tmp_path / "nope")


def test_folder_suffixes_match_the_scan_readers() -> None:
    from pnpgap.training.sequences import SCAN_SUFFIXES

    from pnpgap_infer.io import READERS

    assert set(SCAN_SUFFIXES) == set(READERS)
