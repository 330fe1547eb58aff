"""How a batch is cut into runs of points, and how the partials become descriptors (no torch)."""

from __future__ import annotations

import numpy as np
import pytest

from pnpgap_infer.point_sums import finish_partials, plan_runs


@pytest.mark.parametrize(
    ("scans", "points", "chunk"), [(20, 10_000, 4096), (3, 2048, 4096), (7, 100, 250), (1, 5, 1)]
)
def test_runs_cover_every_point_once_within_the_chunk(scans: int, points: int, chunk: int) -> None:
    covered = np.zeros((scans, points), dtype=int)
    for b0, b1, p0, p1 in plan_runs(scans, points, chunk):
        assert (b1 - b0) * (p1 - p0) <= max(chunk, points)
        covered[b0:b1, p0:p1] += 1
    assert (covered == 1).all()


def test_large_scans_split_into_equal_runs() -> None:
    runs = plan_runs(2, 10_000, 4096)
    assert [p1 - p0 for _, _, p0, p1 in runs] == [3333, 3333, 3334] * 2


def test_finish_partials_divides_and_normalises() -> None:
    partials = np.zeros((2, 2, 3))
    partials[0, 0] = [4.0, 0.0, 0.0]
    partials[0, 1] = [0.0, 6.0, 0.0]
    partials[1] = 0.0
    out = finish_partials(partials, points=2, gram_divisor=3.0)
    np.testing.assert_allclose(out[0], np.array([2.0, 2.0, 0.0]) / np.sqrt(8.0), rtol=1e-6)
    np.testing.assert_array_equal(out[1], 0.0)  # the norm is clamped, as F.normalize does
    assert out.dtype == np.float32
