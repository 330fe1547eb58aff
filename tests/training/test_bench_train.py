"""`pnpgap bench train`: both variants timed on the same data, ratio and phases consistent."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from typer.testing import CliRunner  # noqa: E402

from pnpgap_infer.cli.app import app  # noqa: E402

PHASES = ("data", "augment", "forward", "loss", "backward", "optimiser")


def test_bench_train_cli_writes_ratio_and_phases(
    tiny_sequences: dict[str, Path], tmp_path: Path
) -> None:
    import pnpgap.training.cli  # noqa: F401  registers the research commands

    out = tmp_path / "speed.json"
    args = ["bench", "train", "--preset", "ci-tiny", "--data", str(tiny_sequences["train"])]
    args += ["--work", str(tmp_path / "work"), "--steps", "2", "--rounds", "2", "--warmup", "0"]
    args += ["--before", "loss.pool_negatives=2", "--before", "train.batch_tuples=2"]
    args += ["--set", "loss.pool_negatives=0", "--json", str(out)]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "after / before" in result.output
    data = json.loads(out.read_text())
    before, after = data["variants"]["before"], data["variants"]["after"]
    # --before wins over --set for the "before" variant.
    assert before["settings"]["pool_negatives"] == 2 and before["settings"]["batch_tuples"] == 2
    assert after["settings"]["pool_negatives"] == 0 and after["settings"]["batch_tuples"] == 4
    assert before["steps"] == after["steps"] == 4
    assert after["tuples"] == 16 and before["tuples"] == 8
    assert data["speedup_after_vs_before"] == pytest.approx(
        after["tuples_per_s"] / before["tuples_per_s"]
    )
    for variant in (before, after):
        assert set(variant["ms_per_step"]) == set(PHASES)
        total_ms = sum(variant["ms_per_step"].values()) * variant["steps"]
        assert total_ms == pytest.approx(1000 * variant["seconds"], rel=1e-2, abs=1.0)
        assert variant["ms_per_step"]["forward"] > 0 and variant["ms_per_step"]["backward"] > 0
    # in-batch negatives only: a tuple forwards at most its anchor and positive
    assert after["scans_per_tuple"] <= 2.0 < before["scans_per_tuple"]
    assert data["machine"]["cpu"]
