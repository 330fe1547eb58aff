"""Synthetic horticultural LiDAR sequences (orchards, strawberry polytunnels) in the HORTO-3DLM
layout, for tests, demos, CI and benchmarks without the real dataset. numpy only."""

from __future__ import annotations

from pnpgap.training.synth.generate import (
    SynthConfig,
    SynthSummary,
    generate_sequence,
    generate_sequences,
)
from pnpgap.training.synth.lidar import LidarModel, simulate_scan
from pnpgap.training.synth.presets import PRESETS, FieldPreset
from pnpgap.training.synth.report import count_revisit_pairs, plot_trajectory, summary_table
from pnpgap.training.synth.world import World, build_world

__all__ = [
    "PRESETS",
    "FieldPreset",
    "LidarModel",
    "SynthConfig",
    "SynthSummary",
    "World",
    "build_world",
    "count_revisit_pairs",
    "generate_sequence",
    "generate_sequences",
    "plot_trajectory",
    "simulate_scan",
    "summary_table",
]
