"""``pnpgap train`` through typer's CliRunner: config printing, errors, a tiny run."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("torch")

import yaml
from typer.testing import CliRunner

from pnpgap_infer.cli import app

runner = CliRunner()


def test_print_config_applies_options(tmp_path: Path) -> None:
    result = runner.invoke(
        app,
        [
            "train", "--preset", "cpu-small", "--data", str(tmp_path), "--out", str(tmp_path / "o"),
            "--no-slc", "--epochs", "3", "--set", "train.lr=2e-4", "--print-config",
        ],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    printed = yaml.safe_load(result.stdout)
    assert printed["data"]["train"] == [str(tmp_path)] and printed["model"]["slc"] is False
    assert printed["train"]["epochs"] == 3 and printed["train"]["lr"] == 2e-4
    assert printed["train"]["out_dir"] == str(tmp_path / "o")


def test_unknown_key_in_file_is_one_line_error(tmp_path: Path) -> None:
    path = tmp_path / "c.yaml"
    path.write_text("model:\n  width: 3\n")
    result = runner.invoke(app, ["train", "--config", str(path), "--print-config"])
    assert result.exit_code == 1
    assert "model.width" in result.output and str(path) in result.output.replace("\n", "")


def test_cli_trains(tiny_sequences: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "run"
    result = runner.invoke(
        app,
        [
            "train", "--preset", "ci-tiny", "--data", str(tiny_sequences["train"]),
            "--val", str(tiny_sequences["val"]), "--out", str(out), "--epochs", "1",
            "--set", "train.eval_window_frames=20",
        ],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    assert (out / "best.pt").is_file() and (out / "config.yaml").is_file()
    assert "val Recall@1 best" in result.output


def test_missing_torch_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    monkeypatch.setitem(sys.modules, "torch", None)  # makes `import torch` fail
    result = runner.invoke(app, ["train", "--print-config"])
    assert result.exit_code == 1
    text = " ".join(result.output.split())
    assert "pip install -e '.[train]'" in text and "pnpgap[train]" not in text


def test_options_become_overrides_that_win_over_the_file(tmp_path: Path) -> None:
    from pnpgap.training.run import option_overrides, resolve_train_config

    odd = tmp_path / "a b: #1"
    assert option_overrides() == []
    assert option_overrides(data=[odd], epochs=2, no_slc=True) == [
        f'data.train=["{odd}"]',
        "train.epochs=2",
        "model.slc=false",
    ]
    path = tmp_path / "c.yaml"
    path.write_text("train:\n  epochs: 9\n  lr: 0.5\n")
    resolved = resolve_train_config(
        path, preset="ci-tiny", data=[odd], epochs=4, overrides=["train.epochs=5"]
    )
    assert resolved.data.train == (str(odd),)
    assert resolved.train.epochs == 5 and resolved.train.lr == 0.5  # --set > option > file
    assert resolve_train_config(path, epochs=4).train.epochs == 4
