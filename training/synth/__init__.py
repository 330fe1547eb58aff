"""Synthetic horticultural LiDAR sequences (orchards, vineyards, hedgerows, strawberry table tops,
beds and polytunnels) from several named LiDARs, in the HORTO-3DLM layout, for tests, demos, CI,
benchmarks and domain-randomised training data without the real dataset. numpy only."""

from __future__ import annotations

from pnpgap.training.synth.generate import (
    FieldSetup,
    SynthConfig,
    SynthSummary,
    generate_sequence,
    generate_sequences,
    plan_field,
)
from pnpgap.training.synth.lidar import LidarModel, simulate_scan
from pnpgap.training.synth.presets import PRESETS, FieldPreset, SynthError
from pnpgap.training.synth.randomize import randomize_field, randomize_route, randomize_sensor
from pnpgap.training.synth.report import count_revisit_pairs, plot_trajectory, summary_table
from pnpgap.training.synth.sensors import SENSORS, SensorSpec
from pnpgap.training.synth.trajectory import ROUTES, Route
from pnpgap.training.synth.world import World, build_world

__all__ = [
    "PRESETS",
    "ROUTES",
    "SENSORS",
    "FieldPreset",
    "FieldSetup",
    "LidarModel",
    "Route",
    "SensorSpec",
    "SynthConfig",
    "SynthError",
    "SynthSummary",
    "World",
    "build_world",
    "count_revisit_pairs",
    "generate_sequence",
    "generate_sequences",
    "plan_field",
    "plot_trajectory",
    "randomize_field",
    "randomize_route",
    "randomize_sensor",
    "simulate_scan",
    "summary_table",
]
