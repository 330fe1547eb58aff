"""Per-scan simulation time of every preset and sensor, for the table in docs/synthetic_fields.md.

Run from a checkout::

    python -m pnpgap.training.synth.scan_timing --presets all --sensors all

Each cell scans ``--scans`` poses along the second corridor of a 4-row field (after one warm-up
scan) and reports the fastest wall time, which is the least disturbed by other processes on a
shared machine, and the median CPU time of this process.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence

import numpy as np
from pnpgap.training.synth.lidar import simulate_scan
from pnpgap.training.synth.presets import PRESETS
from pnpgap.training.synth.sensors import SENSORS
from pnpgap.training.synth.world import build_world
from rich.console import Console
from rich.table import Table

__all__ = ["main", "time_scans"]


def time_scans(preset: str, sensor: str, scans: int = 5) -> tuple[float, float, float]:
    """(fastest wall seconds, median CPU seconds, mean points) of ``scans`` scans."""
    world = build_world(PRESETS[preset], 4, np.random.default_rng(0))
    model = SENSORS[sensor].model
    y = float(world.corridor_y[1])
    simulate_scan(world, 6.0, y, 0.0, model, np.random.default_rng(0))
    walls, cpus, points = [], [], []
    for k in range(scans):
        wall, cpu = time.perf_counter(), time.process_time()
        scan = simulate_scan(
            world, 8.0 + 7.0 * k, y, 0.0, model, np.random.default_rng(k), frame_index=k
        )
        walls.append(time.perf_counter() - wall)
        cpus.append(time.process_time() - cpu)
        points.append(len(scan))
    return min(walls), float(np.median(cpus)), float(np.mean(points))


def _names(value: str, valid: Sequence[str]) -> list[str]:
    names = list(valid) if value == "all" else value.split(",")
    unknown = [n for n in names if n not in valid]
    if unknown:
        raise SystemExit(f"unknown {', '.join(unknown)}; valid: {', '.join(valid)}")
    return names


def main(argv: Sequence[str] | None = None) -> None:
    """Print the timing table (markdown rows with ``--markdown``)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", default="all", help="comma list or 'all'")
    parser.add_argument("--sensors", default="vlp-32c", help="comma list or 'all'")
    parser.add_argument("--scans", type=int, default=5)
    parser.add_argument("--markdown", action="store_true", help="markdown table rows")
    args = parser.parse_args(argv)
    table = Table(title="seconds per scan")
    for column in ("preset", "sensor", "fastest wall [s]", "median CPU [s]", "points"):
        table.add_column(column)
    for preset in _names(args.presets, list(PRESETS)):
        for sensor in _names(args.sensors, list(SENSORS)):
            wall, cpu, points = time_scans(preset, sensor, args.scans)
            row = (preset, sensor, f"{wall:.3f}", f"{cpu:.3f}", f"{points:,.0f}")
            if args.markdown:
                print("| " + " | ".join(row) + " |", flush=True)
            table.add_row(*row)
    if not args.markdown:
        Console().print(table)


if __name__ == "__main__":
    main()
