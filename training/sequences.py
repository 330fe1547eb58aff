"""One numpy description of a LiDAR sequence for every consumer (training, evaluation, demo, index).

Three on-disk formats are understood, listed in :data:`SEQUENCE_FORMATS`:

* ``horto``: HORTO-3DLM ``<seq>/extracted/`` (see :mod:`pnpgap_infer.layout`), real or synthetic;
* ``kitti``: KITTI odometry ``<seq>/velodyne/*.bin`` with ``<seq>/poses.txt`` (or
  ``poses/<seq>.txt`` beside the ``sequences`` folder); every scan is segment 0;
* ``folder``: any folder of scans (``scans/`` or the folder itself) with ``positions.txt`` (x y z
  per line) or a KITTI ``poses.txt``, and optionally ``segments.txt`` (one integer per line).

Scans are not read here (only listed): :mod:`pnpgap_infer.io` reads them.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
from pnpgap.training.ground_truth import EvalGroundTruth, TrainingTuples
from pnpgap.training.layout import (
    EVAL_GT_FILE,
    EXTRACTED_DIR,
    POINT_CLOUD_DIR,
    POSITIONS_FILE,
    SEGMENT_LABELS_FILE,
    TRIPLET_GT_FILE,
    list_scan_files,
    read_eval_ground_truth,
    read_kitti_poses,
    read_positions,
    read_segment_labels,
    read_training_tuples,
)

from pnpgap_infer.errors import DatasetError

__all__ = [
    "SCAN_SUFFIXES",
    "SEQUENCE_FORMATS",
    "SYNTH_INFO_FILE",
    "SequenceData",
    "detect_format",
    "list_sequences",
    "load_sequence",
]

logger = logging.getLogger(__name__)

#: Scan file suffixes of the generic folder format (those :mod:`pnpgap_infer.io` reads).
SCAN_SUFFIXES = (".bin", ".npy", ".pcd", ".ply")
#: Written by ``pnpgap synth`` beside the layout: the generator config and the eval window.
SYNTH_INFO_FILE = "synth_info.json"
KITTI_POSES_FILE = "poses.txt"
SEGMENTS_TXT_FILE = "segments.txt"


@dataclass(frozen=True)
class SequenceData:
    """A sequence's scan paths, positions, segment labels and optional ground truth.

    Attributes:
        name: sequence name (folder name, e.g. ``ON22`` or ``00``).
        root: the folder the files were read from (``<seq>/extracted`` for HORTO-3DLM).
        scan_paths: one path per scan, in scan-index order.
        positions: (N, 3) float64 metric positions, one per scan.
        segments: (N,) int32 segment labels, -1 outside all segments.
        num_segments: number of segment classes (max label + 1; 0 when all are -1).
        training_tuples: precomputed tuples, or None when the sequence ships none.
        eval_ground_truth: precomputed evaluation queries, or None.
        format: the key of :data:`SEQUENCE_FORMATS` that read it.
        eval_window_frames: the evaluation window suited to this sequence's scan rate, when the
            files state one (synthetic sequences do); None means "use the protocol default".
    """

    name: str
    root: Path
    scan_paths: tuple[Path, ...]
    positions: npt.NDArray[np.float64]
    segments: npt.NDArray[np.int32]
    num_segments: int
    training_tuples: TrainingTuples | None
    eval_ground_truth: EvalGroundTruth | None
    format: str
    eval_window_frames: int | None = None

    def __post_init__(self) -> None:
        count = len(self.scan_paths)
        if self.positions.ndim != 2 or self.positions.shape != (count, 3):
            raise DatasetError(
                f"{self.root}: expected positions of shape ({count}, 3), "
                f"found {self.positions.shape}"
            )
        if self.segments.shape != (count,):
            raise DatasetError(
                f"{self.root}: expected ({count},) segment labels, found {self.segments.shape}"
            )
        if self.num_segments < 0:
            raise DatasetError(f"{self.root}: num_segments must be >= 0, got {self.num_segments}")
        if self.format not in SEQUENCE_FORMATS:
            raise DatasetError(
                f"{self.root}: unknown format {self.format!r}; valid: {sorted(SEQUENCE_FORMATS)}"
            )
        for name, gt in (
            ("training tuples", self.training_tuples),
            ("eval", self.eval_ground_truth),
        ):
            if gt is not None and len(gt) and int(gt.anchors.max()) >= count:
                raise DatasetError(
                    f"{self.root}: {name} ground truth refers to scan {int(gt.anchors.max())} "
                    f"but the sequence has {count} scans"
                )

    def __len__(self) -> int:
        return len(self.scan_paths)


def _check_counts(root: Path, scans: int, counts: dict[str, int]) -> None:
    """Every per-scan file must have exactly one entry per scan (the index is the join key)."""
    for file_name, count in counts.items():
        if count != scans:
            raise DatasetError(
                f"{root}: {file_name} has {count} entries but there are {scans} scans; "
                "one entry per scan is required"
            )


def _num_segments(segments: npt.NDArray[np.int32]) -> int:
    return int(segments.max()) + 1 if segments.size and int(segments.max()) >= 0 else 0


def _optional_ground_truth(
    root: Path,
) -> tuple[TrainingTuples | None, EvalGroundTruth | None]:
    triplet, evaluation = root / TRIPLET_GT_FILE, root / EVAL_GT_FILE
    tuples = read_training_tuples(triplet) if triplet.is_file() else None
    queries = read_eval_ground_truth(evaluation) if evaluation.is_file() else None
    return tuples, queries


def _eval_window(root: Path) -> int | None:
    info_path = root / SYNTH_INFO_FILE
    if not info_path.is_file():
        return None
    try:
        info = json.loads(info_path.read_text(encoding="utf-8"))
        window = info["eval_window_frames"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise DatasetError(
            f"{info_path}: expected JSON with an integer 'eval_window_frames': {err}"
        ) from err
    if not isinstance(window, int) or window < 0:
        raise DatasetError(f"{info_path}: 'eval_window_frames' must be an int >= 0, got {window!r}")
    return window


def _horto_root(path: Path) -> Path:
    if path.name == EXTRACTED_DIR and (path / POINT_CLOUD_DIR).is_dir():
        return path
    if (path / EXTRACTED_DIR / POINT_CLOUD_DIR).is_dir():
        return path / EXTRACTED_DIR
    raise DatasetError(
        f"{path}: not a HORTO-3DLM sequence; expected {EXTRACTED_DIR}/{POINT_CLOUD_DIR}/ "
        f"(or {POINT_CLOUD_DIR}/ when given the {EXTRACTED_DIR} folder)"
    )


def _load_horto(path: Path) -> SequenceData:
    root = _horto_root(path)
    scans = list_scan_files(root / POINT_CLOUD_DIR)
    positions_path = root / POSITIONS_FILE
    if not positions_path.is_file():
        raise DatasetError(f"{root}: no {POSITIONS_FILE} (one 'x y z' line per scan expected)")
    positions = read_positions(positions_path)
    labels_path = root / SEGMENT_LABELS_FILE
    if labels_path.is_file():
        segments = read_segment_labels(labels_path)
    else:
        logger.warning("%s: no %s; every scan gets segment 0", root, SEGMENT_LABELS_FILE)
        segments = np.zeros(len(scans), dtype=np.int32)
    _check_counts(
        root, len(scans), {POSITIONS_FILE: len(positions), SEGMENT_LABELS_FILE: len(segments)}
    )
    tuples, queries = _optional_ground_truth(root)
    return SequenceData(
        name=root.parent.name,
        root=root,
        scan_paths=tuple(scans),
        positions=positions,
        segments=segments,
        num_segments=_num_segments(segments),
        training_tuples=tuples,
        eval_ground_truth=queries,
        format="horto",
        eval_window_frames=_eval_window(root),
    )


def _kitti_poses_path(path: Path) -> Path:
    candidates = [path / KITTI_POSES_FILE, path.parent.parent / "poses" / f"{path.name}.txt"]
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    raise DatasetError(
        f"{path}: no poses found; expected one of {[str(c) for c in candidates]} "
        "(KITTI odometry: 12 floats per line)"
    )


def _load_kitti(path: Path) -> SequenceData:
    velodyne = path / "velodyne"
    if not velodyne.is_dir():
        raise DatasetError(f"{path}: not a KITTI odometry sequence; expected a velodyne/ folder")
    scans = list_scan_files(velodyne)
    poses_path = _kitti_poses_path(path)
    positions = read_kitti_poses(poses_path)
    _check_counts(path, len(scans), {poses_path.name: len(positions)})
    tuples, queries = _optional_ground_truth(path)
    return SequenceData(
        name=path.name,
        root=path,
        scan_paths=tuple(scans),
        positions=positions,
        segments=np.zeros(len(scans), dtype=np.int32),
        num_segments=1,
        training_tuples=tuples,
        eval_ground_truth=queries,
        format="kitti",
    )


def _read_segments_txt(path: Path) -> npt.NDArray[np.int32]:
    values: list[int] = []
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise DatasetError(f"{path}: cannot read segment labels: {err}") from err
    for number, line in enumerate(lines, start=1):
        text = line.strip()
        if not text:
            continue
        try:
            values.append(int(text))
        except ValueError as err:
            raise DatasetError(
                f"{path}, line {number}: expected one integer segment label, found {text[:40]!r}"
            ) from err
    return np.asarray(values, dtype=np.int32)


def _folder_scans(path: Path) -> tuple[Path, list[Path]]:
    scan_dir = path / "scans" if (path / "scans").is_dir() else path
    scans = sorted(p for p in scan_dir.iterdir() if p.is_file() and p.suffix in SCAN_SUFFIXES)
    if not scans:
        raise DatasetError(
            f"{scan_dir}: no scan files found; expected files ending in {list(SCAN_SUFFIXES)}"
        )
    suffixes = sorted({p.suffix for p in scans})
    if len(suffixes) > 1:
        raise DatasetError(f"{scan_dir}: mixed scan formats {suffixes}; keep one kind per folder")
    return scan_dir, scans


def _load_folder(path: Path) -> SequenceData:
    if not path.is_dir():
        raise DatasetError(f"{path}: expected a folder of scans, found no such folder")
    _, scans = _folder_scans(path)
    positions_txt, poses_txt = path / POSITIONS_FILE, path / KITTI_POSES_FILE
    if positions_txt.is_file():
        positions, positions_name = read_positions(positions_txt), POSITIONS_FILE
    elif poses_txt.is_file():
        positions, positions_name = read_kitti_poses(poses_txt), KITTI_POSES_FILE
    else:
        raise DatasetError(
            f"{path}: no positions; expected {POSITIONS_FILE} (x y z per line) or "
            f"{KITTI_POSES_FILE} (KITTI, 12 floats per line)"
        )
    counts = {positions_name: len(positions)}
    segments_path = path / SEGMENTS_TXT_FILE
    if segments_path.is_file():
        segments = _read_segments_txt(segments_path)
        counts[SEGMENTS_TXT_FILE] = len(segments)
    else:
        segments = np.zeros(len(scans), dtype=np.int32)
    _check_counts(path, len(scans), counts)
    tuples, queries = _optional_ground_truth(path)
    return SequenceData(
        name=path.name,
        root=path,
        scan_paths=tuple(scans),
        positions=positions,
        segments=segments,
        num_segments=_num_segments(segments),
        training_tuples=tuples,
        eval_ground_truth=queries,
        format="folder",
        eval_window_frames=_eval_window(path),
    )


SEQUENCE_FORMATS: dict[str, Callable[[Path], SequenceData]] = {
    "horto": _load_horto,
    "kitti": _load_kitti,
    "folder": _load_folder,
}


def detect_format(path: str | Path) -> str:
    """Name the :data:`SEQUENCE_FORMATS` entry that fits ``path`` (HORTO, then KITTI, then folder).

    Raises:
        DatasetError: ``path`` is not a folder.
    """
    path = Path(path)
    if not path.is_dir():
        raise DatasetError(f"{path}: expected a sequence folder, found no such folder")
    if (path / EXTRACTED_DIR / POINT_CLOUD_DIR).is_dir() or (
        path.name == EXTRACTED_DIR and (path / POINT_CLOUD_DIR).is_dir()
    ):
        return "horto"
    if (path / "velodyne").is_dir():
        return "kitti"
    return "folder"


def load_sequence(path: str | Path, format: str = "auto") -> SequenceData:
    """Load one sequence's scan list, positions, segment labels and any shipped ground truth.

    Args:
        path: the sequence folder (for HORTO-3DLM ``<seq>`` or ``<seq>/extracted``).
        format: ``"auto"`` or one of :data:`SEQUENCE_FORMATS`.

    Returns:
        The sequence; scans are listed, not read.

    Raises:
        DatasetError: unknown format, missing poses, or files whose counts disagree.
    """
    path = Path(path)
    if format == "auto":
        format = detect_format(path)
    loader = SEQUENCE_FORMATS.get(format)
    if loader is None:
        raise DatasetError(
            f"{path}: unknown sequence format {format!r}; "
            f"valid: auto, {', '.join(SEQUENCE_FORMATS)}"
        )
    sequence = loader(path)
    logger.debug("loaded %s (%s): %d scans", sequence.name, format, len(sequence))
    return sequence


def _looks_like_sequence(path: Path) -> bool:
    if detect_format(path) != "folder":
        return True
    return (path / POSITIONS_FILE).is_file() or (path / KITTI_POSES_FILE).is_file()


def list_sequences(root: str | Path) -> list[Path]:
    """The sequence folders directly under a dataset root, sorted by name.

    A subfolder counts when it is a HORTO-3DLM or KITTI sequence, or a scan folder with positions.
    A root that is itself a sequence is returned alone.

    Raises:
        DatasetError: ``root`` is missing or holds no sequence.
    """
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: expected a dataset folder, found no such folder")
    if detect_format(root) != "folder":
        return [root]
    found = sorted(p for p in root.iterdir() if p.is_dir() and _looks_like_sequence(p))
    if not found and _looks_like_sequence(root):
        return [root]
    if not found:
        raise DatasetError(
            f"{root}: no sequences found; expected subfolders with {EXTRACTED_DIR}/"
            f"{POINT_CLOUD_DIR}/ (HORTO-3DLM), velodyne/ (KITTI) or scans plus {POSITIONS_FILE}"
        )
    return found
