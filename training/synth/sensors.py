"""Named LiDAR sensors for the synthetic fields, with beam geometries from public datasheets.

Spinning units are described by their beam elevations and columns per sweep at 10 Hz; the
solid-state unit by a Risley-prism (rosette) scan pattern that never repeats, so every frame
samples a different set of directions inside its circular field of view.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pnpgap.training.synth.lidar import VLP32_ELEVATIONS_DEG, LidarModel

__all__ = ["SENSORS", "SensorSpec", "get_sensor"]


def _uniform(count: int, low: float, high: float) -> tuple[float, ...]:
    return tuple(round(float(v), 4) for v in np.linspace(low, high, count))


# Velodyne VLP-16 (Puck): 16 beams, -15 to +15 degrees at 2 degree steps.
VLP16_ELEVATIONS_DEG = _uniform(16, -15.0, 15.0)
# Velodyne HDL-64E S2/S3: upper block +2 to -8.33 degrees at 1/3 degree, lower block
# -8.83 to -24.33 degrees at 1/2 degree (26.9 degree vertical field of view).
HDL64_ELEVATIONS_DEG = tuple(
    sorted(_uniform(32, -8.3333, 2.0) + _uniform(32, -24.33, -8.83))
)  # fmt: skip
# Ouster OS1-128: 45 degree vertical field of view, uniform beam spacing (+-22.5 degrees).
OS1_128_ELEVATIONS_DEG = _uniform(128, -22.5, 22.5)
# Ouster OS0-128: 90 degree vertical field of view, uniform beam spacing (+-45 degrees).
OS0_128_ELEVATIONS_DEG = _uniform(128, -45.0, 45.0)


@dataclass(frozen=True)
class SensorSpec:
    """One sensor: its datasheet figures and the :class:`LidarModel` they give."""

    name: str
    description: str
    model: LidarModel

    @property
    def num_beams(self) -> int:
        """Beams of a spinning unit (elevation rings); 1 for the single-laser rosette."""
        return self.model.num_beams

    def lidar(self, azimuth_steps: int | None = None) -> LidarModel:
        """The model, with ``azimuth_steps`` columns per sweep instead of the native count."""
        if azimuth_steps is None or self.model.pattern != "spinning":
            return self.model
        from dataclasses import replace

        return replace(self.model, azimuth_steps=azimuth_steps)


SENSORS: dict[str, SensorSpec] = {
    "vlp-16": SensorSpec(
        "vlp-16",
        "Velodyne VLP-16: 16 beams, 30 deg vertical, 0.2 deg at 10 Hz, 100 m, +-3 cm",
        LidarModel(
            elevations_deg=VLP16_ELEVATIONS_DEG,
            azimuth_steps=1800,
            max_range_m=100.0,
            min_range_m=1.0,
            range_noise_m=0.03,
        ),
    ),
    "vlp-32c": SensorSpec(
        "vlp-32c",
        "Velodyne VLP-32C: 32 beams, -25 to +15 deg, dense at the horizon, 0.2 deg, 100 m kept",
        LidarModel(elevations_deg=VLP32_ELEVATIONS_DEG, azimuth_steps=1800),
    ),
    "hdl-64e": SensorSpec(
        "hdl-64e",
        "Velodyne HDL-64E: 64 beams, +2 to -24.9 deg in two blocks, ~0.18 deg at 10 Hz, 120 m",
        LidarModel(
            elevations_deg=HDL64_ELEVATIONS_DEG,
            azimuth_steps=2000,
            max_range_m=120.0,
            min_range_m=1.0,
            range_noise_m=0.02,
        ),
    ),
    "os1-128": SensorSpec(
        "os1-128",
        "Ouster OS1-128: 128 beams, 45 deg vertical (uniform), 1024 columns at 10 Hz, 120 m",
        LidarModel(
            elevations_deg=OS1_128_ELEVATIONS_DEG,
            azimuth_steps=1024,
            max_range_m=120.0,
            min_range_m=0.5,
            range_noise_m=0.015,
        ),
    ),
    "os0-128": SensorSpec(
        "os0-128",
        "Ouster OS0-128: 128 beams, 90 deg vertical (uniform), 1024 columns at 10 Hz, 50 m",
        LidarModel(
            elevations_deg=OS0_128_ELEVATIONS_DEG,
            azimuth_steps=1024,
            max_range_m=50.0,
            min_range_m=0.3,
            range_noise_m=0.015,
        ),
    ),
    "livox-mid70": SensorSpec(
        "livox-mid70",
        "Livox Mid-70-like solid state: forward-looking, 70.4 deg circular FOV, non-repetitive "
        "rosette, 100k points/s (10k per 0.1 s frame), 90 m",
        LidarModel(
            elevations_deg=(0.0,),
            pattern="rosette",
            fov_deg=70.4,
            points_per_scan=10_000,
            max_range_m=90.0,
            min_range_m=0.1,
            range_noise_m=0.02,
        ),
    ),
}


def get_sensor(name: str) -> SensorSpec:
    """Return ``SENSORS[name]``; unknown names raise ``SynthError`` listing the valid ones."""
    from pnpgap.training.synth.presets import SynthError

    spec = SENSORS.get(name)
    if spec is None:
        raise SynthError(f"unknown synth sensor {name!r}; valid: {', '.join(SENSORS)}")
    return spec
