"""The synthetic sequence generator: layout, geometry, revisits, determinism, sensor physics."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from pnpgap.training.sequences import load_sequence
from pnpgap.training.synth import (
    PRESETS,
    LidarModel,
    SynthConfig,
    World,
    build_world,
    count_revisit_pairs,
    generate_sequence,
    simulate_scan,
)
from pnpgap.training.synth.world import FOLIAGE

from pnpgap_infer.errors import DatasetError

SMALL = SynthConfig(preset="orchard", rows=2, revisits=3, seed=3, azimuth_steps=120)


@pytest.fixture(scope="module")
def small_sequence(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("synth") / "orchard-s3"
    generate_sequence(path, SMALL)
    return path


def _info(path: Path) -> dict[str, object]:
    return json.loads((path / "extracted" / "synth_info.json").read_text())


def test_loads_as_horto_with_ground_truth(small_sequence: Path) -> None:
    seq = load_sequence(small_sequence)
    assert seq.format == "horto" and seq.name == "orchard-s3"
    assert 200 < len(seq) < 500
    assert seq.num_segments == SMALL.rows + 2
    assert seq.eval_window_frames == SMALL.eval_window_frames == 30
    tuples, queries = seq.training_tuples, seq.eval_ground_truth
    assert tuples is not None and queries is not None
    assert len(tuples) > 50 and len(queries) > 50
    # Positives: same segment, within 2 m, outside the roi window (the paper's definition).
    a, p = tuples.anchors, tuples.positives[:, 0]
    assert (seq.segments[a] == seq.segments[p]).all()
    assert (np.linalg.norm(seq.positions[a] - seq.positions[p], axis=1) <= 2.0).all()
    assert (p < a - SMALL.train_roi_frames).all()
    assert tuples.negatives.shape[1] == SMALL.num_negatives
    scan = np.fromfile(seq.scan_paths[0], dtype="<f4").reshape(-1, 4)
    assert len(scan) > 1000 and np.isfinite(scan).all()
    assert scan[:, 3].min() >= 0 and scan[:, 3].max() <= 1


def test_labels_match_geometry(small_sequence: Path) -> None:
    seq = load_sequence(small_sequence)
    info = _info(small_sequence)
    length = float(info["row_length_m"])  # type: ignore[arg-type]
    corridors = np.asarray(info["corridor_y"])
    x, y = seq.positions[:, 0], seq.positions[:, 1]
    in_rows = (x >= 0) & (x < length)
    nearest = np.abs(y[:, None] - corridors[None, :]).argmin(axis=1)
    np.testing.assert_array_equal(seq.segments[in_rows], nearest[in_rows])
    rows = len(corridors)
    assert (seq.segments[x < 0] == rows).all()
    assert (seq.segments[x >= length] == rows + 1).all()
    assert set(np.unique(seq.segments)) == set(range(rows + 2))


def test_each_row_is_driven_in_both_directions(small_sequence: Path) -> None:
    seq = load_sequence(small_sequence)
    heading_x = np.gradient(seq.positions[:, 0])
    for row in range(SMALL.rows):
        in_row = seq.segments == row
        assert (heading_x[in_row] > 0.3).sum() > 20, f"row {row} never driven east"
        assert (heading_x[in_row] < -0.3).sum() > 20, f"row {row} never driven west"
    assert count_revisit_pairs(seq.positions, 2.0, SMALL.eval_window_frames) > 100


def test_count_revisit_pairs_by_hand() -> None:
    positions = np.array([[0.0, 0, 0], [1.0, 0, 0], [0.5, 0, 0], [0.0, 3.0, 0]])
    assert count_revisit_pairs(positions, 1.0, 0) == 3  # (0,1), (0,2), (1,2)
    assert count_revisit_pairs(positions, 1.0, 1) == 1  # only (0,2) is > 1 frame apart
    assert count_revisit_pairs(positions, 0.4, 0) == 0


def test_same_seed_gives_byte_identical_files(tmp_path: Path) -> None:
    config = SynthConfig(preset="strawberry-tunnel", rows=1, revisits=2, seed=11, azimuth_steps=64)
    first, second = tmp_path / "a" / "seq", tmp_path / "b" / "seq"
    generate_sequence(first, config)
    generate_sequence(second, config)
    files_a = sorted(p.relative_to(first) for p in first.rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(second) for p in second.rglob("*") if p.is_file())
    assert files_a == files_b and len(files_a) > 50
    for rel in files_a:
        assert (first / rel).read_bytes() == (second / rel).read_bytes(), rel
    # A rerun into the same folder leaves no stale scans and the same files.
    generate_sequence(first, config)
    assert sorted(p.relative_to(first) for p in first.rglob("*") if p.is_file()) == files_a


def test_different_seed_gives_a_different_field() -> None:
    preset = PRESETS["orchard"]
    worlds = [build_world(preset, 3, np.random.default_rng([seed, 1])) for seed in (0, 1)]
    assert worlds[0].row_length_m != worlds[1].row_length_m
    assert not np.allclose(worlds[0].corridor_edges, worlds[1].corridor_edges)
    assert len(worlds[0].ellipsoids) != len(worlds[1].ellipsoids) or not np.allclose(
        worlds[0].ellipsoids, worlds[1].ellipsoids
    )


def test_rows_alike_but_not_identical() -> None:
    world = build_world(PRESETS["orchard"], 3, np.random.default_rng(5))
    trees = world.ellipsoids[world.ellipsoid_material == FOLIAGE]
    in_field = (trees[:, 0] > 0) & (trees[:, 0] < world.row_length_m)
    per_line = [
        trees[in_field & (np.abs(trees[:, 1] - edge) < 0.5)] for edge in world.corridor_edges
    ]
    counts = [len(line) for line in per_line]
    assert min(counts) > 15 and len(set(counts)) > 1  # similar tree counts, gaps differ
    spacing = [np.median(np.diff(np.sort(line[:, 0]))) for line in per_line]
    assert max(spacing) / min(spacing) < 1.3


def _one_sphere_world(extinction: float) -> World:
    preset = PRESETS["orchard"]
    empty = np.zeros((0, 6))
    return World(
        preset=preset,
        row_length_m=10.0,
        headland_m=5.0,
        corridor_y=np.array([0.0]),
        corridor_edges=np.array([-2.0, 2.0]),
        cylinders=np.zeros((0, 5)),
        cylinder_material=np.zeros(0, dtype=np.int64),
        ellipsoids=np.array([[5.0, 0.0, 0.7, 1.0, 1.0, 1.0]]),
        ellipsoid_extinction=np.array([extinction]),
        ellipsoid_material=np.array([FOLIAGE]),
        boxes=empty,
        box_material=np.zeros(0, dtype=np.int64),
        shells=empty,
        shell_hit_probability=np.zeros(0),
        ground_waves=np.zeros((0, 4)),
    )


def test_foliage_stops_beams_beer_lambert() -> None:
    # A horizontal beam through the centre of a unit sphere travels 2 m inside it.
    model = LidarModel(elevations_deg=(0.0,), azimuth_steps=36000, range_noise_m=0.0, dropout=0.0)
    for extinction in (0.3, 1.0):
        world = _one_sphere_world(extinction)
        central = 0
        hits = 0
        for seed in range(20):
            points = simulate_scan(world, 0.0, 0.0, 0.0, model, np.random.default_rng(seed))
            azimuth = np.degrees(np.arctan2(points[:, 1], points[:, 0]))
            hits += int((np.abs(azimuth) < 0.5).sum())
            central += 100  # rays with |azimuth| < 0.5 deg at 0.01 deg steps
            assert (np.linalg.norm(points[:, :3], axis=1) >= 4.0 - 1e-3).all()
        expected = 1 - np.exp(-extinction * 2.0)
        assert abs(hits / central - expected) < 0.06, (extinction, hits / central, expected)


def test_beams_reach_several_rows() -> None:
    world = build_world(PRESETS["orchard"], 3, np.random.default_rng(2))
    y = float(world.corridor_y[1])
    points = simulate_scan(world, 20.0, y, 0.0, LidarModel(), np.random.default_rng(0))
    above_ground = points[points[:, 2] > 0.0]  # canopy and trunk returns (sensor at 0.7 m)
    spacing = float(np.mean(np.diff(world.corridor_edges)))
    lateral = np.abs(above_ground[:, 1]) / spacing
    assert (lateral > 1.0).sum() > 500  # beyond the own corridor's plant lines
    assert (lateral > 2.0).sum() > 100  # into the rows after
    assert 30_000 < len(points) < 70_000  # a VLP-32 in an orchard


def test_full_resolution_scan_is_fast() -> None:
    world = build_world(PRESETS["orchard"], 4, np.random.default_rng(0))
    model = LidarModel()
    simulate_scan(world, 10.0, float(world.corridor_y[0]), 0.0, model, np.random.default_rng(0))
    started = time.perf_counter()
    simulate_scan(world, 11.0, float(world.corridor_y[0]), 0.0, model, np.random.default_rng(1))
    assert time.perf_counter() - started < 1.0  # typically ~0.05 s; loose for busy CI cores


def test_bad_config_is_rejected() -> None:
    with pytest.raises(ValueError, match=r"rows"):
        SynthConfig(rows=0)
    with pytest.raises(ValueError, match=r"unknown preset 'banana'.*orchard"):
        SynthConfig(preset="banana")
    with pytest.raises(ValueError, match=r"scans_per_meter"):
        SynthConfig(scans_per_meter=0)


def test_damaged_sequence_gives_dataset_error_with_path(tmp_path: Path) -> None:
    path = tmp_path / "seq"
    generate_sequence(path, SynthConfig(rows=1, revisits=1, azimuth_steps=32))
    positions = path / "extracted" / "positions.txt"
    positions.write_text("".join(positions.read_text().splitlines(keepends=True)[:-1]))
    with pytest.raises(DatasetError) as info:
        load_sequence(path)
    assert str(path / "extracted") in str(info.value) and "positions.txt" in str(info.value)
