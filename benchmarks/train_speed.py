"""Training throughput, before vs after, side by side: tuples per second and a per-phase breakdown.

``pnpgap bench train`` runs the trainer's own step (:func:`pnpgap.training.trainer.train_step`)
for two configurations on the same sequences, the same machine and the same thread count:

* ``before``: the preset with ``CPU_SMALL_BEFORE`` on top (cpu-small as the shipped model was
  trained: every tuple brings 3 mined negatives, float32 cache, shuffled points, 8 tuples/step,
  torch's default AdamW kernel), and the backbone's ReLUs out of place as they were then
  (in place is bit-identical, see :class:`pnpgap.training.models.pgap_net.PointwiseMLP`);
* ``after``: the preset as it is now.

Steps of the two alternate in rounds (``steps`` of one, then ``steps`` of the other, ``rounds``
times), so a machine whose load changes during the run (other jobs, turbo, thermal limits)
slows both alike; the ratio is that of the summed times. Timed phases: data (tuple assembly and
negative masks from the memory-mapped cache), augment, forward, loss, backward, optimiser.
Validation (embedding the validation sequence once per epoch) is not part of a step and is not
timed here. Optionally a third variant runs ``after`` through ``torch.compile``.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .report import Table, machine_info

__all__ = ["TrainSpeedConfig", "run_train_speed", "train_speed_tables"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainSpeedConfig:
    """What to time.

    Attributes:
        data: training sequence folders (or dataset roots); empty: one synthetic orchard field
            generated under ``work_dir`` (reused by later runs).
        work_dir: synthetic data and caches.
        preset: trainer preset both variants start from.
        before: overrides that make the "before" variant.
        overrides: ``section.key=value`` applied to both variants.
        steps: timed steps of one variant per round.
        rounds: alternations of the variants.
        warmup: untimed steps per variant first.
        threads: torch intra-op threads (``None``: the preset's ``train.threads``).
        compile: also time the "after" variant under ``torch.compile``.
    """

    data: tuple[str, ...] = ()
    work_dir: str = "runs/bench-train"
    preset: str = "cpu-small"
    before: tuple[str, ...] | None = None
    overrides: tuple[str, ...] = ()
    steps: int = 10
    rounds: int = 3
    warmup: int = 2
    threads: int | None = None
    compile: bool = False

    def __post_init__(self) -> None:
        for name in ("steps", "rounds"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.warmup < 0:
            raise ValueError(f"warmup must be >= 0, got {self.warmup}")
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"threads must be >= 1, got {self.threads}")


@dataclass
class _Variant:
    """One configuration's model, optimiser, data and accumulated timings."""

    name: str
    config: Any
    dataset: Any
    net: Any
    optimizer: Any
    order: np.ndarray
    rng: np.random.Generator
    generator: Any
    compiled: bool = False
    cursor: int = 0
    steps: int = 0
    tuples: int = 0
    scans: int = 0
    seconds: dict[str, float] | None = None

    def next_chunk(self) -> list[int]:
        size = self.config.train.batch_tuples
        if self.cursor + size > len(self.order):
            self.order = self.rng.permutation(len(self.dataset))
            self.cursor = 0
        chunk: list[int] = self.order[self.cursor : self.cursor + size].tolist()
        self.cursor += size
        return chunk


def _sequences(config: TrainSpeedConfig, show_progress: bool) -> list[Path]:
    from pnpgap.training.sequences import list_sequences

    if config.data:
        return [seq for entry in config.data for seq in list_sequences(entry)]
    from pnpgap.training.synth import SynthConfig, generate_sequence

    synth = SynthConfig(preset="orchard", rows=3, revisits=3, seed=0)
    path = Path(config.work_dir) / "synthetic" / synth.default_name
    if not (path / "extracted").is_dir():
        logger.info("generating synthetic sequence %s", path)
        generate_sequence(path, synth, show_progress=show_progress)
    return [path]


def _variant(
    name: str,
    overrides: Sequence[str],
    config: TrainSpeedConfig,
    sequences: list[Any],
    compiled: bool,
    show_progress: bool,
) -> _Variant:
    """Build one variant; "before" also gets the out-of-place ReLUs of the earlier code."""
    import torch
    from pnpgap.training.checkpoint import build_place_model
    from pnpgap.training.config import load_config
    from pnpgap.training.datasets import build_scan_cache
    from pnpgap.training.trainer import build_optimizer, build_tuple_dataset

    # The variant's own overrides come last: --set cannot undo what makes 'before' before.
    resolved = load_config(preset=config.preset, overrides=[*config.overrides, *overrides])
    dc, mc, tc = resolved.data, resolved.model, resolved.train
    if tc.device == "cuda" or (tc.device == "auto" and torch.cuda.is_available()):
        raise ValueError("pnpgap bench train times CPU training; use a cpu preset or train.device")
    caches = [
        build_scan_cache(
            s.scan_paths,
            dc.preprocess(),
            Path(config.work_dir) / "cache",
            name=s.name,
            resamplings=dc.cache_resamplings,
            dtype=dc.cache_dtype,
            show_progress=show_progress,
        )
        for s in sequences
    ]
    dataset = build_tuple_dataset(resolved, sequences, caches)
    torch.manual_seed(tc.seed)
    model = build_place_model(
        mc.kind, mc.descriptor_hparams(), dataset.num_classes, slc=mc.slc, slc_hidden=mc.slc_hidden
    )
    if name == "before":
        for module in model.modules():
            if isinstance(module, torch.nn.ReLU):
                module.inplace = False
    net = torch.compile(model, dynamic=True) if compiled else model
    optimizer = build_optimizer(model, resolved)
    rng = np.random.default_rng(tc.seed)
    return _Variant(
        name=name,
        config=resolved,
        dataset=dataset,
        net=net,
        optimizer=optimizer,
        order=rng.permutation(len(dataset)),
        rng=rng,
        generator=torch.Generator().manual_seed(tc.seed),
        compiled=compiled,
        seconds={},
    )


def _run_steps(variant: _Variant, count: int, timed: bool) -> None:
    import torch
    from pnpgap.training.trainer import train_step

    device = torch.device("cpu")
    variant.net.train()
    for _ in range(count):
        sums: dict[str, float] = {}
        started = time.perf_counter()
        batch = variant.dataset.make_batch(variant.next_chunk(), variant.rng)
        sums["data"] = time.perf_counter() - started
        loss = train_step(
            variant.net,
            batch,
            variant.optimizer,
            None,
            variant.config,
            device,
            None,
            variant.generator,
            timings=sums,
        )[0]
        if not np.isfinite(loss):
            raise FloatingPointError(f"{variant.name}: the training loss became {loss}")
        if timed and variant.seconds is not None:
            for phase, seconds in sums.items():
                variant.seconds[phase] = variant.seconds.get(phase, 0.0) + seconds
            variant.steps += 1
            variant.tuples += len(batch.anchors)
            variant.scans += len(batch.scan_ids)


def _summary(variant: _Variant) -> dict[str, Any]:
    from pnpgap.training.trainer import PHASES

    seconds = variant.seconds or {}
    total = sum(seconds.values())
    tc, dc, lc = variant.config.train, variant.config.data, variant.config.loss
    return {
        "settings": {
            "batch_tuples": tc.batch_tuples,
            "pool_negatives": lc.pool_negatives,
            "cache_dtype": dc.cache_dtype,
            "shuffle_points": dc.shuffle_points,
            "num_points": dc.num_points,
            "optimizer_impl": tc.optimizer_impl,
        },
        "steps": variant.steps,
        "tuples": variant.tuples,
        "scans_forwarded": variant.scans,
        "seconds": round(total, 3),
        "tuples_per_s": variant.tuples / total,
        "scans_per_s": variant.scans / total,
        "scans_per_tuple": variant.scans / max(variant.tuples, 1),
        "ms_per_step": {p: 1000 * seconds.get(p, 0.0) / variant.steps for p in PHASES},
        "ms_per_tuple": {p: 1000 * seconds.get(p, 0.0) / variant.tuples for p in PHASES},
    }


def run_train_speed(config: TrainSpeedConfig, *, show_progress: bool = False) -> dict[str, Any]:
    """Time the variants side by side; returns the JSON-ready result with its tables."""
    import torch
    from pnpgap.training.config import CPU_SMALL_BEFORE, load_config
    from pnpgap.training.sequences import load_sequence

    before = CPU_SMALL_BEFORE if config.before is None else config.before
    resolved = load_config(preset=config.preset, overrides=config.overrides)
    threads = config.threads if config.threads is not None else resolved.train.threads
    previous = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        paths = _sequences(config, show_progress)
        sequences = [load_sequence(p, resolved.data.format) for p in paths]
        specs: list[tuple[str, Sequence[str], bool]] = [
            ("before", before, False),
            ("after", (), False),
        ]
        if config.compile:
            specs.append(("after+compile", (), True))
        variants = [_variant(n, o, config, sequences, c, show_progress) for n, o, c in specs]
        compile_s = None
        for variant in variants:
            started = time.perf_counter()
            # A compiled model compiles on its first steps (and again for a new pool size).
            _run_steps(variant, max(config.warmup, 2) if variant.compiled else config.warmup, False)
            if variant.compiled:
                compile_s = time.perf_counter() - started
        for _ in range(config.rounds):
            for variant in variants:
                _run_steps(variant, config.steps, True)
    finally:
        torch.set_num_threads(previous)
    summaries = {v.name: _summary(v) for v in variants}
    ratio = summaries["after"]["tuples_per_s"] / summaries["before"]["tuples_per_s"]
    result: dict[str, Any] = {
        "benchmark": "train",
        "machine": machine_info(threads),
        "config": {
            "preset": config.preset,
            "before": list(before),
            "overrides": list(config.overrides),
            "sequences": [str(p) for p in paths],
            "num_tuples": len(variants[0].dataset),
            "steps_per_round": config.steps,
            "rounds": config.rounds,
            "warmup": config.warmup,
        },
        "variants": summaries,
        "speedup_after_vs_before": ratio,
        "compile_seconds": compile_s,
    }
    result["tables"] = [t.to_dict() for t in train_speed_tables(result)]
    return result


def train_speed_tables(result: dict[str, Any]) -> list[Table]:
    """Throughput and per-phase tables of a :func:`run_train_speed` result."""
    from pnpgap.training.trainer import PHASES

    variants: dict[str, dict[str, Any]] = result["variants"]
    base = variants["before"]["tuples_per_s"]
    throughput = Table(
        title="Throughput (tuples per second of optimiser steps)",
        columns=(
            "variant",
            "tuples/step",
            "pool negatives",
            "cache",
            "scans/tuple",
            "tuples/s",
            "scans/s",
            "vs before",
        ),
        rows=tuple(
            (
                name,
                str(v["settings"]["batch_tuples"]),
                str(v["settings"]["pool_negatives"]),
                str(v["settings"]["cache_dtype"]),
                f"{v['scans_per_tuple']:.2f}",
                f"{v['tuples_per_s']:.1f}",
                f"{v['scans_per_s']:.1f}",
                f"{v['tuples_per_s'] / base:.2f}x",
            )
            for name, v in variants.items()
        ),
        note=(
            f"after / before = {result['speedup_after_vs_before']:.2f}x; steps of the variants "
            "alternate in rounds on the same data and threads"
            + (
                f"; torch.compile took {result['compile_seconds']:.0f} s before its first step"
                if result.get("compile_seconds")
                else ""
            )
        ),
    )
    rows = [
        (
            phase,
            *(
                f"{v['ms_per_step'][phase]:.1f} ({v['ms_per_tuple'][phase]:.2f})"
                for v in variants.values()
            ),
        )
        for phase in PHASES
    ]
    rows.append(
        (
            "total",
            *(
                f"{sum(v['ms_per_step'].values()):.1f} ({sum(v['ms_per_tuple'].values()):.2f})"
                for v in variants.values()
            ),
        )
    )
    breakdown = Table(
        title="Per-phase time, ms per step (ms per tuple)",
        columns=("phase", *variants),
        rows=tuple(rows),
    )
    return [throughput, breakdown]
