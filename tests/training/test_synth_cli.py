"""``pnpgap synth`` through typer's CliRunner."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from pnpgap.training.cli.synth import _PRESET_NAMES
from pnpgap.training.sequences import list_sequences, load_sequence
from pnpgap.training.synth import PRESETS
from typer.testing import CliRunner

from pnpgap_infer.cli import app

TINY = ["--rows", "1", "--revisits", "1", "--azimuth-steps", "32"]


def test_preset_names_match_library() -> None:
    assert tuple(PRESETS) == _PRESET_NAMES


def test_several_sequences_as_json(tmp_path: Path) -> None:
    result = CliRunner().invoke(
        app,
        ["synth", str(tmp_path), *TINY, "--seed", "4", "--sequences", "2", "--json", "--no-plot"],
    )
    assert result.exit_code == 0, result.output
    records = json.loads(result.stdout)
    assert [r["name"] for r in records] == ["orchard-s4", "orchard-s5"]
    assert all(r["num_segments"] == 3 and r["plot"] is None for r in records)
    found = list_sequences(tmp_path)
    assert [p.name for p in found] == ["orchard-s4", "orchard-s5"]
    assert len(load_sequence(found[0])) == records[0]["num_scans"]


def test_table_and_trajectory_png(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    result = CliRunner().invoke(
        app, ["synth", str(tmp_path), *TINY, "--preset", "strawberry-tunnel"]
    )
    assert result.exit_code == 0, result.output
    assert "synthetic sequences" in result.stdout and "revisit pairs" in result.stdout
    png = tmp_path / "strawberry-tunnel-s0" / "trajectory.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--preset", "vineyard"], "unknown preset 'vineyard'"),
        (["--rows", "0"], "must be >= 1"),
        (["--scans-per-meter", "0"], "scans-per-meter"),
    ],
)
def test_bad_options_exit_2_with_message(tmp_path: Path, args: list[str], message: str) -> None:
    result = CliRunner().invoke(app, ["synth", str(tmp_path), *args])
    assert result.exit_code == 2
    assert message in result.output


def test_help_lists_examples() -> None:
    result = CliRunner().invoke(app, ["synth", "--help"])
    assert result.exit_code == 0
    assert "strawberry-tunnel" in result.output
