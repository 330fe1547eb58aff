"""Batches drawn from few sequences, so shared in-batch negatives include same-field ones."""

from __future__ import annotations

import random

import numpy as np
import pytest
from pnpgap.training.config import ConfigError, load_config
from pnpgap.training.trainer import grouped_batches


def _shuffled(n: int, seed: int) -> list[int]:
    indices = list(range(n))
    random.Random(seed).shuffle(indices)
    return indices


@pytest.mark.parametrize(("batch", "groups"), [(8, 2), (16, 2), (6, 3), (5, 1)])
def test_every_tuple_once_and_few_sequences_per_batch(batch: int, groups: int) -> None:
    sequence = np.array([i % 7 for i in range(200)])
    batches = grouped_batches(_shuffled(200, 1), sequence, batch, groups)
    flat = [i for b in batches for i in b]
    assert sorted(flat) == list(range(200))
    assert all(len(b) <= batch for b in batches)
    full = [b for b in batches if len(b) == batch]
    assert len(full) >= len(batches) - 7  # only the tail runs short of tuples
    # While every sequence still has tuples, a full batch holds exactly `groups` sequences.
    assert all(len({int(sequence[i]) for i in b}) == groups for b in full[:10])


def test_order_follows_the_shuffle_and_is_deterministic() -> None:
    sequence = np.repeat(np.arange(4), 25)
    indices = _shuffled(100, 3)
    first = grouped_batches(indices, sequence, 8, 2)
    assert first == grouped_batches(list(indices), sequence, 8, 2)
    assert first[0][0] == indices[0]  # each batch starts at the first unused tuple
    within = [i for i in indices if sequence[i] == sequence[indices[0]]][:4]
    assert first[0][:4] == within


def test_batch_sequences_is_validated() -> None:
    assert load_config(overrides=["train.batch_sequences=2"]).train.batch_sequences == 2
    with pytest.raises(ConfigError, match="batch_sequences"):
        load_config(overrides=["train.batch_sequences=0"])
