"""Scan cache, tuple batches with a shared negative pool, multi-sequence labels, augmentation."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from pnpgap.training.datasets import (  # noqa: E402
    ScanDataset,
    TupleDataset,
    build_scan_cache,
    segment_classes,
)
from pnpgap.training.datasets.augment import augment_points, random_z_rotation  # noqa: E402
from pnpgap.training.mining import is_negative_matrix  # noqa: E402
from pnpgap.training.sequences import load_sequence  # noqa: E402

from pnpgap_infer.contract import PreprocessConfig  # noqa: E402
from pnpgap_infer.io import read_scan  # noqa: E402
from pnpgap_infer.preprocess import preprocess_scan  # noqa: E402

PRE = PreprocessConfig(num_points=64)


def test_cache_matches_contract_and_is_reused(
    tiny_sequences: dict[str, Path], tmp_path: Path
) -> None:
    seq = load_sequence(tiny_sequences["val"])
    calls = []

    def reader(path: Path) -> np.ndarray:
        calls.append(path)
        return read_scan(path)

    cache = build_scan_cache(
        seq.scan_paths[:5], PRE, tmp_path, name=seq.name, resamplings=3, reader=reader
    )
    assert cache.points.shape == (5, 3, 64, 3) and len(calls) == 5
    raw = read_scan(seq.scan_paths[2])
    np.testing.assert_array_equal(cache.take([2])[0], preprocess_scan(raw, PRE))  # r=0 = runtime
    np.testing.assert_array_equal(
        cache.take([2], 1)[0], preprocess_scan(raw, PRE, seed=PRE.seed + 1)
    )
    again = build_scan_cache(
        seq.scan_paths[:5], PRE, tmp_path, name=seq.name, resamplings=3, reader=reader
    )
    assert len(calls) == 5 and again.path == cache.path  # reused, not rebuilt
    other = build_scan_cache(
        seq.scan_paths[:5], PreprocessConfig(num_points=32), tmp_path, name=seq.name, reader=reader
    )
    assert other.path != cache.path and len(calls) == 10  # another setting, another file
    assert not [p for p in tmp_path.iterdir() if p.suffix == ".tmp"]
    dataset = ScanDataset(
        load_sequence(tiny_sequences["val"]),
        build_scan_cache(seq.scan_paths, PRE, tmp_path, name="v"),
    )
    assert len(dataset) == len(seq) and dataset[0].shape == (64, 3)
    assert np.concatenate(dataset.batches(100)).tolist() == list(range(len(seq)))


def test_tuple_batch_pool_and_masks(tiny_sequences: dict[str, Path], tmp_path: Path) -> None:
    seqs = [load_sequence(tiny_sequences["train"]), load_sequence(tiny_sequences["val"])]
    caches = [
        build_scan_cache(s.scan_paths, PRE, tmp_path, name=s.name, resamplings=2) for s in seqs
    ]
    data = TupleDataset(seqs, caches, num_negatives=6, pool_negatives=2, roi_frames=5, seed=3)
    assert len(data) > 0 and data.num_classes == 4  # 2 segments per sequence, offset labelling
    # Indices of the second sequence are offset by the first one's length.
    assert data.offsets.tolist() == [0, len(seqs[0]), len(seqs[0]) + len(seqs[1])]
    second = np.flatnonzero(data.anchors >= len(seqs[0]))
    assert len(second) > 0
    rng = np.random.default_rng(0)
    picks = [0, 1, 2, int(second[0]), int(second[1])]
    batch = data.make_batch(picks, rng)
    pool = batch.scan_ids
    assert len(np.unique(pool)) == len(pool) == batch.points.shape[0]
    assert (pool[batch.anchors] == data.anchors[picks]).all()
    assert (pool[batch.positives] == data.positives[picks]).all()
    assert batch.labels.tolist() == data.labels[pool].tolist()
    for t, tuple_index in enumerate(picks):
        anchor = data.anchors[tuple_index]
        k = int(data.sequence_of[anchor])
        local_anchor = anchor - data.offsets[k]
        assert not batch.negative_mask[t, batch.anchors[t]]
        assert not batch.negative_mask[t, batch.positives[t]]
        assert batch.negative_mask[t].sum() >= 2  # at least its own sampled negatives
        for p in np.flatnonzero(batch.negative_mask[t]):
            scan = pool[p]
            assert data.sequence_of[scan] == k  # no cross-sequence negatives by default
            ok = is_negative_matrix(
                seqs[k].positions, seqs[k].segments, [local_anchor], [scan - data.offsets[k]]
            )
            own = scan in data.negatives[tuple_index]
            assert ok[0, 0] or own
    # The points are the cached resamplings of the pool scans.
    k = int(data.sequence_of[pool[0]])
    local = pool[0] - data.offsets[k]
    assert any(np.array_equal(batch.points[0], caches[k].take([local], r)[0]) for r in range(2))


def test_shared_segment_labelling(tiny_sequences: dict[str, Path]) -> None:
    seqs = [load_sequence(tiny_sequences["train"]), load_sequence(tiny_sequences["val"])]
    labels, count = segment_classes(seqs, "offset")
    assert count == 4 and set(labels[1].tolist()) == {2, 3}
    labels, count = segment_classes(seqs, "shared")
    assert count == 2 and set(labels[1].tolist()) == {0, 1}


def test_rotation_and_shuffle() -> None:
    generator = torch.Generator().manual_seed(0)
    points = torch.randn(6, 50, 3)
    for mode in ("continuous", "authors"):
        rotated = random_z_rotation(points, mode, generator)
        torch.testing.assert_close(rotated[..., 2], points[..., 2])  # z untouched
        torch.testing.assert_close(rotated[..., :2].norm(dim=-1), points[..., :2].norm(dim=-1))
    # Authors' angles are multiples of 90 degrees: x' is one of +-x, +-y.
    rotated = random_z_rotation(points, "authors", generator)
    for b in range(6):
        options = [points[b, :, 0], -points[b, :, 0], points[b, :, 1], -points[b, :, 1]]
        assert any(torch.allclose(rotated[b, :, 0], o, atol=1e-5) for o in options)
    assert torch.equal(random_z_rotation(points, "none", generator), points)
    shuffled = augment_points(points, rotation="none", shuffle=True, generator=generator)
    assert not torch.equal(shuffled, points)
    torch.testing.assert_close(shuffled.sort(dim=1).values, points.sort(dim=1).values)
    # A 90 degree turn maps (1, 0) to (0, 1).
    angle_check = random_z_rotation(
        torch.tensor([[[1.0, 0.0, 0.0]]]).repeat(200, 1, 1), "authors", generator
    )
    assert {(round(float(x)), round(float(y))) for x, y in angle_check[:, 0, :2]} <= {
        (1, 0),
        (-1, 0),
        (0, 1),
        (0, -1),
    }
    assert math.isclose(float(angle_check[:, 0, 0].eq(-1).float().mean()), 0.4, abs_tol=0.15)


def test_float16_cache_is_a_separate_smaller_file(
    tiny_sequences: dict[str, Path], tmp_path: Path
) -> None:
    seq = load_sequence(tiny_sequences["val"])
    full = build_scan_cache(seq.scan_paths[:6], PRE, tmp_path, name=seq.name, resamplings=2)
    half = build_scan_cache(
        seq.scan_paths[:6], PRE, tmp_path, name=seq.name, resamplings=2, dtype="float16"
    )
    assert half.path != full.path and half.points.dtype == np.float16
    assert half.path.stat().st_size < 0.6 * full.path.stat().st_size
    taken = half.take([1, 4], [0, 1])
    assert taken.dtype == np.float32 and taken.flags.c_contiguous
    # float16 keeps 11 significant bits: within 2**-10 of each coordinate (and 1 mm near 0).
    reference = full.take([1, 4], [0, 1])
    np.testing.assert_allclose(taken, reference, rtol=2**-10, atol=1e-3)
    again = build_scan_cache(
        seq.scan_paths[:6], PRE, tmp_path, name=seq.name, resamplings=2, dtype="float16"
    )
    assert again.path == half.path
    with pytest.raises(ValueError, match="float32, float16"):
        build_scan_cache(seq.scan_paths[:6], PRE, tmp_path, name=seq.name, dtype="int8")


def test_in_batch_negatives_only(tiny_sequences: dict[str, Path], tmp_path: Path) -> None:
    seq = load_sequence(tiny_sequences["train"])
    cache = build_scan_cache(seq.scan_paths, PRE, tmp_path, name=seq.name)
    data = TupleDataset([seq], [cache], num_negatives=6, pool_negatives=0, roi_frames=5, seed=3)
    picks = list(range(0, min(len(data), 40), 4))
    batch = data.make_batch(picks, np.random.default_rng(0))
    # The pool is the anchors and positives only; every other pool scan the mining rule allows
    # is a negative of each anchor.
    expected = np.unique(np.concatenate([data.anchors[picks], data.positives[picks]]))
    assert batch.scan_ids.tolist() == expected.tolist()
    rule = is_negative_matrix(seq.positions, seq.segments, data.anchors[picks], batch.scan_ids)
    rule[np.arange(len(picks)), batch.positives] = False
    np.testing.assert_array_equal(batch.negative_mask, rule)
    assert batch.negative_mask.any(axis=1).mean() > 0.5
