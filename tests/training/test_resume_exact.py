"""Exact resume: 2 epochs straight equal 1 epoch + ``--resume`` + 1 epoch, weights and optimiser."""

from __future__ import annotations

from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from pnpgap.training.checkpoint import load_checkpoint  # noqa: E402
from pnpgap.training.config import ExperimentConfig, load_config  # noqa: E402
from pnpgap.training.trainer import train  # noqa: E402


def _config(seqs: dict[str, Path], out: Path, epochs: int, *extra: str) -> ExperimentConfig:
    return load_config(
        preset="ci-tiny",
        overrides=[
            f"data.train=[{seqs['train']}]",
            f"data.val=[{seqs['val']}]",
            f"data.cache_dir={out.parent / 'cache'}",
            f"train.out_dir={out}",
            "train.eval_window_frames=20",
            f"train.epochs={epochs}",
            "train.max_steps_per_epoch=3",
            *extra,
        ],
    )


def _tensors(state: object) -> list[torch.Tensor]:
    """Every tensor of a nested state dict, in a fixed order."""
    if isinstance(state, torch.Tensor):
        return [state]
    if isinstance(state, dict):
        return [t for key in sorted(state, key=str) for t in _tensors(state[key])]
    if isinstance(state, list | tuple):
        return [t for item in state for t in _tensors(item)]
    return []


@pytest.mark.parametrize("extra", [(), ("loss.pool_negatives=0", "data.cache_dtype=float16")])
def test_two_epochs_equal_one_plus_resume(
    tiny_sequences: dict[str, Path], tmp_path: Path, extra: tuple[str, ...]
) -> None:
    straight = train(_config(tiny_sequences, tmp_path / "straight", 2, *extra))
    half = tmp_path / "resumed"
    train(_config(tiny_sequences, half, 1, *extra))
    resumed = train(_config(tiny_sequences, half, 2, *extra), resume=True)

    a = load_checkpoint(straight.last_checkpoint)
    b = load_checkpoint(resumed.last_checkpoint)
    assert a.epoch == b.epoch == 1
    for key, value in a.model.state_dict().items():
        assert torch.equal(value, b.model.state_dict()[key]), key
    opt_a, opt_b = _tensors(a.optimizer_state), _tensors(b.optimizer_state)
    assert len(opt_a) == len(opt_b) > 0
    assert all(torch.equal(x, y) for x, y in zip(opt_a, opt_b, strict=True))
    keys = ("loss", "val_recall_at_1", "steps")
    assert [{k: r[k] for k in keys} for r in straight.history] == [
        {k: r[k] for k in keys} for r in resumed.history
    ]
    assert straight.best_epoch == resumed.best_epoch
    assert straight.initial_val_recall_at_1 == resumed.initial_val_recall_at_1


def test_resuming_an_early_stopped_run_trains_nothing(
    tiny_sequences: dict[str, Path], tmp_path: Path
) -> None:
    out = tmp_path / "run"
    train(_config(tiny_sequences, out, 1))
    payload = torch.load(out / "last.pt", weights_only=True)
    assert payload["resume_state"]["stopped_early"] is False
    assert set(payload["resume_state"]["rng"]) >= {"torch", "numpy", "python"}
    payload["resume_state"]["stopped_early"] = True  # as if patience had run out at epoch 0
    torch.save(payload, out / "last.pt")
    resumed = train(_config(tiny_sequences, out, 3), resume=True)
    assert resumed.stopped_early and [row["epoch"] for row in resumed.history] == [0]
    assert load_checkpoint(out / "last.pt").epoch == 0
