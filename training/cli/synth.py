"""``pnpgap synth``: write synthetic horticultural sequences in the HORTO-3DLM layout."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import typer

from pnpgap_infer.cli.app import app

logger = logging.getLogger(__name__)

_PRESET_NAMES = ("orchard", "cherry", "strawberry-tunnel")  # kept equal to synth.PRESETS by a test


def _check_preset(value: str) -> str:
    if value not in _PRESET_NAMES:
        raise typer.BadParameter(
            f"unknown preset {value!r}; choose one of {', '.join(_PRESET_NAMES)}"
        )
    return value


def _check_positive_int(value: int) -> int:
    if value < 1:
        raise typer.BadParameter(f"must be >= 1, got {value}")
    return value


@app.command()
def synth(
    out_dir: Path = typer.Argument(
        ..., file_okay=False, dir_okay=True, help="Dataset root; one folder per sequence."
    ),
    preset: str = typer.Option(
        "orchard", "--preset", callback=_check_preset, help="orchard | cherry | strawberry-tunnel."
    ),
    rows: int = typer.Option(
        3, "--rows", callback=_check_positive_int, help="Driven rows (segments = rows + 2)."
    ),
    revisits: int = typer.Option(
        3, "--revisits", callback=_check_positive_int, help="Times each row is driven."
    ),
    seed: int = typer.Option(0, "--seed", min=0, help="Seed of the first sequence."),
    scans_per_meter: float = typer.Option(
        1.0, "--scans-per-meter", min=0.05, max=20.0, help="Scan density along the path."
    ),
    sequences: int = typer.Option(
        1, "--sequences", callback=_check_positive_int, help="Sequences with seeds S..S+K-1."
    ),
    azimuth_steps: int = typer.Option(
        1800, "--azimuth-steps", min=8, max=4000, help="Columns per sweep (1800 = VLP-32 at 10 Hz)."
    ),
    plot: bool = typer.Option(True, "--plot/--no-plot", help="Write trajectory.png per sequence."),
    as_json: bool = typer.Option(False, "--json", help="Print the summaries as JSON on stdout."),
) -> None:
    """Generate synthetic orchard / polytunnel LiDAR sequences (HORTO-3DLM layout).

    Each sequence goes to OUT_DIR/<preset>-s<seed>/extracted/ with point_cloud/*.bin,
    positions.txt, point_row_labels.pkl and both ground-truth pickles.

    Examples:

        pnpgap synth data/synth

        pnpgap synth data/synth --preset strawberry-tunnel --rows 4 --sequences 3

        pnpgap synth /tmp/ci --rows 2 --revisits 2 --azimuth-steps 360 --json
    """
    from pnpgap.training.sequences import load_sequence
    from pnpgap.training.synth import (
        SynthConfig,
        generate_sequences,
        plot_trajectory,
        summary_table,
    )
    from rich.console import Console

    try:
        config = SynthConfig(
            preset=preset,
            rows=rows,
            revisits=revisits,
            seed=seed,
            scans_per_meter=scans_per_meter,
            azimuth_steps=azimuth_steps,
        )
    except ValueError as err:
        raise typer.BadParameter(str(err)) from err
    summaries = generate_sequences(out_dir, config, sequences, show_progress=not as_json)
    plots: dict[str, str] = {}
    if plot:
        for summary in summaries:
            sequence = load_sequence(summary.path, format="horto")
            try:
                written = plot_trajectory(
                    sequence.positions,
                    sequence.segments,
                    summary.path / "trajectory.png",
                    names=summary.segment_names,
                    title=f"{summary.name}: trajectory by segment",
                )
            except ImportError as err:
                logger.warning("%s; skipping the trajectory plot", err)
                break
            plots[summary.name] = str(written)
    if as_json:
        records = [dict(s.to_dict(), plot=plots.get(s.name)) for s in summaries]
        typer.echo(json.dumps(records, indent=2))
        return
    console = Console()
    console.print(summary_table(summaries))
    for name, png in plots.items():
        console.print(f"{name}: trajectory plot {png}")
