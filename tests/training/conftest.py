"""Tiny synthetic sequences for the training tests, written in the HORTO-3DLM layout.

A flat field with random pillars and two row corridors (segments 0 and 1); the robot drives
each corridor several times, so every place is revisited from another pass. Scans are the
pillars and ground within 20 m in the sensor frame; every row is driven both ways, so half the
revisits are seen rotated by 180 degrees (as in an orchard) and an untrained network misses them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest
from pnpgap.training.layout import (
    EXTRACTED_DIR,
    POINT_CLOUD_DIR,
    POSITIONS_FILE,
    SEGMENT_LABELS_FILE,
    scan_file_name,
    write_positions,
    write_scan_bin,
    write_segment_labels,
)

FIELD_SEED = 11


def _pillars() -> npt.NDArray[np.float64]:
    rng = np.random.default_rng(FIELD_SEED)
    xy = np.column_stack([rng.uniform(-15, 65, 90), rng.uniform(-12, 18, 90)])
    height = rng.uniform(0.5, 4.0, 90)
    return np.column_stack([xy, height])


def _trajectory(
    passes: int, shift_m: float
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.int32]]:
    """Rows A, B, A, B...; each row is driven both ways (A forward, B back, A back, B forward)."""
    xs = np.arange(0.0, 50.0 + 1e-9, 1.0) + shift_m
    rows, headings, labels = [], [], []
    for p in range(passes):
        row = p % 2
        forward = (p // 2 + row) % 2 == 0
        x = xs if forward else xs[::-1]
        rows.append(np.column_stack([x, np.full_like(x, 6.0 * row), np.zeros_like(x)]))
        headings.append(np.full(len(x), 0.0 if forward else np.pi))
        labels.append(np.full(len(x), row, dtype=np.int32))
    return np.concatenate(rows), np.concatenate(headings), np.concatenate(labels)


def _scan(
    pose: npt.NDArray[np.float64],
    heading: float,
    pillars: npt.NDArray[np.float64],
    rng: np.random.Generator,
) -> npt.NDArray[np.float32]:
    cos, sin = np.cos(heading), np.sin(heading)
    world = pillars[:, :2] - pose[:2]
    rel = np.column_stack(
        [cos * world[:, 0] + sin * world[:, 1], -sin * world[:, 0] + cos * world[:, 1]]
    )
    near = np.linalg.norm(rel, axis=1) < 20.0
    parts = []
    for (dx, dy), h in zip(rel[near], pillars[near, 2], strict=True):
        k = 12
        z = rng.uniform(0.0, h, k)
        angle = rng.uniform(0, 2 * np.pi, k)
        parts.append(np.column_stack([dx + 0.2 * np.cos(angle), dy + 0.2 * np.sin(angle), z]))
    ground_r = rng.uniform(1.0, 20.0, 150)
    ground_a = rng.uniform(0, 2 * np.pi, 150)
    parts.append(
        np.column_stack([ground_r * np.cos(ground_a), ground_r * np.sin(ground_a), np.zeros(150)])
    )
    xyz = np.concatenate(parts) + rng.normal(0, 0.03, (sum(len(p) for p in parts), 3))
    xyz[:, 2] -= 0.7  # sensor mounted 0.7 m above the ground
    intensity = rng.uniform(0, 1, (len(xyz), 1))
    return np.hstack([xyz, intensity]).astype(np.float32)


def write_tiny_sequence(folder: Path, *, passes: int, shift_m: float, seed: int) -> Path:
    """Write one sequence (HORTO layout) and return its folder."""
    rng = np.random.default_rng(seed)
    positions, headings, labels = _trajectory(passes, shift_m)
    root = folder / EXTRACTED_DIR
    pillars = _pillars()
    for index, (pose, heading) in enumerate(zip(positions, headings, strict=True)):
        scan = _scan(pose, float(heading), pillars, rng)
        write_scan_bin(root / POINT_CLOUD_DIR / scan_file_name(index), scan)
    write_positions(root / POSITIONS_FILE, positions)
    write_segment_labels(root / SEGMENT_LABELS_FILE, labels)
    return folder


@pytest.fixture(scope="session")
def tiny_sequences(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """{"train": ..., "val": ...}: same field, different passes and sensor noise."""
    base = tmp_path_factory.mktemp("tiny_seqs")
    return {
        "train": write_tiny_sequence(base / "train_seq", passes=4, shift_m=0.0, seed=1),
        "val": write_tiny_sequence(base / "val_seq", passes=4, shift_m=0.4, seed=2),
    }
