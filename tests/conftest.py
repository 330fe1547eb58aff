"""Shared fixtures. Runtime tests must not need torch; training/export tests import it lazily."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.fixture
def kitti_scan_path() -> Path:
    """The real HDL-64 scan in ../shared/data; skipped where the shared folder is absent."""
    path = SHARED_DATA / "kitti_000000.bin"
    if not path.is_file():
        pytest.skip(f"{path} not present (only in the developers' and CI checkouts)")
    return path


@pytest.fixture
def synthetic_points() -> npt.NDArray[np.float32]:
    """A small deterministic scan-like cloud: ground ring plus two walls, 4,000 points."""
    rng = np.random.default_rng(7)
    angles = rng.uniform(0, 2 * np.pi, 2000)
    radius = rng.uniform(2, 30, 2000)
    ground = np.stack(
        [radius * np.cos(angles), radius * np.sin(angles), -0.7 + 0.02 * rng.standard_normal(2000)],
        1,
    )
    wall_x = rng.uniform(-20, 20, 2000)
    walls = np.stack(
        [wall_x, np.where(rng.random(2000) < 0.5, -3.0, 3.0), rng.uniform(-0.7, 2.0, 2000)], 1
    )
    return np.concatenate([ground, walls]).astype(np.float32)
