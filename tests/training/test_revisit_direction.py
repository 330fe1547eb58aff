"""R@1 split by revisit direction: hand-made groups, and headings re-planned from synth_info."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from benchmarks.revisit_direction import direction_split, sequence_headings


def test_queries_split_into_same_direction_and_opposite_only() -> None:
    # Scans 0-3 drive east along y=0; 4-5 come back west over the same spot; 6 drives east
    # again; 7 sits 50 m away (no revisit at all).
    positions = np.array(
        [[0, 0], [20, 0], [40, 0], [60, 0], [0, 1], [20, 1], [0, 2], [500, 0]], dtype=float
    )
    headings = np.array([0, 0, 0, 0, np.pi, np.pi, 0.2, 0])
    queries = np.array([4, 5, 6, 7])
    hits = np.array([False, True, True, False])
    split = direction_split(
        queries, hits, positions, None, headings, window_frames=1, radius_m=10.0
    )
    # 4 and 5 only have east-bound revisits (opposite); 6 has scan 0 (same); 7 has none.
    assert split == {
        "recall_at_1_same": 1.0,
        "num_same": 1,
        "recall_at_1_opposite": 0.5,
        "num_opposite": 2,
    }
    # The segment rule removes revisits in another segment: 4 and 5 have none left, and 6
    # keeps only the west-bound scan 4.
    segments = np.array([0, 0, 0, 0, 1, 1, 1, 0])
    split = direction_split(
        queries, hits, positions, segments, headings, window_frames=1, radius_m=10.0
    )
    assert split["num_same"] == 0 and np.isnan(split["recall_at_1_same"])
    assert split["num_opposite"] == 1 and split["recall_at_1_opposite"] == 1.0


def test_mismatched_inputs_are_one_clear_error() -> None:
    with pytest.raises(ValueError, match="must agree"):
        direction_split([1], [True, False], np.zeros((3, 2)), None, np.zeros(3), window_frames=0)


def test_headings_of_a_generated_field_follow_its_passes(tmp_path: Path) -> None:
    from pnpgap.training.sequences import load_sequence
    from pnpgap.training.synth import SynthConfig, generate_sequence

    generate_sequence(tmp_path / "seq", SynthConfig(rows=1, revisits=2, azimuth_steps=90))
    sequence = load_sequence(tmp_path / "seq")
    headings = sequence_headings(sequence)
    assert headings is not None and headings.shape == (len(sequence),)
    # The two passes drive the one corridor in opposite directions.
    east = np.cos(headings) > 0.9
    west = np.cos(headings) < -0.9
    assert east.sum() > 5 and west.sum() > 5
    (sequence.root / "synth_info.json").unlink()
    assert sequence_headings(sequence) is None
