"""A synthetic field of parallel plant rows, described by simple ray-traceable primitives.

Rows run along +x from ``x = 0`` to ``x = row_length_m``; headlands lie beyond both ends. The driven
corridors lie between consecutive plant lines. Everything is jittered per seed (line and plant
spacing, canopy size, missing plants, headland landmarks) so rows look alike but not identical,
which is exactly what makes horticultural place recognition ambiguous.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import pairwise

import numpy as np
import numpy.typing as npt
from pnpgap.training.synth.presets import FieldPreset

__all__ = ["MATERIALS", "World", "build_world"]

#: Material ids used by the primitives; the LiDAR model maps them to intensities.
MATERIALS = ("ground", "trunk", "foliage", "plastic", "metal", "wood")
GROUND, TRUNK, FOLIAGE, PLASTIC, METAL, WOOD = range(len(MATERIALS))

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


@dataclass(frozen=True)
class World:
    """The field: geometry for the trajectory and segments, primitives for the LiDAR.

    Attributes:
        preset: the preset it was built from.
        row_length_m: length of every row (x extent of the plant lines).
        headland_m: depth of the turning area at each end.
        corridor_y: (R,) y of the driven corridor centre lines.
        corridor_edges: (R + 1,) y of the plant lines bounding the driven corridors.
        cylinders: (M, 5) vertical solid cylinders ``cx, cy, radius, z0, z1``.
        cylinder_material: (M,) material ids.
        ellipsoids: (E, 6) porous ellipsoids ``cx, cy, cz, a (x), b (y), c (z)``.
        ellipsoid_extinction: (E,) Beer-Lambert extinction per metre inside.
        ellipsoid_material: (E,) material ids.
        boxes: (K, 6) solid axis-aligned boxes ``xmin, xmax, ymin, ymax, zmin, zmax``.
        box_material: (K,) material ids.
        shells: (S, 6) thin elliptic half-cylinders along x ``x0, x1, yc, zc, a (y), b (z)``.
        shell_hit_probability: (S,) probability that a beam crossing the film returns.
        ground_waves: (W, 4) ``amplitude, kx, ky, phase`` of the ground undulation.
    """

    preset: FieldPreset
    row_length_m: float
    headland_m: float
    corridor_y: FloatArray
    corridor_edges: FloatArray
    cylinders: FloatArray
    cylinder_material: IntArray
    ellipsoids: FloatArray
    ellipsoid_extinction: FloatArray
    ellipsoid_material: IntArray
    boxes: FloatArray
    box_material: IntArray
    shells: FloatArray
    shell_hit_probability: FloatArray
    ground_waves: FloatArray

    @property
    def num_rows(self) -> int:
        """Number of driven corridors (one segment each)."""
        return len(self.corridor_y)

    def ground_height(self, x: npt.ArrayLike, y: npt.ArrayLike) -> FloatArray:
        """Ground z at (x, y): a sum of long, low sine waves (gradient < 0.6 %)."""
        xs, ys = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        z = np.zeros(np.broadcast(xs, ys).shape)
        for amplitude, kx, ky, phase in self.ground_waves:
            z = z + amplitude * np.sin(kx * xs + ky * ys + phase)
        return z


class _Parts:
    """Collects primitives while the world is built."""

    def __init__(self) -> None:
        self.cylinders: list[tuple[float, ...]] = []
        self.cylinder_material: list[int] = []
        self.ellipsoids: list[tuple[float, ...]] = []
        self.ellipsoid_extinction: list[float] = []
        self.ellipsoid_material: list[int] = []
        self.boxes: list[tuple[float, ...]] = []
        self.box_material: list[int] = []
        self.shells: list[tuple[float, ...]] = []
        self.shell_hit_probability: list[float] = []


def _ground_waves(preset: FieldPreset, rng: np.random.Generator) -> FloatArray:
    # Long wavelengths keep slopes tiny so the fixed-point ground intersection converges.
    weights = np.array([0.5, 0.3, 0.2])
    wavelengths = rng.uniform(45.0, 90.0, size=3)
    angles = rng.uniform(0, np.pi, size=3)
    k = 2 * np.pi / wavelengths
    return np.stack(
        [
            preset.ground_amplitude_m * weights,
            k * np.cos(angles),
            k * np.sin(angles),
            rng.uniform(0, 2 * np.pi, size=3),
        ],
        axis=1,
    )


def _plant_positions(preset: FieldPreset, length: float, rng: np.random.Generator) -> FloatArray:
    """x of the plants along one line: jittered spacing, missing plants and short gaps."""
    line_scale = 1 + rng.uniform(-preset.spacing_jitter, preset.spacing_jitter) / 2
    spacing = preset.plant_spacing_m * line_scale
    count = int(length / spacing) + 2
    steps = spacing * (1 + rng.uniform(-preset.spacing_jitter, preset.spacing_jitter, count))
    xs = rng.uniform(0.3, 0.3 + spacing) + np.concatenate([[0.0], np.cumsum(steps[:-1])])
    xs = xs[xs < length - 0.3]
    keep = rng.random(len(xs)) >= preset.missing_probability
    for start in np.flatnonzero(rng.random(len(xs)) < preset.gap_run_probability):
        keep[start : start + int(rng.integers(2, 5))] = False
    return xs[keep]


def _add_orchard_line(
    parts: _Parts, world_ground: World, preset: FieldPreset, y: float, rng: np.random.Generator
) -> None:
    xs = _plant_positions(preset, world_ground.row_length_m, rng)
    vigour = 1 + rng.uniform(-preset.canopy_jitter, preset.canopy_jitter) / 2
    for x in xs:
        jitter = 1 + rng.uniform(-preset.canopy_jitter, preset.canopy_jitter, 3)
        a, b, c = (
            preset.canopy_along_m * vigour * jitter[0],
            preset.canopy_across_m * vigour * jitter[1],
            preset.canopy_half_height_m * vigour * jitter[2],
        )
        cx, cy = x + rng.normal(0, 0.05), y + rng.normal(0, 0.08)
        ground = float(world_ground.ground_height(cx, cy))
        cz = ground + preset.canopy_centre_m * (1 + rng.uniform(-0.1, 0.1))
        parts.ellipsoids.append((cx, cy, cz, a, b, c))
        parts.ellipsoid_extinction.append(
            preset.foliage_extinction_per_m * (1 + rng.uniform(-0.3, 0.3))
        )
        parts.ellipsoid_material.append(FOLIAGE)
        radius = preset.trunk_radius_m * (1 + rng.uniform(-0.25, 0.25))
        parts.cylinders.append((cx, cy, radius, ground - 0.1, cz - 0.3 * c))
        parts.cylinder_material.append(TRUNK)


def _add_tunnel_line(
    parts: _Parts, world_ground: World, preset: FieldPreset, y: float, rng: np.random.Generator
) -> None:
    length = world_ground.row_length_m
    ground = float(world_ground.ground_height(length / 2, y))
    top = ground + preset.trunk_height_m
    # Table top (gutter) the plants sit on, legs under it, plants as small porous blobs above.
    # Split into 4 m pieces: short boxes keep the LiDAR's angular culling effective.
    for x0 in np.arange(0.2, length - 0.2, 4.0):
        parts.boxes.append((x0, min(x0 + 4.0, length - 0.2), y - 0.2, y + 0.2, top - 0.05, top))
        parts.box_material.append(METAL)
    for x in np.arange(0.4, length - 0.2, 2.4):
        for side in (-0.18, 0.18):
            parts.cylinders.append((x, y + side, preset.trunk_radius_m, ground - 0.1, top))
            parts.cylinder_material.append(METAL)
    for x in _plant_positions(preset, length, rng):
        jitter = 1 + rng.uniform(-preset.canopy_jitter, preset.canopy_jitter, 3)
        a = preset.canopy_along_m * jitter[0]
        b = preset.canopy_across_m * jitter[1]
        c = preset.canopy_half_height_m * jitter[2]
        parts.ellipsoids.append((x, y + rng.normal(0, 0.03), top + c * 0.6, a, b, c))
        parts.ellipsoid_extinction.append(preset.foliage_extinction_per_m)
        parts.ellipsoid_material.append(FOLIAGE)
    # Hoop legs of the multi-span tunnel stand on the line between two spans.
    for x in np.arange(0.0, length + 0.1, preset.hoop_spacing_m):
        parts.cylinders.append((x, y + 0.45, 0.035, ground - 0.1, ground + preset.tunnel_height_m))
        parts.cylinder_material.append(METAL)


def _add_headland(
    parts: _Parts,
    world_ground: World,
    side: int,
    boundary: str,
    y_range: tuple[float, float],
    rng: np.random.Generator,
) -> None:
    """Landmarks that make each headland distinctive: a windbreak or fence, sheds, trees, poles."""
    length, depth = world_ground.row_length_m, world_ground.headland_m
    edge = -depth - 3.0 if side < 0 else length + depth + 3.0
    y0, y1 = y_range[0] - 6.0, y_range[1] + 6.0
    if boundary == "windbreak":  # a line of tall, narrow trees (poplar/alder windbreak)
        for y in np.arange(y0, y1, 1.8):
            if rng.random() < 0.2:
                continue
            a, b, c = rng.uniform(0.9, 1.4), rng.uniform(0.9, 1.4), rng.uniform(2.5, 4.0)
            z = float(world_ground.ground_height(edge, y))
            parts.ellipsoids.append((edge + rng.normal(0, 0.2), y, z + 1.0 + c, a, b, c))
            parts.ellipsoid_extinction.append(1.5)
            parts.ellipsoid_material.append(FOLIAGE)
    else:
        for y in np.arange(y0, y1, 3.0):
            z = float(world_ground.ground_height(edge, y))
            parts.cylinders.append((edge, y, 0.06, z - 0.1, z + 1.3))
            parts.cylinder_material.append(WOOD)
        z = float(world_ground.ground_height(edge, (y0 + y1) / 2))
        for y_start in np.arange(y0, y1, 5.0):  # the fence rail, in short pieces
            y_end = min(y_start + 5.0, y1)
            parts.boxes.append((edge - 0.02, edge + 0.02, y_start, y_end, z + 1.0, z + 1.1))
            parts.box_material.append(WOOD)
    for _ in range(int(rng.integers(2, 6))):  # sheds, containers, parked machinery
        sx, sy, sz = rng.uniform(2.0, 6.0), rng.uniform(2.0, 5.0), rng.uniform(1.5, 3.5)
        x = edge - side * rng.uniform(1.5, 2.5) + (0 if side > 0 else -sx)
        x = min(x, edge - 1.0) if side < 0 else max(x, edge + 1.0)
        y = rng.uniform(y0, y1 - sy)
        z = float(world_ground.ground_height(x, y))
        parts.boxes.append((x, x + sx, y, y + sy, z - 0.1, z + sz))
        parts.box_material.append(WOOD if rng.random() < 0.5 else METAL)
    for _ in range(int(rng.integers(2, 5))):  # free-standing trees at the field edge
        x = edge + side * rng.uniform(3.0, 10.0)
        y = rng.uniform(y0, y1)
        size = rng.uniform(1.5, 3.0)
        z = float(world_ground.ground_height(x, y))
        parts.ellipsoids.append((x, y, z + size + 1.0, size, size, size * 1.2))
        parts.ellipsoid_extinction.append(1.0)
        parts.ellipsoid_material.append(FOLIAGE)
        parts.cylinders.append((x, y, 0.2, z - 0.1, z + 1.5))
        parts.cylinder_material.append(TRUNK)
    for _ in range(int(rng.integers(4, 10))):  # posts, irrigation risers, lamp poles
        x = rng.uniform(-depth, 0) if side < 0 else rng.uniform(length, length + depth)
        outside = rng.random() < 0.5
        y = y_range[0] - rng.uniform(2.0, 5.0) if outside else y_range[1] + rng.uniform(2.0, 5.0)
        z = float(world_ground.ground_height(x, y))
        parts.cylinders.append((x, y, rng.uniform(0.05, 0.15), z - 0.1, z + rng.uniform(1.5, 4.0)))
        parts.cylinder_material.append(METAL)


def _array(rows: list[tuple[float, ...]], width: int) -> FloatArray:
    return np.asarray(rows, dtype=np.float64).reshape(-1, width)


def build_world(preset: FieldPreset, rows: int, rng: np.random.Generator) -> World:
    """Build a field with ``rows`` driven corridors (``rows + 1`` plant lines plus outer lines).

    Args:
        preset: nominal field parameters.
        rows: number of driven corridors, >= 1.
        rng: the seeded generator (all randomness comes from it).

    Returns:
        The world.
    """
    if rows < 1:
        raise ValueError(f"rows must be >= 1, got {rows}")
    jitter = preset.spacing_jitter
    length = preset.row_length_m * (1 + rng.uniform(-jitter, jitter))
    num_lines = rows + 1 + 2 * preset.outer_lines
    gaps = preset.row_spacing_m * (1 + rng.uniform(-jitter, jitter, num_lines - 1))
    lines = np.concatenate([[0.0], np.cumsum(gaps)])
    lines -= lines[preset.outer_lines]
    edges = lines[preset.outer_lines : preset.outer_lines + rows + 1]
    base = World(
        preset=preset,
        row_length_m=float(length),
        headland_m=float(preset.headland_m * (1 + rng.uniform(-jitter, jitter))),
        corridor_y=(edges[:-1] + edges[1:]) / 2,
        corridor_edges=edges,
        cylinders=_array([], 5),
        cylinder_material=np.zeros(0, dtype=np.int64),
        ellipsoids=_array([], 6),
        ellipsoid_extinction=np.zeros(0),
        ellipsoid_material=np.zeros(0, dtype=np.int64),
        boxes=_array([], 6),
        box_material=np.zeros(0, dtype=np.int64),
        shells=_array([], 6),
        shell_hit_probability=np.zeros(0),
        ground_waves=_ground_waves(preset, rng),
    )
    parts = _Parts()
    add_line = _add_orchard_line if preset.kind == "orchard" else _add_tunnel_line
    for y in lines:
        add_line(parts, base, preset, float(y), rng)
    if preset.kind == "tunnel":
        for y_left, y_right in pairwise(lines):
            half_width = (y_right - y_left) / 2
            parts.shells.append(
                (
                    -0.3,
                    length + 0.3,
                    (y_left + y_right) / 2 + 0.45,
                    0.0,
                    half_width,
                    preset.tunnel_height_m,
                )
            )
            parts.shell_hit_probability.append(preset.plastic_hit_probability)
    boundaries = ("windbreak", "fence") if rng.random() < 0.5 else ("fence", "windbreak")
    y_range = (float(lines[0]), float(lines[-1]))
    for side, boundary in zip((-1, 1), boundaries, strict=True):
        _add_headland(parts, base, side, boundary, y_range, rng)
    return World(
        preset=preset,
        row_length_m=base.row_length_m,
        headland_m=base.headland_m,
        corridor_y=base.corridor_y,
        corridor_edges=base.corridor_edges,
        cylinders=_array(parts.cylinders, 5),
        cylinder_material=np.asarray(parts.cylinder_material, dtype=np.int64),
        ellipsoids=_array(parts.ellipsoids, 6),
        ellipsoid_extinction=np.asarray(parts.ellipsoid_extinction, dtype=np.float64),
        ellipsoid_material=np.asarray(parts.ellipsoid_material, dtype=np.int64),
        boxes=_array(parts.boxes, 6),
        box_material=np.asarray(parts.box_material, dtype=np.int64),
        shells=_array(parts.shells, 6),
        shell_hit_probability=np.asarray(parts.shell_hit_probability, dtype=np.float64),
        ground_waves=base.ground_waves,
    )
