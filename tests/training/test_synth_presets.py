"""Geometry of every synthetic preset, sensor and route: what each promises is in the data."""

from __future__ import annotations

import hashlib
from dataclasses import replace
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest
from pnpgap.training.synth import (
    PRESETS,
    ROUTES,
    SENSORS,
    LidarModel,
    SynthConfig,
    SynthError,
    World,
    build_world,
    generate_sequence,
    plan_field,
    simulate_scan,
)
from pnpgap.training.synth.lidar import rosette_directions
from pnpgap.training.synth.trajectory import plan_trajectory
from pnpgap.training.synth.world import CLOTH, FOLIAGE, METAL, PLASTIC, TRUNK, WOOD

SPINNING = [name for name, spec in SENSORS.items() if spec.model.pattern == "spinning"]


def _room(slope: tuple[float, float] = (0.0, 0.0), wires: npt.ArrayLike | None = None) -> World:
    """A flat (or sloped) floor inside four tall walls 15 m away: every beam returns."""
    preset = PRESETS["orchard"]
    walls = np.array(
        [
            [15.0, 16.0, -16.0, 16.0, -40.0, 40.0],
            [-16.0, -15.0, -16.0, 16.0, -40.0, 40.0],
            [-15.0, 15.0, 15.0, 16.0, -40.0, 40.0],
            [-15.0, 15.0, -16.0, -15.0, -40.0, 40.0],
        ]
    )
    wire_rows = np.zeros((0, 6)) if wires is None else np.asarray(wires, dtype=np.float64)
    return World(
        preset=preset,
        row_length_m=10.0,
        headland_m=5.0,
        corridor_y=np.array([0.0]),
        corridor_edges=np.array([-2.0, 2.0]),
        cylinders=np.zeros((0, 5)),
        cylinder_material=np.zeros(0, dtype=np.int64),
        ellipsoids=np.zeros((0, 6)),
        ellipsoid_extinction=np.zeros(0),
        ellipsoid_material=np.zeros(0, dtype=np.int64),
        boxes=walls,
        box_material=np.full(4, WOOD),
        shells=np.zeros((0, 6)),
        shell_hit_probability=np.zeros(0),
        ground_waves=np.zeros((0, 4)),
        wires=wire_rows,
        wire_material=np.full(len(wire_rows), METAL),
        wire_hit_probability=1.0,
        slope=np.asarray(slope, dtype=np.float64),
    )


@pytest.mark.parametrize("sensor", SPINNING)
def test_spinning_sensor_has_one_ring_per_beam(sensor: str) -> None:
    model = replace(SENSORS[sensor].lidar(90), dropout=0.0, range_noise_m=0.0)
    points = simulate_scan(_room(), 0.0, 0.0, 0.0, model, np.random.default_rng(0))
    elevation = np.degrees(np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1])))
    ordered = np.sort(elevation)
    rings = 1 + int((np.diff(ordered) > 0.1).sum())  # beams lie >= 0.33 deg apart
    assert rings == SENSORS[sensor].num_beams == len(set(model.elevations_deg))
    spread = max(model.elevations_deg) - min(model.elevations_deg)
    assert abs((ordered[-1] - ordered[0]) - spread) < 0.05


def test_datasheet_vertical_fields_of_view() -> None:
    fov = {
        name: max(s.model.elevations_deg) - min(s.model.elevations_deg)
        for name, s in SENSORS.items()
    }
    assert fov["vlp-16"] == pytest.approx(30.0)
    assert fov["vlp-32c"] == pytest.approx(40.0)
    assert fov["hdl-64e"] == pytest.approx(26.33, abs=0.01)
    assert fov["os1-128"] == pytest.approx(45.0)
    assert fov["os0-128"] == pytest.approx(90.0)
    assert [SENSORS[n].num_beams for n in SPINNING] == [16, 32, 64, 128, 128]


def test_solid_state_rosette_fills_its_cone_and_never_repeats() -> None:
    model = SENSORS["livox-mid70"].model
    first, second = rosette_directions(model, 0), rosette_directions(model, 1)
    off_axis = np.degrees(np.arccos(np.clip(first[:, 0], -1, 1)))
    assert off_axis.max() <= model.fov_deg / 2 + 1e-6
    assert off_axis.max() > 0.97 * model.fov_deg / 2
    assert np.quantile(off_axis, 0.5) > 0.2 * model.fov_deg / 2  # not all at the centre
    assert len(first) == model.points_per_scan
    assert not np.allclose(first, second)  # the next frame samples other directions
    quadrants = {(bool(a > 0), bool(b > 0)) for a, b in first[:, 1:]}
    assert len(quadrants) == 4
    room_model = replace(model, dropout=0.0)
    points = simulate_scan(_room(), 0.0, 0.0, 0.0, room_model, np.random.default_rng(0))
    seen = np.degrees(np.arccos(points[:, 0] / np.linalg.norm(points[:, :3], axis=1)))
    assert len(points) > 0.95 * model.points_per_scan and seen.max() <= 35.3
    assert (points[:, 0] > 0).all()


@pytest.mark.parametrize("name", list(PRESETS))
def test_row_spacing_measured_from_the_world(name: str) -> None:
    preset = PRESETS[name]
    world = build_world(preset, 3, np.random.default_rng(4))
    plants = world.ellipsoids[np.isin(world.ellipsoid_material, (FOLIAGE, TRUNK))]
    reach = preset.outer_lines * preset.row_spacing_m * 1.15 + 0.5  # not the edge tree lines
    edges = world.corridor_edges
    plants = plants[(plants[:, 0] > 0) & (plants[:, 0] < world.row_length_m)]
    plants = plants[(plants[:, 1] > edges[0] - reach) & (plants[:, 1] < edges[-1] + reach)]
    ys = np.sort(plants[:, 1])
    breaks = np.flatnonzero(np.diff(ys) > 0.4 * preset.row_spacing_m)
    lines = [part.mean() for part in np.split(ys, breaks + 1)]
    assert len(lines) == 3 + 1 + 2 * preset.outer_lines
    spacing = float(np.median(np.diff(lines)))
    assert abs(spacing / preset.row_spacing_m - 1) < preset.spacing_jitter + 0.03


def test_vineyard_has_posts_and_wires_at_trellis_heights() -> None:
    preset = PRESETS["vineyard"]
    world = build_world(preset, 2, np.random.default_rng(1))
    assert len(world.wires) > 100
    x0, x1, y, z0, z1, _ = world.wires.T
    height = (z0 + z1) / 2 - world.ground_height((x0 + x1) / 2, y)
    assert set(np.round(height, 2)) == set(preset.wire_heights_m)
    posts = world.cylinders[world.cylinder_material == WOOD]
    line = posts[np.abs(posts[:, 1] - world.corridor_edges[0]) < 0.05]
    gap = np.median(np.diff(np.sort(line[:, 0])))
    assert abs(gap - preset.post_spacing_m) < 0.5
    assert (line[:, 4] - line[:, 3] > preset.post_height_m * 0.9).all()


def test_beams_return_from_a_wire() -> None:
    world = _room(wires=[[-10.0, 10.0, 2.0, 1.2, 1.2, 0.01]])
    model = replace(SENSORS["vlp-32c"].model, dropout=0.0, range_noise_m=0.0)
    points = simulate_scan(world, 0.0, 0.0, 0.0, model, np.random.default_rng(0))
    on_wire = (np.abs(points[:, 1] - 2.0) < 0.02) & (np.abs(points[:, 2] - 0.5) < 0.02)
    assert on_wire.sum() > 20  # 1.2 m wire, sensor at 0.7 m
    assert np.ptp(points[on_wire, 0]) > 10


def test_missing_tree_fraction() -> None:
    full = replace(PRESETS["orchard"], missing_probability=0.0, gap_run_probability=0.0)
    gappy = replace(full, missing_probability=0.3)
    # The keep draws are the same whatever the probability: the counts compare like for like.
    count = [
        (build_world(p, 4, np.random.default_rng(9)).ellipsoid_material == FOLIAGE).sum()
        for p in (full, gappy)
    ]
    assert abs(count[1] / count[0] - 0.7) < 0.05


def test_people_and_vehicles_come_and_go_between_revisits() -> None:
    world = build_world(PRESETS["citrus-hedgerow"], 3, np.random.default_rng(2))
    assert len(world.cylinder_window) == len(world.cylinders)
    assert len(world.box_window) == len(world.boxes)
    people = world.cylinder_material == CLOTH
    assert people.sum() == 2 * PRESETS["citrus-hedgerow"].people  # body and head each
    coming = people & (world.cylinder_window[:, 0] > 0)
    assert coming.any()
    start, stop = world.cylinder_window[np.flatnonzero(coming)[0]]
    before, during = world.at_time(start / 2), world.at_time((start + stop) / 2)
    assert (during.cylinder_material == CLOTH).sum() > (before.cylinder_material == CLOTH).sum()
    trunks = (world.cylinder_material == TRUNK).sum()
    assert (before.cylinder_material == TRUNK).sum() == trunks  # the field itself stays
    assert world.at_time(None) is world
    assert build_world(PRESETS["orchard"], 2, np.random.default_rng(0)).cylinder_window.size == 0


def test_slope_is_in_the_terrain_and_the_robot_follows_it() -> None:
    world = build_world(PRESETS["vineyard"], 2, np.random.default_rng(3))
    assert np.hypot(*world.slope) == pytest.approx(0.06)
    dz = world.ground_height(30.0, 1.0) - world.ground_height(20.0, 1.0)
    dz -= world.undulation(30.0, 1.0) - world.undulation(20.0, 1.0)
    assert dz == pytest.approx(10 * world.slope[0])
    room = _room(slope=(0.1, 0.0))
    model = replace(SENSORS["vlp-16"].lidar(180), dropout=0.0, range_noise_m=0.0)
    ground: dict[str, npt.NDArray[np.float32]] = {}
    for label, pitch in (("level", 0.0), ("follows", -float(np.arctan(0.1)))):
        pts = simulate_scan(room, 0.0, 0.0, 0.0, model, np.random.default_rng(0), pitch=pitch)
        ground[label] = pts[np.abs(pts[:, :2]).max(axis=1) < 14.0]  # not the walls
    for label, expected in (("level", 0.1), ("follows", 0.0)):
        g = ground[label]
        fit = np.linalg.lstsq(np.c_[g[:, :2], np.ones(len(g))], g[:, 2], rcond=None)[0]
        assert fit[0] == pytest.approx(expected, abs=0.01), label
    setup = plan_field(SynthConfig(preset="vineyard", rows=2, revisits=1, seed=3))
    ahead = np.cos(setup.trajectory.yaw) * setup.world.slope[0]
    ahead += np.sin(setup.trajectory.yaw) * setup.world.slope[1]
    assert np.corrcoef(setup.trajectory.pitch, -ahead)[0, 1] > 0.8


def _corridor_runs(world: World, xy: npt.NDArray[np.float64]) -> list[tuple[int, int]]:
    """(corridor, direction) of each run of scans inside the rows."""
    inside = (xy[:, 0] > 2) & (xy[:, 0] < world.row_length_m - 2)
    corridor = np.abs(xy[:, 1, None] - world.corridor_y[None, :]).argmin(axis=1)
    step = np.gradient(xy[:, 0])
    runs: list[tuple[int, int]] = []
    for i in np.flatnonzero(inside):
        if abs(step[i]) < 0.05:
            continue
        run = (int(corridor[i]), int(np.sign(step[i])))
        if not runs or runs[-1] != run:
            runs.append(run)
    return runs


@pytest.mark.parametrize("route", list(ROUTES))
def test_routes_revisit_rows_in_the_reverse_direction(route: str) -> None:
    world = build_world(PRESETS["orchard"], 4, np.random.default_rng(0))
    trajectory = plan_trajectory(world, 3, 1.0, np.random.default_rng(5), route=route)
    runs = _corridor_runs(world, trajectory.xy)
    both_ways = {c for c, d in runs if (c, -d) in runs}
    assert len(both_ways) >= (4 if route in ("serpentine", "skip-row") else 1)
    visited = [c for c, _ in runs]
    jumps = np.abs(np.diff(visited))
    if ROUTES[route].skip_rows:
        assert (jumps == 2).any()
    else:
        assert jumps.max() <= 1
    motion = np.arctan2(*np.gradient(trajectory.xy, axis=0)[:, ::-1].T)
    facing = np.cos(motion - trajectory.yaw)
    moving = np.hypot(*np.gradient(trajectory.xy, axis=0).T) > 0.2
    reversing = (facing[moving] < -0.9).sum()
    if ROUTES[route].partial:
        assert reversing > 5  # backs out of a row, the sensor still facing into it
        speeds = np.hypot(*np.diff(trajectory.xy, axis=0).T)
        assert (speeds < 0.05).sum() > 3  # stops
    else:
        assert reversing == 0


def test_partial_route_skips_rows_on_later_passes() -> None:
    world = build_world(PRESETS["cherry"], 6, np.random.default_rng(1))
    full = plan_trajectory(world, 4, 0.5, np.random.default_rng(2), route="serpentine")
    part = plan_trajectory(world, 4, 0.5, np.random.default_rng(2), route="partial")
    assert part.length_m < 0.9 * full.length_m


def test_randomized_fields_are_seeded() -> None:
    config = SynthConfig(preset="apple-young", sensor="os1-128", rows=2, seed=5, randomize=True)
    first, again = plan_field(config), plan_field(config)
    other = plan_field(replace(config, seed=6))
    assert first.preset == again.preset and first.lidar == again.lidar
    assert first.route == again.route
    np.testing.assert_array_equal(first.world.ellipsoids, again.world.ellipsoids)
    np.testing.assert_array_equal(first.trajectory.xy, again.trajectory.xy)
    assert first.preset != other.preset and first.lidar != other.lidar
    assert first.preset.crop == PRESETS["apple-young"].crop  # the crop stays what was named
    assert first.lidar.elevations_deg == SENSORS["os1-128"].model.elevations_deg
    draws = [plan_field(replace(config, seed=s)) for s in range(12)]
    assert len({d.route for d in draws}) > 1
    assert len({d.preset.leaf_off for d in draws}) == 2
    assert len({d.preset.edges for d in draws}) > 1


def test_randomized_rosette_sequence_is_byte_identical(tmp_path: Path) -> None:
    config = SynthConfig(
        preset="strawberry-tabletop",
        sensor="livox-mid70",
        rows=1,
        revisits=2,
        seed=2,
        scans_per_meter=0.1,
        randomize=True,
    )
    digests = []
    for folder in ("a", "b"):
        root = tmp_path / folder / config.default_name
        generate_sequence(root, config)
        h = hashlib.sha256()
        for path in sorted(p for p in root.rglob("*") if p.is_file()):
            h.update(path.relative_to(root).as_posix().encode() + path.read_bytes())
        digests.append(h.hexdigest())
    assert digests[0] == digests[1]
    assert config.default_name == "strawberry-tabletop-s2-livox-mid70-r"


# Shapes and sums of the world arrays (cylinders, ellipsoids, boxes, shells), the path (xy, yaw),
# then the scan's point count and mean (x, y, z, intensity). Byte hashes broke between numpy
# releases (last-digit differences of float functions), so these compare with a tolerance.
ORIGINAL_FIELDS = {
    "orchard": (
        [(281, 7441.748424), (274, 9431.614629), (13, 230.747915), (0, 0.0), (121, 3299.41859),
         (121, 18.144202)],
        2565,
        (-0.22973, 0.52706, -0.22916, 0.21303),
    ),
    "cherry": (
        [(179, 6866.515838), (172, 5768.585409), (18, 2048.651544), (0, 0.0), (136, 4197.71807),
         (136, 39.910486)],
        2470,
        (1.20807, -0.51553, -0.19397, 0.2205),
    ),
    "strawberry-tunnel": (
        [(616, 17996.139109), (384, 12518.84542), (133, 7363.525765), (8, 466.815098),
         (130, 3615.397521), (130, 38.557005)],
        2509,
        (0.13611, -0.32895, -0.14479, 0.45526),
    ),
}  # fmt: skip


def test_original_presets_give_the_same_fields_as_before() -> None:
    """The original presets keep their fields and scans (values measured with numpy 2.4)."""
    for name, (arrays, count, mean) in ORIGINAL_FIELDS.items():
        world = build_world(PRESETS[name], 2, np.random.default_rng([7, 1]))
        path = plan_trajectory(world, 2, 0.5, np.random.default_rng([7, 2]))
        i = len(path) // 3
        points = simulate_scan(
            world,
            float(path.xy[i, 0]),
            float(path.xy[i, 1]),
            float(path.yaw[i]),
            LidarModel(azimuth_steps=90),
            np.random.default_rng([7, 4, i]),
            roll=float(path.roll[i]),
            pitch=float(path.pitch[i]),
        )
        got = (world.cylinders, world.ellipsoids, world.boxes, world.shells, path.xy, path.yaw)
        for array, (rows, total) in zip(got, arrays, strict=True):
            assert len(array) == rows, name
            assert float(np.asarray(array, np.float64).sum()) == pytest.approx(total, rel=1e-6)
        assert abs(len(points) - count) <= count // 100, name
        np.testing.assert_allclose(points.astype(np.float64).mean(axis=0), mean, atol=2e-3)


@pytest.mark.parametrize("name", list(PRESETS))
def test_every_preset_scans_plants_above_the_ground(name: str) -> None:
    world = build_world(PRESETS[name], 2, np.random.default_rng(0))
    model = SENSORS["vlp-16"].lidar(180)
    y = float(world.corridor_y[0])
    points = simulate_scan(world, world.row_length_m / 2, y, 0.0, model, np.random.default_rng(0))
    assert np.isfinite(points).all() and len(points) > 1000
    above = points[points[:, 2] > -0.3]  # sensor 0.7 m over the ground
    assert len(above) > 100
    if PRESETS[name].covered:
        assert (points[:, 2] > 1.0).sum() > 20  # the tunnel roof
    if name == "strawberry-beds":
        assert (world.box_material == PLASTIC).sum() > 20


def test_bad_names_raise_synth_error() -> None:
    with pytest.raises(SynthError, match=r"unknown sensor 'lidar-x'.*vlp-16"):
        SynthConfig(sensor="lidar-x")
    with pytest.raises(SynthError, match=r"unknown route 'zigzag'.*serpentine"):
        SynthConfig(route="zigzag")
    with pytest.raises(SynthError, match=r"slope_pct"):
        replace(PRESETS["orchard"], slope_pct=40.0)


def test_128_beam_scan_time_is_bounded() -> None:
    import time

    world = build_world(PRESETS["citrus-hedgerow"], 3, np.random.default_rng(0))
    model = SENSORS["os1-128"].model
    y = float(world.corridor_y[1])
    simulate_scan(world, 10.0, y, 0.0, model, np.random.default_rng(0))
    started = time.perf_counter()
    simulate_scan(world, 12.0, y, 0.0, model, np.random.default_rng(1))
    assert time.perf_counter() - started < 2.0  # ~0.2-0.4 s; loose for busy CI cores
