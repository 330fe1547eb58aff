"""Named field presets: the parameters of a synthetic horticultural field, per crop type."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["PRESETS", "FieldPreset", "get_preset"]

KINDS = ("orchard", "tunnel")


@dataclass(frozen=True)
class FieldPreset:
    """Nominal field geometry; the world generator jitters most values per seed.

    Rows run along +x. ``row_spacing_m`` is the distance between plant lines, so each driven
    corridor lies between two lines. Lengths in metres; ``*_jitter`` values are relative
    (0.1 = 10 %).
    """

    name: str
    kind: str
    row_length_m: float
    row_spacing_m: float
    plant_spacing_m: float
    headland_m: float
    outer_lines: int
    spacing_jitter: float
    missing_probability: float
    gap_run_probability: float
    trunk_radius_m: float
    trunk_height_m: float
    canopy_along_m: float
    canopy_across_m: float
    canopy_half_height_m: float
    canopy_centre_m: float
    canopy_jitter: float
    foliage_extinction_per_m: float
    ground_amplitude_m: float
    tunnel_height_m: float = 0.0
    plastic_hit_probability: float = 0.0
    hoop_spacing_m: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"preset {self.name}: kind must be one of {KINDS}, got {self.kind!r}")
        positive = (
            "row_length_m",
            "row_spacing_m",
            "plant_spacing_m",
            "headland_m",
            "canopy_along_m",
            "canopy_across_m",
            "canopy_half_height_m",
            "foliage_extinction_per_m",
        )
        for name in positive:
            if getattr(self, name) <= 0:
                raise ValueError(
                    f"preset {self.name}: {name} must be > 0, got {getattr(self, name)}"
                )
        for name in (
            "spacing_jitter",
            "missing_probability",
            "gap_run_probability",
            "canopy_jitter",
        ):
            if not 0 <= getattr(self, name) < 1:
                raise ValueError(f"preset {self.name}: {name} must be in [0, 1)")
        if self.ground_amplitude_m < 0 or self.ground_amplitude_m > 0.1:
            # Larger undulation breaks the ground ray solver's convergence for grazing beams.
            raise ValueError(f"preset {self.name}: ground_amplitude_m must be in [0, 0.1]")
        if self.kind == "tunnel" and (self.tunnel_height_m <= 0 or self.hoop_spacing_m <= 0):
            raise ValueError(f"preset {self.name}: tunnels need tunnel_height_m and hoop_spacing_m")


PRESETS: dict[str, FieldPreset] = {
    # Apple orchard (ON22/OJ22-like): 3.5-4 m rows, trees every ~1.5 m, trained canopies.
    "orchard": FieldPreset(
        name="orchard",
        kind="orchard",
        row_length_m=45.0,
        row_spacing_m=3.8,
        plant_spacing_m=1.6,
        headland_m=9.0,
        outer_lines=3,
        spacing_jitter=0.08,
        missing_probability=0.06,
        gap_run_probability=0.02,
        trunk_radius_m=0.07,
        trunk_height_m=0.8,
        canopy_along_m=0.9,
        canopy_across_m=0.75,
        canopy_half_height_m=1.1,
        canopy_centre_m=1.9,
        canopy_jitter=0.2,
        foliage_extinction_per_m=0.9,
        ground_amplitude_m=0.04,
    ),
    # Cherry orchard (OJ23-like): wider rows, bigger and taller trees further apart.
    "cherry": FieldPreset(
        name="cherry",
        kind="orchard",
        row_length_m=50.0,
        row_spacing_m=5.0,
        plant_spacing_m=3.0,
        headland_m=10.0,
        outer_lines=3,
        spacing_jitter=0.08,
        missing_probability=0.08,
        gap_run_probability=0.02,
        trunk_radius_m=0.12,
        trunk_height_m=1.0,
        canopy_along_m=1.5,
        canopy_across_m=1.3,
        canopy_half_height_m=1.4,
        canopy_centre_m=2.5,
        canopy_jitter=0.25,
        foliage_extinction_per_m=0.7,
        ground_amplitude_m=0.05,
    ),
    # Table-top strawberries under polytunnels (SJ23-like): plants on ~1 m tables, plastic roof.
    "strawberry-tunnel": FieldPreset(
        name="strawberry-tunnel",
        kind="tunnel",
        row_length_m=50.0,
        row_spacing_m=2.6,
        plant_spacing_m=1.2,
        headland_m=9.0,
        outer_lines=3,
        spacing_jitter=0.05,
        missing_probability=0.04,
        gap_run_probability=0.01,
        trunk_radius_m=0.025,
        trunk_height_m=0.85,
        canopy_along_m=0.7,
        canopy_across_m=0.3,
        canopy_half_height_m=0.25,
        canopy_centre_m=1.05,
        canopy_jitter=0.2,
        foliage_extinction_per_m=2.0,
        ground_amplitude_m=0.03,
        tunnel_height_m=2.6,
        plastic_hit_probability=0.3,
        hoop_spacing_m=2.5,
    ),
}


def get_preset(name: str) -> FieldPreset:
    """Return ``PRESETS[name]``; unknown names raise ``ValueError`` listing the valid ones."""
    preset = PRESETS.get(name)
    if preset is None:
        raise ValueError(f"unknown synth preset {name!r}; valid: {', '.join(PRESETS)}")
    return preset
