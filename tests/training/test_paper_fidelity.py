"""The `paper` preset means the paper: own-negatives LazyTriplet, shared SLC classes, no
autocast, one tuple per step; validation/test/training splits compared by the folders loaded."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from pnpgap.training.config import ConfigError, load_config  # noqa: E402
from pnpgap.training.datasets import TupleDataset, build_scan_cache  # noqa: E402
from pnpgap.training.sequences import load_sequence  # noqa: E402
from pnpgap.training.trainer import _amp_dtype, _validation_sequences  # noqa: E402

from pnpgap_infer.contract import PreprocessConfig  # noqa: E402

PRE = PreprocessConfig(num_points=32)


def _dataset(
    tiny_sequences: dict[str, Path], tmp_path: Path, *, in_batch: bool, pool: int | None
) -> TupleDataset:
    seq = load_sequence(tiny_sequences["train"])
    cache = build_scan_cache(seq.scan_paths, PRE, tmp_path, name=seq.name, resamplings=1)
    return TupleDataset(
        [seq],
        [cache],
        num_negatives=6,
        pool_negatives=pool,
        roi_frames=5,
        in_batch_negatives=in_batch,
        seed=3,
    )


def test_without_in_batch_negatives_an_anchor_sees_only_its_own(
    tiny_sequences: dict[str, Path], tmp_path: Path
) -> None:
    picks = list(range(0, 40, 5))
    own_only = _dataset(tiny_sequences, tmp_path, in_batch=False, pool=None)
    batch = own_only.make_batch(picks, np.random.default_rng(0))
    for t, tuple_index in enumerate(picks):
        negatives = set(batch.scan_ids[batch.negative_mask[t]].tolist())
        assert negatives == set(own_only.negatives[tuple_index].tolist())
    # The default (in-batch) pool gives the same anchors many more negatives.
    shared = _dataset(tiny_sequences, tmp_path, in_batch=True, pool=None)
    wide = shared.make_batch(picks, np.random.default_rng(0))
    assert wide.negative_mask.sum(axis=1).mean() > batch.negative_mask.sum(axis=1).mean()
    # Same pool and same draws from the generator whatever the switch.
    assert np.array_equal(wide.scan_ids, batch.scan_ids)
    assert np.array_equal(wide.points, batch.points)


def test_own_negatives_need_a_pool(tiny_sequences: dict[str, Path], tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no negative"):
        _dataset(tiny_sequences, tmp_path, in_batch=False, pool=0)
    with pytest.raises(ConfigError, match=r"loss\.in_batch_negatives"):
        load_config(overrides=["loss.in_batch_negatives=false", "loss.pool_negatives=0"])


def test_paper_preset_is_the_paper() -> None:
    config = load_config(preset="paper")
    assert config.loss.in_batch_negatives is False
    assert config.loss.pool_negatives is None and config.loss.num_negatives == 20
    assert config.data.segment_labels == "shared"
    assert config.train.batch_tuples == 1
    assert config.train.amp is False
    assert _amp_dtype(config, torch.device("cuda")) is None  # fp32 even on a GPU
    assert (config.train.lr, config.train.weight_decay, config.train.epochs) == (1e-4, 5e-4, 200)
    assert (config.loss.margin, config.loss.alpha) == (0.5, 0.5)
    # The speed-ups live in their own preset.
    fast = load_config(preset="paper-fast")
    assert fast.loss.in_batch_negatives and fast.train.batch_tuples == 8 and fast.train.amp


def test_other_presets_keep_in_batch_negatives() -> None:
    for preset in ("cpu-small", "ci-tiny"):
        assert load_config(preset=preset).loss.in_batch_negatives is True
    assert load_config().loss.in_batch_negatives is True
    assert load_config(preset="cpu-small").data.segment_labels == "offset"


def _split_config(train: list[str], val: list[str], test: list[str], *extra: str) -> object:
    return load_config(
        overrides=[f"data.train={train}", f"data.val={val}", f"data.test={test}", *extra]
    )


def test_val_equal_to_test_is_caught_through_another_spelling(
    tiny_sequences: dict[str, Path],
) -> None:
    train, val = tiny_sequences["train"], tiny_sequences["val"]
    # "SEQ/extracted" and "SEQ" load the same folder.
    config = _split_config([str(train)], [str(val / "extracted")], [str(val)])
    with pytest.raises(ConfigError, match="also test sequences"):
        _validation_sequences(config)  # type: ignore[arg-type]


def test_val_overlapping_train_is_an_error_unless_allowed(
    tiny_sequences: dict[str, Path], caplog: pytest.LogCaptureFixture
) -> None:
    train = tiny_sequences["train"]
    config = _split_config([str(train)], [str(train / "extracted")], [])
    with pytest.raises(ConfigError, match=r"train\.allow_val_in_train"):
        _validation_sequences(config)  # type: ignore[arg-type]
    allowed = _split_config(
        [str(train)], [str(train / "extracted")], [], "train.allow_val_in_train=true"
    )
    with caplog.at_level(logging.WARNING):
        seqs = _validation_sequences(allowed)  # type: ignore[arg-type]
    assert len(seqs) == 1 and "optimistic" in caplog.text
    disjoint = _split_config([str(train)], [str(tiny_sequences["val"])], [])
    assert len(_validation_sequences(disjoint)) == 1  # type: ignore[arg-type]
