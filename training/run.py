"""A training run as the commands start it: options -> resolved config -> (distributed) train.

``pnpgap train`` and ``python -m pnpgap.training`` (the torchrun target) are thin wrappers over
:func:`resolve_train_config` and :func:`run_training`; scripts call the same two functions.
Command-line options are applied as ``section.key=value`` overrides after the YAML file, so they
win over it, and explicit ``--set`` overrides win over both.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from .config import ExperimentConfig, load_config

if TYPE_CHECKING:
    from .trainer import TrainResult

__all__ = ["TrainRun", "option_overrides", "resolve_train_config", "run_training"]


def _yaml_str(path: str | Path) -> str:
    return json.dumps(str(path))  # JSON strings are valid YAML scalars, quotes included


def _yaml_list(paths: Sequence[str | Path]) -> str:
    return "[" + ", ".join(_yaml_str(p) for p in paths) + "]"


def option_overrides(
    *,
    data: Sequence[str | Path] = (),
    val: Sequence[str | Path] = (),
    test: Sequence[str | Path] = (),
    out: str | Path | None = None,
    device: str | None = None,
    epochs: int | None = None,
    no_slc: bool = False,
) -> list[str]:
    """The ``section.key=value`` overrides that the train command's options stand for.

    Paths are written as quoted YAML scalars, so names with spaces, colons or ``#`` survive.
    """
    extra: list[str] = []
    if data:
        extra.append("data.train=" + _yaml_list(data))
    if val:
        extra.append("data.val=" + _yaml_list(val))
    if test:
        extra.append("data.test=" + _yaml_list(test))
    if out is not None:
        extra.append(f"train.out_dir={_yaml_str(out)}")
    if device is not None:
        extra.append(f"train.device={device}")
    if epochs is not None:
        extra.append(f"train.epochs={epochs}")
    if no_slc:
        extra.append("model.slc=false")
    return extra


def resolve_train_config(
    config: str | Path | None = None,
    *,
    preset: str | None = None,
    overrides: Sequence[str] = (),
    data: Sequence[str | Path] = (),
    val: Sequence[str | Path] = (),
    test: Sequence[str | Path] = (),
    out: str | Path | None = None,
    device: str | None = None,
    epochs: int | None = None,
    no_slc: bool = False,
) -> ExperimentConfig:
    """defaults <- preset <- YAML file <- options <- ``overrides`` (``--set``), resolved.

    Raises:
        ConfigError: unknown preset/section/key or an invalid value, named with its source.
    """
    extra = option_overrides(
        data=data, val=val, test=test, out=out, device=device, epochs=epochs, no_slc=no_slc
    )
    return load_config(config, preset=preset, overrides=[*extra, *overrides])


@dataclass(frozen=True)
class TrainRun:
    """A finished run as this process saw it.

    Attributes:
        result: the trainer's ``TrainResult`` (every rank gets one).
        rank: this process's rank (0 without torchrun).
        world_size: number of processes (1 without torchrun).
    """

    result: TrainResult
    rank: int = 0
    world_size: int = 1

    @property
    def main_process(self) -> bool:
        """Rank 0: the process that reports and writes summaries."""
        return self.rank == 0


def run_training(config: ExperimentConfig, *, resume: bool = False) -> TrainRun:
    """Train ``config``; under torchrun, join the process group first and leave it after.

    A plain run does no distributed set-up. gloo serves CPU ranks, nccl CUDA ranks (see
    :func:`pnpgap.training.trainer.setup_distributed`).
    """
    import torch.distributed as dist

    from . import trainer

    distributed = trainer.setup_distributed(config.train.device)
    try:
        rank = dist.get_rank() if distributed else 0
        world = dist.get_world_size() if distributed else 1
        result = trainer.train(config, resume=resume)
    finally:
        if distributed:
            trainer.teardown_distributed()
    return TrainRun(result=result, rank=rank, world_size=world)
