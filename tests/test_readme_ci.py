"""The README's quick-start test command is exactly what CI runs, and names real extras."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

tomllib = pytest.importorskip("tomllib")  # Python >= 3.11

ROOT = Path(__file__).resolve().parents[1]


def _quick_start_commands() -> list[str]:
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    section = readme.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```bash\n(.+?)\n```", section)


def test_quick_start_has_two_commands_and_ci_runs_the_second() -> None:
    commands = _quick_start_commands()
    assert len(commands) == 2, commands
    demo, test = commands
    assert "pnpgap demo" in demo
    assert "pytest" in test
    ci_lines = (ROOT / ".ci" / "run").read_text(encoding="utf-8").splitlines()
    ci_command = [line for line in ci_lines if "pytest" in line]
    # CI creates and activates its own venv first; the install-and-test part is identical.
    assert ci_command and test.endswith(ci_command[0]), (test, ci_command)


def test_quick_start_extras_exist() -> None:
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"][
        "optional-dependencies"
    ]
    for command in _quick_start_commands():
        for group in re.findall(r"\.\[([a-z,]+)\]", command):
            for extra in group.split(","):
                assert extra in extras, f"README names unknown extra {extra!r}"
