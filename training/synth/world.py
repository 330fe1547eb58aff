"""A synthetic field of parallel plant rows, described by simple ray-traceable primitives.

Rows run along +x from ``x = 0`` to ``x = row_length_m``; headlands lie beyond both ends. The driven
corridors lie between consecutive plant lines. Everything is jittered per seed (line and plant
spacing, canopy size, missing plants, headland landmarks) so rows look alike but not identical,
which is exactly what makes horticultural place recognition ambiguous.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from itertools import pairwise

import numpy as np
import numpy.typing as npt
from pnpgap.training.synth.presets import FieldPreset

__all__ = ["MATERIALS", "World", "build_world"]

#: Material ids used by the primitives; the LiDAR model maps them to intensities.
MATERIALS = ("ground", "trunk", "foliage", "plastic", "metal", "wood", "cloth")
GROUND, TRUNK, FOLIAGE, PLASTIC, METAL, WOOD, CLOTH = range(len(MATERIALS))
#: Leaf-off canopies: the wood left stops beams at this fraction of the leaf-on extinction.
LEAF_OFF_EXTINCTION = 0.15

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
        wires: (V, 6) thin cylinders along x ``x0, x1, y, z0 (at x0), z1 (at x1), radius``.
        wire_material: (V,) material ids.
        wire_hit_probability: chance that a beam crossing a wire returns from it.
        slope: (2,) ``dz/dx, dz/dy`` of the terrain plane under the undulation.
        shell_slope: (S,) ``dz/dx`` of each tunnel shell's axis (empty: level shells).
        roughness_m: height scale of grass tufts and clods on the ground.
        cylinder_window: (M, 2) or empty: the part of the sequence (fractions 0-1 of its scans)
            in which each cylinder is there; people and vehicles come and go between revisits.
        box_window: (K, 2) or empty: the same for the boxes.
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
    wires: FloatArray = field(default_factory=lambda: np.zeros((0, 6)))
    wire_material: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    wire_hit_probability: float = 0.6
    slope: FloatArray = field(default_factory=lambda: np.zeros(2))
    shell_slope: FloatArray = field(default_factory=lambda: np.zeros(0))
    roughness_m: float = 0.0
    cylinder_window: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))
    box_window: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))

    def at_time(self, fraction: float | None) -> World:
        """The world as it stands ``fraction`` (0-1) through the sequence: objects outside their
        window removed. ``None``, or a world without windows, gives the world itself."""
        if fraction is None or (len(self.cylinder_window) == 0 and len(self.box_window) == 0):
            return self

        def present(window: FloatArray, count: int) -> npt.NDArray[np.bool_]:
            if len(window) == 0:
                return np.ones(count, dtype=bool)
            return (window[:, 0] <= fraction) & (fraction <= window[:, 1])

        cyl = present(self.cylinder_window, len(self.cylinders))
        box = present(self.box_window, len(self.boxes))
        if cyl.all() and box.all():
            return self
        return replace(
            self,
            cylinders=self.cylinders[cyl],
            cylinder_material=self.cylinder_material[cyl],
            boxes=self.boxes[box],
            box_material=self.box_material[box],
            cylinder_window=np.zeros((0, 2)),
            box_window=np.zeros((0, 2)),
        )

    @property
    def num_rows(self) -> int:
        """Number of driven corridors (one segment each)."""
        return len(self.corridor_y)

    def undulation(self, x: npt.ArrayLike, y: npt.ArrayLike) -> FloatArray:
        """The waves part of the ground: long, low sine waves (gradient < 1.5 %)."""
        xs, ys = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        z = np.zeros(np.broadcast(xs, ys).shape)
        for amplitude, kx, ky, phase in self.ground_waves:
            z = z + amplitude * np.sin(kx * xs + ky * ys + phase)
        return z

    def ground_height(self, x: npt.ArrayLike, y: npt.ArrayLike) -> FloatArray:
        """Ground z at (x, y): the sloped plane plus the undulation."""
        z = self.undulation(x, y)
        slope_x, slope_y = (float(v) for v in self.slope)
        if slope_x or slope_y:
            z = z + slope_x * np.asarray(x, dtype=np.float64) + slope_y * np.asarray(y)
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
        self.shell_slope: list[float] = []
        self.wires: list[tuple[float, ...]] = []
        self.wire_material: list[int] = []
        self.cylinder_windows: dict[int, tuple[float, float]] = {}
        self.box_windows: dict[int, tuple[float, float]] = {}

    def cylinder(
        self, row: tuple[float, ...], material: int, window: tuple[float, float] | None = None
    ) -> None:
        if window is not None:
            self.cylinder_windows[len(self.cylinders)] = window
        self.cylinders.append(row)
        self.cylinder_material.append(material)

    def box(
        self, row: tuple[float, ...], material: int, window: tuple[float, float] | None = None
    ) -> None:
        if window is not None:
            self.box_windows[len(self.boxes)] = window
        self.boxes.append(row)
        self.box_material.append(material)

    @staticmethod
    def windows(found: dict[int, tuple[float, float]], count: int) -> FloatArray:
        """(count, 2) windows, always-there rows [0, 1]; empty when nothing comes and goes."""
        if not found:
            return np.zeros((0, 2))
        window = np.tile([0.0, 1.0], (count, 1))
        for index, (start, stop) in found.items():
            window[index] = (start, stop)
        return window

    def ellipsoid(self, row: tuple[float, ...], extinction: float, material: int) -> None:
        self.ellipsoids.append(row)
        self.ellipsoid_extinction.append(extinction)
        self.ellipsoid_material.append(material)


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
    leaf = LEAF_OFF_EXTINCTION if preset.leaf_off else 1.0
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
        extinction = preset.foliage_extinction_per_m * (1 + rng.uniform(-0.3, 0.3))
        parts.ellipsoid_extinction.append(extinction * leaf if preset.leaf_off else extinction)
        parts.ellipsoid_material.append(TRUNK if preset.leaf_off else FOLIAGE)
        radius = preset.trunk_radius_m * (1 + rng.uniform(-0.25, 0.25))
        parts.cylinders.append((cx, cy, radius, ground - 0.1, cz - 0.3 * c))
        parts.cylinder_material.append(TRUNK)


def _add_tunnel_line(
    parts: _Parts, world_ground: World, preset: FieldPreset, y: float, rng: np.random.Generator
) -> None:
    length = world_ground.row_length_m
    ground = float(world_ground.ground_height(length / 2, y))
    sloped = bool(np.any(world_ground.slope != 0))

    def local(x: float) -> float:  # level fields keep one height per line
        return float(world_ground.ground_height(x, y)) if sloped else ground

    height = preset.trunk_height_m
    # Table top (gutter) the plants sit on, legs under it, plants as small porous blobs above.
    # Split into 4 m pieces: short boxes keep the LiDAR's angular culling effective.
    for x0 in np.arange(0.2, length - 0.2, 4.0):
        x1 = min(x0 + 4.0, length - 0.2)
        top = local((x0 + x1) / 2) + height
        parts.boxes.append((x0, x1, y - 0.2, y + 0.2, top - 0.05, top))
        parts.box_material.append(METAL)
    for x in np.arange(0.4, length - 0.2, 2.4):
        for side in (-0.18, 0.18):
            z = local(x)
            parts.cylinders.append((x, y + side, preset.trunk_radius_m, z - 0.1, z + height))
            parts.cylinder_material.append(METAL)
    for x in _plant_positions(preset, length, rng):
        jitter = 1 + rng.uniform(-preset.canopy_jitter, preset.canopy_jitter, 3)
        a = preset.canopy_along_m * jitter[0]
        b = preset.canopy_across_m * jitter[1]
        c = preset.canopy_half_height_m * jitter[2]
        top = local(x) + height
        parts.ellipsoids.append((x, y + rng.normal(0, 0.03), top + c * 0.6, a, b, c))
        parts.ellipsoid_extinction.append(preset.foliage_extinction_per_m)
        parts.ellipsoid_material.append(FOLIAGE)
    if preset.covered:
        _add_hoops(parts, length, preset, y + 0.45, local)


def _add_hoops(
    parts: _Parts, length: float, preset: FieldPreset, y: float, local: Callable[[float], float]
) -> None:
    """Hoop legs of a multi-span tunnel, on the line between two spans."""
    for x in np.arange(0.0, length + 0.1, preset.hoop_spacing_m):
        z = local(x)
        parts.cylinder((x, y, 0.035, z - 0.1, z + preset.tunnel_height_m), METAL)


def _add_bed_line(
    parts: _Parts, world_ground: World, preset: FieldPreset, y: float, rng: np.random.Generator
) -> None:
    """A raised ground bed under plastic mulch; its two plant rows merge into one bumpy band
    (one porous blob per ``plant_spacing_m`` spanning both rows keeps the ray count down)."""
    length = world_ground.row_length_m

    def local(x: float) -> float:
        return float(world_ground.ground_height(x, y))

    height = preset.trunk_height_m
    for x0 in np.arange(0.2, length - 0.2, 2.0):  # low and wide: short pieces cull well
        x1 = min(x0 + 2.0, length - 0.2)
        z = local((x0 + x1) / 2)
        parts.box((x0, x1, y - 0.45, y + 0.45, z - 0.1, z + height), PLASTIC)
    for x in _plant_positions(preset, length, rng):
        jitter = 1 + rng.uniform(-preset.canopy_jitter, preset.canopy_jitter, 3)
        a = preset.canopy_along_m * jitter[0]
        b = preset.canopy_across_m * jitter[1]
        c = preset.canopy_half_height_m * jitter[2]
        z = local(x) + height
        row = (x, y + rng.normal(0, 0.03), z + c * 0.6, a, b, c)
        parts.ellipsoid(row, preset.foliage_extinction_per_m, FOLIAGE)


def _add_trellis(
    parts: _Parts, world_ground: World, preset: FieldPreset, y: float, rng: np.random.Generator
) -> None:
    """Posts along a plant line and the wires strung between them (sloped with the ground)."""
    length = world_ground.row_length_m
    count = max(2, round(length / preset.post_spacing_m) + 1)
    xs = np.linspace(0.0, length, count)
    xs[1:-1] += rng.normal(0, 0.1, count - 2)
    for x in xs:
        z = float(world_ground.ground_height(x, y))
        radius = preset.post_radius_m * (1 + rng.uniform(-0.15, 0.15))
        top = z + preset.post_height_m * (1 + rng.uniform(-0.04, 0.04))
        parts.cylinder((x, y, radius, z - 0.1, top), WOOD)
    # Wires in pieces of ~1 m: short pieces keep the LiDAR's angular culling tight.
    pieces = np.unique(np.concatenate([xs, np.arange(0.0, length, 1.0)]))
    for x0, x1 in pairwise(pieces):
        z0 = float(world_ground.ground_height(x0, y))
        z1 = float(world_ground.ground_height(x1, y))
        for height in preset.wire_heights_m:
            parts.wires.append((x0, x1, y, z0 + height, z1 + height, preset.wire_radius_m))
            parts.wire_material.append(METAL)


def _visit(rng: np.random.Generator, probability: float) -> tuple[float, float] | None:
    """A window of the sequence in which a person or vehicle is there (None: all along)."""
    if rng.random() >= probability:
        return None
    start = float(rng.uniform(0.0, 0.8))
    return start, min(1.0, start + float(rng.uniform(0.15, 0.5)))


def _add_person(
    parts: _Parts, x: float, y: float, z: float, window: tuple[float, float] | None
) -> None:
    parts.cylinder((x, y, 0.2, z - 0.1, z + 1.45), CLOTH, window)
    parts.cylinder((x, y, 0.11, z + 1.45, z + 1.75), CLOTH, window)


def _add_bin_stack(parts: _Parts, x: float, y: float, z: float, levels: int) -> None:
    """Wooden fruit bins (1.2 x 1.0 x 0.75 m), stacked."""
    for level in range(levels):
        bottom = z + 0.75 * level
        parts.box(
            (
                x - 0.6,
                x + 0.6,
                y - 0.5,
                y + 0.5,
                bottom - (0.1 if level == 0 else 0),
                bottom + 0.75,
            ),
            WOOD,
        )


def _add_vehicle(
    parts: _Parts,
    x: float,
    y: float,
    z: float,
    scale: float,
    along_y: bool,
    window: tuple[float, float] | None,
) -> None:
    """A tractor-like vehicle from boxes: body, cabin and four wheels (``scale`` 0.6 = a quad)."""

    def put(dx0: float, dx1: float, dy0: float, dy1: float, z0: float, z1: float) -> None:
        if along_y:
            dx0, dx1, dy0, dy1 = dy0, dy1, dx0, dx1
        parts.box(
            (
                x + scale * dx0,
                x + scale * dx1,
                y + scale * dy0,
                y + scale * dy1,
                z + scale * z0,
                z + scale * z1,
            ),
            METAL,
            window,
        )

    put(-1.5, 1.5, -0.6, 0.6, 0.5, 1.5)
    put(-1.3, 0.0, -0.65, 0.65, 1.5, 2.7)
    for wx in (-0.9, 0.9):
        for wy in (-0.85, 0.65):
            put(wx - 0.55, wx + 0.55, wy, wy + 0.2, -0.1, 1.1)


def _add_clutter(
    parts: _Parts,
    world_ground: World,
    preset: FieldPreset,
    lines: FloatArray,
    rng: np.random.Generator,
) -> None:
    """Bins, people and vehicles in the headlands and beside the plant lines of wide corridors."""
    length, depth = world_ground.row_length_m, world_ground.headland_m
    y_low, y_high = float(lines[0]), float(lines[-1])
    edges = world_ground.corridor_edges
    wide = float(np.min(np.diff(edges))) >= 3.2 if len(edges) > 1 else False

    def headland_spot(margin: float) -> tuple[float, float]:
        x = (
            rng.uniform(-depth + margin, -margin)
            if rng.random() < 0.5
            else rng.uniform(length + margin, length + depth - margin)
        )
        return float(x), float(rng.uniform(y_low, y_high))

    def row_spot() -> tuple[float, float]:
        edge = float(edges[int(rng.integers(len(edges)))])
        side = 1.0 if rng.random() < 0.5 else -1.0
        return float(rng.uniform(2.0, length - 2.0)), edge + side * rng.uniform(0.8, 1.0)

    for _ in range(preset.bins):
        x, y = row_spot() if wide and rng.random() < 0.4 else headland_spot(1.0)
        _add_bin_stack(
            parts, x, y, float(world_ground.ground_height(x, y)), int(rng.integers(1, 4))
        )
    for _ in range(preset.people):
        x, y = row_spot() if rng.random() < 0.6 else headland_spot(0.5)
        if not wide and 0 < x < length:  # in a narrow corridor, stand in the plant line gap
            y = float(edges[int(np.argmin(np.abs(edges - y)))]) + 0.5 * np.sign(rng.random() - 0.5)
        _add_person(parts, x, y, float(world_ground.ground_height(x, y)), _visit(rng, 0.7))
    for _ in range(preset.vehicles):
        x, y = headland_spot(3.0)
        _add_vehicle(
            parts,
            x,
            y,
            float(world_ground.ground_height(x, y)),
            float(rng.uniform(0.6, 1.0)),
            bool(rng.random() < 0.7),
            _visit(rng, 0.5),
        )


def _add_side_edges(
    parts: _Parts,
    world_ground: World,
    kind: str,
    y_range: tuple[float, float],
    rng: np.random.Generator,
) -> None:
    """A tree line or a row of buildings beyond the outer plant lines, on both long sides."""
    if kind == "none":
        return
    x_start = -world_ground.headland_m - 6.0
    x_end = world_ground.row_length_m + world_ground.headland_m + 6.0
    for side in (-1, 1):
        base_y = (y_range[0] if side < 0 else y_range[1]) + side * rng.uniform(5.0, 9.0)
        x = x_start + rng.uniform(0.0, 3.0)
        while x < x_end:
            if kind == "tree-line":
                a, c = rng.uniform(1.2, 2.2), rng.uniform(2.0, 4.0)
                y = base_y + side * rng.uniform(0.0, 1.5)
                z = float(world_ground.ground_height(x, y))
                parts.ellipsoid((x, y, z + 1.2 + c, a, a * rng.uniform(0.8, 1.2), c), 1.0, FOLIAGE)
                parts.cylinder((x, y, 0.2, z - 0.1, z + 1.5), TRUNK)
                x += rng.uniform(2.5, 4.5)
            else:
                size_x, size_y, size_z = (
                    rng.uniform(6.0, 18.0),
                    rng.uniform(5.0, 10.0),
                    rng.uniform(2.5, 7.0),
                )
                y0 = base_y if side > 0 else base_y - size_y
                z = float(world_ground.ground_height(x + size_x / 2, y0 + size_y / 2))
                parts.box(
                    (x, min(x + size_x, x_end), y0, y0 + size_y, z - 0.1, z + size_z),
                    WOOD if rng.random() < 0.4 else METAL,
                )
                x += size_x + rng.uniform(3.0, 15.0)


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
        rng: the seeded generator (all randomness comes from it). Trellis, terrain slope,
            clutter and field edges draw from a child spawned off it, so presets without them
            give the same fields as before those existed.

    Returns:
        The world.
    """
    if rows < 1:
        raise ValueError(f"rows must be >= 1, got {rows}")
    extra = rng.spawn(1)[0]
    jitter = preset.spacing_jitter
    length = preset.row_length_m * (1 + rng.uniform(-jitter, jitter))
    num_lines = rows + 1 + 2 * preset.outer_lines
    gaps = preset.row_spacing_m * (1 + rng.uniform(-jitter, jitter, num_lines - 1))
    lines = np.concatenate([[0.0], np.cumsum(gaps)])
    lines -= lines[preset.outer_lines]
    edges = lines[preset.outer_lines : preset.outer_lines + rows + 1]
    slope = np.zeros(2)
    if preset.slope_pct > 0:
        # Rows mostly run along the contour or down the slope; the angle is drawn per seed.
        angle = extra.uniform(0, 2 * np.pi)
        slope = preset.slope_pct / 100 * np.array([np.cos(angle), np.sin(angle)])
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
        slope=slope,
        roughness_m=preset.ground_roughness_m,
    )
    parts = _Parts()
    add_line = {"orchard": _add_orchard_line, "tunnel": _add_tunnel_line, "beds": _add_bed_line}
    for y in lines:
        add_line[preset.kind](parts, base, preset, float(y), rng)
        if preset.post_spacing_m > 0:
            _add_trellis(parts, base, preset, float(y), extra)
    if preset.covered:
        span = preset.lines_per_span
        leg = 0.45 if preset.kind == "tunnel" else 0.55
        legs = lines[::span] + leg
        if (len(lines) - 1) % span:  # the last span may hold fewer lines; cover them all
            legs = np.append(legs, lines[-1] + leg)
        if preset.kind == "beds":
            for y in legs:
                _add_hoops(
                    parts,
                    base.row_length_m,
                    preset,
                    float(y),
                    lambda x, y=y: float(base.ground_height(x, y)),
                )
        for y_left, y_right in pairwise(legs if span > 1 else lines):
            half_width = (y_right - y_left) / 2
            centre = (y_left + y_right) / 2 + (0.45 if span == 1 else 0.0)
            parts.shells.append(
                (
                    -0.3,
                    length + 0.3,
                    centre,
                    float(slope[1] * centre) + 0.0,  # + 0.0: no negative zero
                    half_width,
                    preset.tunnel_height_m,
                )
            )
            parts.shell_hit_probability.append(preset.plastic_hit_probability)
            parts.shell_slope.append(float(slope[0]))
    boundaries = ("windbreak", "fence") if rng.random() < 0.5 else ("fence", "windbreak")
    y_range = (float(lines[0]), float(lines[-1]))
    for side, boundary in zip((-1, 1), boundaries, strict=True):
        _add_headland(parts, base, side, boundary, y_range, rng)
    _add_clutter(parts, base, preset, lines, extra)
    _add_side_edges(parts, base, preset.edges, y_range, extra)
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
        wires=_array(parts.wires, 6),
        wire_material=np.asarray(parts.wire_material, dtype=np.int64),
        slope=base.slope,
        shell_slope=np.asarray(parts.shell_slope, dtype=np.float64),
        roughness_m=base.roughness_m,
        cylinder_window=_Parts.windows(parts.cylinder_windows, len(parts.cylinders)),
        box_window=_Parts.windows(parts.box_windows, len(parts.boxes)),
    )
