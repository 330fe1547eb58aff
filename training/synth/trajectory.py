"""A serpentine robot path through the field: up and down the corridors, turning in the headlands.

Each pass visits every corridor once; passes alternate the corridor order, so the robot drives each
corridor in both directions over the passes (a pass starting where the previous one ended makes a
U-turn in the headland back into the same corridor). Scans are taken at 10 Hz along a varying
speed of 0.5-1 m/s and thinned to about ``scans_per_meter`` scans per metre.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from pnpgap.training.synth.world import World

__all__ = ["Trajectory", "plan_trajectory"]

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Trajectory:
    """The kept scan poses.

    Attributes:
        xy: (M, 2) true positions of the sensor in the field frame (metres).
        yaw: (M,) heading in radians (0 = +x, along the rows).
        roll: (M,) sensor roll in radians (bumps; differs between revisits of a place).
        pitch: (M,) sensor pitch in radians.
        frame_index: (M,) index of each scan in the 10 Hz sensor stream.
        frame_step: how many 10 Hz frames separate kept scans.
        length_m: length of the whole path.
    """

    xy: FloatArray
    yaw: FloatArray
    roll: FloatArray
    pitch: FloatArray
    frame_index: npt.NDArray[np.int64]
    frame_step: int
    length_m: float

    def __len__(self) -> int:
        return len(self.xy)


def _chaikin(points: FloatArray, iterations: int) -> FloatArray:
    """Corner cutting: turns the polyline's corners into smooth curves, keeping the end points."""
    for _ in range(iterations):
        q = 0.75 * points[:-1] + 0.25 * points[1:]
        r = 0.25 * points[:-1] + 0.75 * points[1:]
        inner = np.stack([q, r], axis=1).reshape(-1, 2)
        points = np.concatenate([points[:1], inner, points[-1:]])
    return points


def _waypoints(world: World, revisits: int, rng: np.random.Generator) -> FloatArray:
    length, depth = world.row_length_m, world.headland_m
    spacing = float(np.min(np.diff(world.corridor_edges)))
    wobble = 0.06 * spacing
    rows = world.num_rows
    side = -1  # -1: the robot is in the west headland, +1: east
    points: list[tuple[float, float]] = [(-0.8 * depth, float(world.corridor_y[0]))]
    previous: int | None = None
    for visit in range(revisits):
        order = range(rows) if visit % 2 == 0 else range(rows - 1, -1, -1)
        for corridor in order:
            y = float(world.corridor_y[corridor])
            end = 0.0 if side < 0 else length
            lane = end + side * 0.5 * depth
            if previous is not None and previous != corridor:
                y_prev = float(world.corridor_y[previous])
                points += [(lane, y_prev), (lane, y)]
            elif previous == corridor:  # U-turn loop back into the same corridor
                half = 0.35 * spacing
                points += [
                    (end + side * 0.35 * depth, y - half),
                    (end + side * 0.8 * depth, y),
                    (end + side * 0.35 * depth, y + half),
                ]
            start, stop = (0.0, length) if side < 0 else (length, 0.0)
            count = max(2, int(length / 8.0) + 1)
            xs = np.linspace(start - side * 0.5, stop + side * 0.5, count)
            # A per-visit lateral offset (robots rarely drive the exact centre line twice)
            # plus a small wobble inside the visit.
            visit_offset = float(np.clip(rng.normal(0, 1.2 * wobble), -2 * wobble, 2 * wobble))
            offsets = visit_offset + np.clip(rng.normal(0, wobble / 2, count), -wobble, wobble)
            points += [(float(x), y + float(o)) for x, o in zip(xs, offsets, strict=True)]
            side, previous = -side, corridor
    last = float(world.corridor_y[previous if previous is not None else 0])
    points.append(((0.0 if side < 0 else length) + side * 0.6 * depth, last))
    return np.asarray(points, dtype=np.float64)


def plan_trajectory(
    world: World,
    revisits: int,
    scans_per_meter: float,
    rng: np.random.Generator,
    *,
    frame_rate_hz: float = 10.0,
    speed_range_mps: tuple[float, float] = (0.5, 1.0),
    tilt_std_deg: float = 0.7,
) -> Trajectory:
    """Plan the serpentine path and pick the scan poses.

    Args:
        world: the field.
        revisits: passes over the field; each corridor is driven this many times.
        scans_per_meter: target scan density along the path (the 10 Hz stream is thinned).
        rng: the seeded generator.
        frame_rate_hz: sensor rotation rate.
        speed_range_mps: robot speed range; the speed changes smoothly every few seconds.
        tilt_std_deg: standard deviation of the sensor's roll and pitch (clipped at 3 sigma).

    Returns:
        The kept poses.
    """
    if revisits < 1:
        raise ValueError(f"revisits must be >= 1, got {revisits}")
    if scans_per_meter <= 0:
        raise ValueError(f"scans_per_meter must be > 0, got {scans_per_meter}")
    low, high = speed_range_mps
    if not 0 < low <= high:
        raise ValueError(f"speed_range_mps must satisfy 0 < low <= high, got {speed_range_mps}")
    path = _chaikin(_waypoints(world, revisits, rng), iterations=4)
    step_lengths = np.hypot(*np.diff(path, axis=0).T)
    arc = np.concatenate([[0.0], np.cumsum(step_lengths)])
    total = float(arc[-1])

    mean_speed = (low + high) / 2
    duration_s = total / low + 10.0
    knots = rng.uniform(low, high, int(duration_s / 4.0) + 2)  # a new speed every 4 s
    times = np.arange(0.0, duration_s, 1.0 / frame_rate_hz)
    speed = np.interp(times, np.arange(len(knots)) * 4.0, knots)
    travelled = np.concatenate([[0.0], np.cumsum(speed[:-1] / frame_rate_hz)])
    frames = np.flatnonzero(travelled <= total)
    frame_step = max(1, round(frame_rate_hz / (mean_speed * scans_per_meter)))
    kept = frames[::frame_step]
    s = travelled[kept]
    xy = np.stack([np.interp(s, arc, path[:, 0]), np.interp(s, arc, path[:, 1])], axis=1)
    ahead = np.minimum(s + 0.25, total)
    behind = np.maximum(s - 0.25, 0.0)
    dx = np.interp(ahead, arc, path[:, 0]) - np.interp(behind, arc, path[:, 0])
    dy = np.interp(ahead, arc, path[:, 1]) - np.interp(behind, arc, path[:, 1])
    tilt = np.deg2rad(tilt_std_deg) * np.clip(rng.standard_normal((2, len(kept))), -3, 3)
    return Trajectory(
        xy=xy,
        yaw=np.arctan2(dy, dx),
        roll=tilt[0],
        pitch=tilt[1],
        frame_index=kept.astype(np.int64),
        frame_step=int(frame_step),
        length_m=total,
    )
