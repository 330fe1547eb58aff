"""Named field presets: the parameters of a synthetic horticultural field, per crop type.

Figures are typical published planting geometries (row and plant spacing, trellis post spacing and
wire heights, table-top and tunnel sizes), rounded; the world generator jitters most of them per
seed, and :func:`~pnpgap.training.synth.randomize.randomize_field` draws whole fields around them.
"""

from __future__ import annotations

from dataclasses import dataclass

from pnpgap_infer.errors import PnpgapError

__all__ = ["EDGES", "KINDS", "PRESETS", "FieldPreset", "SynthError", "get_preset"]

#: ``orchard``: trees (also hedgerows and vines, optionally on posts and wires); ``tunnel``: table
#: tops (under a polytunnel when ``tunnel_height_m`` > 0); ``beds``: ground beds under a tunnel.
KINDS = ("orchard", "tunnel", "beds")
#: What stands beyond the outermost plant lines along the field's long sides.
EDGES = ("none", "tree-line", "buildings")


class SynthError(PnpgapError, ValueError):
    """A synthetic-field parameter is out of range or unknown (also a ``ValueError``)."""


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
    #: Plant lines under one tunnel span (1: a tunnel per corridor).
    lines_per_span: int = 1
    crop: str = ""
    #: Trellis: posts every ``post_spacing_m`` along each line (0: none), wires at these heights.
    post_spacing_m: float = 0.0
    post_height_m: float = 0.0
    post_radius_m: float = 0.05
    wire_heights_m: tuple[float, ...] = ()
    #: Effective wire radius: the wire plus part of the beam footprint.
    wire_radius_m: float = 0.012
    deciduous: bool = True
    #: Leaf-off (winter): canopies keep only wood, a fraction of the leaf-on extinction.
    leaf_off: bool = False
    #: Terrain: a plane of this gradient (percent, direction drawn per seed) plus grass tufts.
    slope_pct: float = 0.0
    ground_roughness_m: float = 0.0
    #: Clutter per field: fruit bins (stacks), people, vehicles; ``edges`` along the long sides.
    bins: int = 0
    people: int = 0
    vehicles: int = 0
    edges: str = "none"

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise SynthError(f"preset {self.name}: kind must be one of {KINDS}, got {self.kind!r}")
        if self.edges not in EDGES:
            raise SynthError(
                f"preset {self.name}: edges must be one of {EDGES}, got {self.edges!r}"
            )
        if not 0 <= self.slope_pct <= 15:
            raise SynthError(
                f"preset {self.name}: slope_pct must be in [0, 15], got {self.slope_pct}"
            )
        if not 0 <= self.ground_roughness_m <= 0.1:
            raise SynthError(f"preset {self.name}: ground_roughness_m must be in [0, 0.1]")
        if min(self.bins, self.people, self.vehicles) < 0 or self.lines_per_span < 1:
            raise SynthError(f"preset {self.name}: clutter counts >= 0, lines_per_span >= 1")
        if self.post_spacing_m < 0 or (self.post_spacing_m > 0 and self.post_height_m <= 0):
            raise SynthError(f"preset {self.name}: posts need post_spacing_m and post_height_m > 0")
        if self.wire_heights_m and self.post_spacing_m <= 0:
            raise SynthError(f"preset {self.name}: wires need posts (post_spacing_m > 0)")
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
                raise SynthError(
                    f"preset {self.name}: {name} must be > 0, got {getattr(self, name)}"
                )
        for name in (
            "spacing_jitter",
            "missing_probability",
            "gap_run_probability",
            "canopy_jitter",
        ):
            if not 0 <= getattr(self, name) < 1:
                raise SynthError(f"preset {self.name}: {name} must be in [0, 1)")
        if self.ground_amplitude_m < 0 or self.ground_amplitude_m > 0.1:
            # Larger undulation breaks the ground ray solver's convergence for grazing beams.
            raise SynthError(f"preset {self.name}: ground_amplitude_m must be in [0, 0.1]")
        if self.kind == "beds" and self.tunnel_height_m <= 0:
            raise SynthError(f"preset {self.name}: ground beds stand under a tunnel")
        if self.tunnel_height_m > 0 and self.hoop_spacing_m <= 0:
            raise SynthError(f"preset {self.name}: tunnels need tunnel_height_m and hoop_spacing_m")

    @property
    def covered(self) -> bool:
        """Whether a polytunnel covers the plant lines."""
        return self.kind in ("tunnel", "beds") and self.tunnel_height_m > 0


PRESETS: dict[str, FieldPreset] = {
    # Apple orchard (ON22/OJ22-like): 3.5-4 m rows, trees every ~1.5 m, trained canopies.
    "orchard": FieldPreset(
        name="orchard",
        kind="orchard",
        crop="apple, mature, leaf-on",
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
        crop="cherry, mature, leaf-on",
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
        crop="strawberry table tops under a polytunnel",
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
    # Young apple planting on a trellis: small trees every metre, posts every ~9 m, three wires.
    "apple-young": FieldPreset(
        name="apple-young",
        kind="orchard",
        crop="apple, young (2nd leaf) on a post-and-wire trellis",
        row_length_m=50.0,
        row_spacing_m=3.5,
        plant_spacing_m=1.0,
        headland_m=9.0,
        outer_lines=3,
        spacing_jitter=0.06,
        missing_probability=0.08,
        gap_run_probability=0.02,
        trunk_radius_m=0.03,
        trunk_height_m=0.6,
        canopy_along_m=0.35,
        canopy_across_m=0.3,
        canopy_half_height_m=0.65,
        canopy_centre_m=1.35,
        canopy_jitter=0.3,
        foliage_extinction_per_m=1.4,
        ground_amplitude_m=0.04,
        post_spacing_m=9.0,
        post_height_m=2.8,
        post_radius_m=0.05,
        wire_heights_m=(0.8, 1.5, 2.2),
        slope_pct=2.0,
        ground_roughness_m=0.02,
        bins=1,
        people=1,
        vehicles=1,
        edges="tree-line",
    ),
    # Mature trellised apple in winter: bare wood, posts and wires show through the canopies.
    "apple-leafoff": FieldPreset(
        name="apple-leafoff",
        kind="orchard",
        crop="apple, mature, leaf-off (winter) on posts and wires",
        row_length_m=45.0,
        row_spacing_m=3.6,
        plant_spacing_m=1.4,
        headland_m=9.0,
        outer_lines=3,
        spacing_jitter=0.08,
        missing_probability=0.06,
        gap_run_probability=0.02,
        trunk_radius_m=0.08,
        trunk_height_m=0.8,
        canopy_along_m=0.85,
        canopy_across_m=0.7,
        canopy_half_height_m=1.1,
        canopy_centre_m=1.9,
        canopy_jitter=0.2,
        foliage_extinction_per_m=0.9,
        ground_amplitude_m=0.05,
        post_spacing_m=12.0,
        post_height_m=3.2,
        post_radius_m=0.06,
        wire_heights_m=(1.0, 1.8, 2.6),
        leaf_off=True,
        slope_pct=3.0,
        ground_roughness_m=0.03,
        bins=4,
        vehicles=1,
        edges="buildings",
    ),
    # Vertical-shoot-positioned vineyard on a hillside: 2.4 m rows, posts every 5.5 m, four wires.
    "vineyard": FieldPreset(
        name="vineyard",
        kind="orchard",
        crop="grapevine, VSP trellis, leaf-on, hillside",
        row_length_m=60.0,
        row_spacing_m=2.4,
        plant_spacing_m=1.1,
        headland_m=8.0,
        outer_lines=3,
        spacing_jitter=0.05,
        missing_probability=0.05,
        gap_run_probability=0.01,
        trunk_radius_m=0.04,
        trunk_height_m=0.8,
        canopy_along_m=0.65,
        canopy_across_m=0.25,
        canopy_half_height_m=0.45,
        canopy_centre_m=1.4,
        canopy_jitter=0.2,
        foliage_extinction_per_m=2.2,
        ground_amplitude_m=0.06,
        post_spacing_m=5.5,
        post_height_m=1.9,
        post_radius_m=0.04,
        wire_heights_m=(0.8, 1.15, 1.5, 1.85),
        wire_radius_m=0.01,
        slope_pct=6.0,
        ground_roughness_m=0.03,
        people=1,
        vehicles=1,
        edges="tree-line",
    ),
    # Super-high-density olive hedgerow: 4 m rows, trees every 1.4 m merge into a 3 m hedge.
    "olive-hedgerow": FieldPreset(
        name="olive-hedgerow",
        kind="orchard",
        crop="olive, super-high-density hedgerow, evergreen",
        row_length_m=55.0,
        row_spacing_m=4.0,
        plant_spacing_m=1.4,
        headland_m=9.0,
        outer_lines=3,
        spacing_jitter=0.07,
        missing_probability=0.04,
        gap_run_probability=0.01,
        trunk_radius_m=0.07,
        trunk_height_m=0.6,
        canopy_along_m=1.0,
        canopy_across_m=0.6,
        canopy_half_height_m=1.1,
        canopy_centre_m=1.8,
        canopy_jitter=0.2,
        foliage_extinction_per_m=1.4,
        ground_amplitude_m=0.05,
        deciduous=False,
        slope_pct=3.0,
        ground_roughness_m=0.04,
        bins=2,
        vehicles=1,
        edges="buildings",
    ),
    # Citrus hedgerow: 6 m rows, big round canopies every 2.5 m touching along the row.
    "citrus-hedgerow": FieldPreset(
        name="citrus-hedgerow",
        kind="orchard",
        crop="citrus (orange), hedgerow, evergreen",
        row_length_m=60.0,
        row_spacing_m=6.0,
        plant_spacing_m=2.5,
        headland_m=10.0,
        outer_lines=2,
        spacing_jitter=0.07,
        missing_probability=0.05,
        gap_run_probability=0.01,
        trunk_radius_m=0.1,
        trunk_height_m=0.5,
        canopy_along_m=1.5,
        canopy_across_m=1.5,
        canopy_half_height_m=1.5,
        canopy_centre_m=2.0,
        canopy_jitter=0.2,
        foliage_extinction_per_m=1.6,
        ground_amplitude_m=0.05,
        deciduous=False,
        slope_pct=1.5,
        ground_roughness_m=0.03,
        bins=3,
        people=2,
        vehicles=1,
        edges="tree-line",
    ),
    # Open-air table tops (no tunnel): tables at ~1 m, 2 m pitch, pickers and bins about.
    "strawberry-tabletop": FieldPreset(
        name="strawberry-tabletop",
        kind="tunnel",
        crop="strawberry table tops, open air",
        row_length_m=45.0,
        row_spacing_m=2.0,
        plant_spacing_m=1.0,
        headland_m=8.0,
        outer_lines=3,
        spacing_jitter=0.04,
        missing_probability=0.05,
        gap_run_probability=0.01,
        trunk_radius_m=0.025,
        trunk_height_m=1.0,
        canopy_along_m=0.6,
        canopy_across_m=0.3,
        canopy_half_height_m=0.25,
        canopy_centre_m=1.2,
        canopy_jitter=0.2,
        foliage_extinction_per_m=2.0,
        ground_amplitude_m=0.02,
        deciduous=False,
        ground_roughness_m=0.01,
        bins=2,
        people=2,
        edges="buildings",
    ),
    # Ground beds (raised, plastic mulch) under wide Spanish tunnels: four beds per 6.4 m span.
    "strawberry-beds": FieldPreset(
        name="strawberry-beds",
        kind="beds",
        crop="strawberry, raised ground beds under multi-bed tunnels",
        row_length_m=50.0,
        row_spacing_m=1.6,
        plant_spacing_m=0.6,
        headland_m=8.0,
        outer_lines=4,
        spacing_jitter=0.03,
        missing_probability=0.04,
        gap_run_probability=0.01,
        trunk_radius_m=0.03,
        trunk_height_m=0.25,
        canopy_along_m=0.4,
        canopy_across_m=0.38,
        canopy_half_height_m=0.15,
        canopy_centre_m=0.35,
        canopy_jitter=0.2,
        foliage_extinction_per_m=2.5,
        ground_amplitude_m=0.02,
        tunnel_height_m=3.2,
        plastic_hit_probability=0.3,
        hoop_spacing_m=2.0,
        lines_per_span=4,
        deciduous=False,
        people=1,
        edges="tree-line",
    ),
}


def get_preset(name: str) -> FieldPreset:
    """Return ``PRESETS[name]``; unknown names raise ``SynthError`` listing the valid ones."""
    preset = PRESETS.get(name)
    if preset is None:
        raise SynthError(f"unknown synth preset {name!r}; valid: {', '.join(PRESETS)}")
    return preset
