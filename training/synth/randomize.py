"""Domain randomisation: per-field random draws around a named preset, sensor and route.

A model trained on a handful of fixed fields learns their quirks; drawing every field's geometry
(spacing, planting age, season, terrain, clutter, edges), the sensor's mounting and noise and the
robot's route from wide ranges makes the simulator's own regularities less useful to it. All
draws come from one generator, so the same seed gives the same field.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from pnpgap.training.synth.lidar import LidarModel
from pnpgap.training.synth.presets import EDGES, FieldPreset
from pnpgap.training.synth.trajectory import ROUTES

__all__ = ["randomize_field", "randomize_route", "randomize_sensor"]


def randomize_field(preset: FieldPreset, rng: np.random.Generator) -> FieldPreset:
    """A field drawn around ``preset``: spacing, age (canopy size), season, gaps, terrain, clutter.

    Crop type and structure (trees, trellis, table tops, beds, tunnels) stay those of the preset.
    """
    age = float(rng.uniform(0.45, 1.15))  # young (small canopies) to overgrown
    trees = preset.kind == "orchard"
    canopy = age if trees else float(rng.uniform(0.8, 1.2))
    leaf_off = preset.leaf_off or (preset.deciduous and trees and bool(rng.random() < 0.35))
    if preset.leaf_off and rng.random() < 0.5:
        leaf_off = False  # a winter preset may be drawn in leaf
    covered = preset.kind in ("tunnel", "beds") and preset.tunnel_height_m > 0
    slope_limit = 2.0 if covered else 8.0
    return replace(
        preset,
        row_length_m=preset.row_length_m * float(rng.uniform(0.7, 1.3)),
        row_spacing_m=preset.row_spacing_m * float(rng.uniform(0.88, 1.15)),
        plant_spacing_m=preset.plant_spacing_m * float(rng.uniform(0.8, 1.25)),
        headland_m=preset.headland_m * float(rng.uniform(0.8, 1.3)),
        missing_probability=float(rng.uniform(0.0, 0.2)),
        gap_run_probability=float(rng.uniform(0.0, 0.04)),
        canopy_along_m=preset.canopy_along_m * canopy,
        canopy_across_m=preset.canopy_across_m * canopy,
        canopy_half_height_m=preset.canopy_half_height_m * canopy,
        canopy_centre_m=preset.canopy_centre_m * (0.6 + 0.4 * canopy if trees else 1.0),
        trunk_radius_m=preset.trunk_radius_m * (0.5 + 0.5 * age if trees else 1.0),
        foliage_extinction_per_m=preset.foliage_extinction_per_m * float(rng.uniform(0.7, 1.4)),
        leaf_off=leaf_off,
        ground_amplitude_m=float(rng.uniform(0.01, 0.1)),
        slope_pct=float(rng.uniform(0.0, slope_limit)),
        ground_roughness_m=float(rng.uniform(0.0, 0.05)),
        bins=int(rng.poisson(2.0)),
        people=int(rng.poisson(1.5)),
        vehicles=int(rng.poisson(0.8)),
        edges=str(EDGES[int(rng.integers(len(EDGES)))]),
    )


def randomize_sensor(
    model: LidarModel, preset: FieldPreset, rng: np.random.Generator
) -> LidarModel:
    """The sensor with a drawn mount (height, pitch), range noise, dropout and intensity gain.

    Forward-looking units are often tilted down towards the ground ahead; spinning ones are
    mounted roughly level. Under a tunnel the mount stays well below the roof.
    """
    height = float(rng.uniform(0.45, 1.8))
    if preset.tunnel_height_m > 0:
        height = min(height, preset.tunnel_height_m - 0.9)
    if model.pattern == "rosette":
        pitch = float(rng.uniform(-15.0, 3.0))
    else:
        pitch = float(np.clip(rng.normal(0.0, 2.0), -5.0, 5.0))
    return replace(
        model,
        mount_height_m=height,
        mount_pitch_deg=pitch,
        range_noise_m=model.range_noise_m * float(rng.uniform(0.5, 2.0)),
        dropout=float(rng.uniform(0.0, 0.12)),
        intensity_gain=float(rng.uniform(0.6, 1.4)),
    )


def randomize_route(rng: np.random.Generator) -> str:
    """A route name drawn from :data:`~pnpgap.training.synth.trajectory.ROUTES`."""
    names = list(ROUTES)
    return names[int(rng.integers(len(names)))]
