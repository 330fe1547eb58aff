"""The fast float32 path of preprocess_scan gives the general path's output bit for bit."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest

from pnpgap_infer.contract import PreprocessConfig
from pnpgap_infer.errors import EmptyScanError
from pnpgap_infer.preprocess import clean_points, preprocess_scan, resample_indices

CONFIGS = (
    PreprocessConfig(num_points=2048),
    PreprocessConfig(num_points=500, min_range_m=3.0, max_range_m=20.0, center=True, seed=5),
    PreprocessConfig(num_points=4096, max_range_m=8.0),
    PreprocessConfig(num_points=64, min_range_m=1.0, seed=3),
)


def _reference(points: npt.ArrayLike, config: PreprocessConfig) -> npt.NDArray[np.float32]:
    """preprocess_scan as written before the fast path: clean, crop by norm, pick, centre."""
    xyz = clean_points(points)
    if config.min_range_m > 0 or config.max_range_m is not None:
        range_m = np.linalg.norm(xyz, axis=1)
        keep = range_m >= config.min_range_m
        if config.max_range_m is not None:
            keep &= range_m <= config.max_range_m
        xyz = np.ascontiguousarray(xyz[keep])
    if xyz.shape[0] < config.min_points:
        raise EmptyScanError("too few")
    chosen = xyz[resample_indices(xyz.shape[0], config.num_points, config.seed)]
    if config.center:
        chosen = chosen - chosen.mean(axis=0, dtype=np.float64).astype(np.float32)
    return np.ascontiguousarray(chosen, dtype=np.float32)


def _scan(count: int, columns: int, seed: int) -> npt.NDArray[np.float32]:
    rng = np.random.default_rng(seed)
    scan = rng.standard_normal((count, columns)).astype(np.float32) * 12.0
    # Points at exactly the crop radii, where a differently rounded norm would flip the mask.
    scan[:4, :3] = [[3.0, 0.0, 0.0], [0.0, 20.0, 0.0], [0.0, 0.0, 8.0], [1.0, 0.0, 0.0]]
    scan[4:8, :3] = np.float32(1 / np.sqrt(3)) * np.array([3.0, 20.0, 8.0, 1.0])[:, None]
    return scan


@pytest.mark.parametrize("config", CONFIGS)
@pytest.mark.parametrize(("count", "columns"), [(120_000, 4), (3000, 3), (100, 5)])
def test_fast_path_equals_reference_bit_for_bit(
    config: PreprocessConfig, count: int, columns: int
) -> None:
    scan = _scan(count, columns, seed=count + columns)
    try:
        expected = _reference(scan, config)
    except EmptyScanError:
        with pytest.raises(EmptyScanError):
            preprocess_scan(scan, config)
        return
    np.testing.assert_array_equal(preprocess_scan(scan, config), expected)


@pytest.mark.parametrize("config", CONFIGS)
def test_general_path_inputs_equal_reference(config: PreprocessConfig) -> None:
    scan = _scan(20_000, 4, seed=1)
    with_nan = scan.copy()
    with_nan[10, 1] = np.nan
    with_nan[11, 0] = np.inf
    nan_in_intensity = scan.copy()
    nan_in_intensity[12, 3] = np.nan
    for variant in (
        with_nan,
        nan_in_intensity,
        scan.astype(np.float64),
        np.asfortranarray(scan),
        scan[::2],
    ):
        np.testing.assert_array_equal(preprocess_scan(variant, config), _reference(variant, config))


def test_overflowing_sum_of_finite_values_still_preprocessed() -> None:
    scan = np.full((1000, 3), 3e38, dtype=np.float32)
    config = PreprocessConfig(num_points=100)
    np.testing.assert_array_equal(preprocess_scan(scan, config), _reference(scan, config))


def test_fast_path_too_few_points_names_the_source() -> None:
    scan = _scan(1000, 4, seed=2)
    config = PreprocessConfig(num_points=100, min_points=900, max_range_m=5.0)
    with pytest.raises(EmptyScanError, match=r"lidar/0001\.bin: \d+ valid points"):
        preprocess_scan(scan, config, source="lidar/0001.bin")
