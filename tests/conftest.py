"""Shared fixtures. Runtime tests must not need torch; training/export tests import it lazily."""

from __future__ import annotations

import json
from collections.abc import Callable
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


def write_corridor(
    root: Path,
    *,
    length: int = 20,
    seed: int = 0,
    window: int = 5,
    world_points: int = 5000,
    radius_m: float = 12.0,
) -> Path:
    """A generic-folder sequence: out and back along a corridor in a random 'orchard' of points.

    ``scans/*.npy`` + ``positions.txt`` + ``segments.txt`` (out = 0, back = 1) +
    ``synth_info.json`` with the evaluation window, so every revisit runs the other way.
    """
    rng = np.random.default_rng(seed)
    world = rng.uniform([-15, -10, 0], [length + 15, 10, 3], size=(world_points, 3))
    xs = np.concatenate([np.arange(length), np.arange(length)[::-1]]).astype(float)
    positions = np.stack([xs, np.zeros_like(xs), np.zeros_like(xs)], 1)
    (root / "scans").mkdir(parents=True)
    for index, position in enumerate(positions):
        near = world[np.linalg.norm(world[:, :2] - position[:2], axis=1) < radius_m] - position
        scan = near + 0.02 * rng.standard_normal(near.shape)
        np.save(root / "scans" / f"{index:06d}.npy", scan.astype(np.float32))
    np.savetxt(root / "positions.txt", positions, fmt="%.3f")
    np.savetxt(root / "segments.txt", (xs >= length / 2).astype(int), fmt="%d")
    (root / "synth_info.json").write_text(json.dumps({"eval_window_frames": window}))
    return root


@pytest.fixture
def make_corridor() -> Callable[..., Path]:
    """Factory fixture: ``make_corridor(root, length=..., seed=..., window=...) -> root``."""
    return write_corridor
