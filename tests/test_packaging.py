"""The wheel installs only this project's names and still runs the demo and the export.

``pip install .`` must not put generic top-level packages (``training``, ``export``,
``benchmarks``) into site-packages; the torch side installs as ``pnpgap.training`` and
``pnpgap.export``. The wheel is built and installed into a folder of its own, and a fresh
interpreter started outside the checkout imports from there.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
import tomllib

ROOT = Path(__file__).resolve().parents[1]
MAPPED = {"pnpgap.training": "training", "pnpgap.export": "export"}


def _declared_packages() -> list[str]:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert config["package-dir"] == MAPPED
    return list(config["packages"])


def _package_folders() -> set[str]:
    found = set()
    for init in ROOT.glob("pnpgap_infer/**/__init__.py"):
        found.add(".".join(init.parent.relative_to(ROOT).parts))
    for name, folder in MAPPED.items():
        for init in (ROOT / folder).glob("**/__init__.py"):
            found.add(".".join([name, *init.parent.relative_to(ROOT / folder).parts]))
    return found


def test_declared_packages_match_the_folders() -> None:
    assert set(_declared_packages()) == _package_folders()


@pytest.fixture(scope="module")
def installed_wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    work = tmp_path_factory.mktemp("wheel")
    build = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q"]
    subprocess.run([*build, "-w", str(work), str(ROOT)], check=True, capture_output=True)
    (wheel,) = work.glob("pnpgap-*.whl")
    top_level = {name.split("/")[0] for name in zipfile.ZipFile(wheel).namelist()}
    assert {"training", "export", "benchmarks"}.isdisjoint(top_level), top_level
    target = work / "site"
    install = [sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target)]
    subprocess.run([*install, str(wheel)], check=True, capture_output=True)
    return target


def _run_installed(target: Path, cwd: Path, code: str) -> subprocess.CompletedProcess[str]:
    """Python with the installed wheel first on the path, started outside the checkout."""
    env = {**os.environ, "PYTHONPATH": str(target), "PYTHONSAFEPATH": "1"}
    return subprocess.run(
        [sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True, text=True
    )


def test_wheel_installs_no_generic_names(installed_wheel: Path, tmp_path: Path) -> None:
    code = (
        "import importlib, pnpgap_infer, pnpgap.training, pnpgap.export\n"
        f"assert pnpgap_infer.__file__.startswith({str(installed_wheel)!r})\n"
        "for name in ('training', 'export', 'benchmarks'):\n"
        "    try:\n"
        "        importlib.import_module(name)\n"
        "    except ImportError:\n"
        "        continue\n"
        "    raise SystemExit(name + ' is importable')\n"
    )
    done = _run_installed(installed_wheel, tmp_path, code)
    assert done.returncode == 0, done.stderr[-2000:]


def test_wheel_ships_every_model_file_and_the_graphs_the_sidecars_name(
    installed_wheel: Path,
) -> None:
    shipped = installed_wheel / "pnpgap_infer" / "assets"
    for path in sorted((ROOT / "pnpgap_infer" / "assets").iterdir()):
        if path.is_file():
            assert (shipped / path.name).read_bytes() == path.read_bytes(), path.name
    for sidecar in shipped.glob("*.json"):
        sums = json.loads(sidecar.read_text(encoding="utf-8"))["extra"].get("point_sums")
        if sums is not None:
            assert (shipped / sums["file"]).is_file(), sidecar.name


@pytest.mark.slow
def test_installed_demo_and_export_run(
    installed_wheel: Path, tmp_path: Path, tiny_checkpoint: Path
) -> None:
    pytest.importorskip("matplotlib")
    code = (
        "import sys\n"
        "from typer.testing import CliRunner\n"
        "from pnpgap_infer.cli import app\n"
        "runner = CliRunner()\n"
        "demo = ['demo', '--out', 'd', '--rows', '1', '--revisits', '2', '--azimuth-steps', '90',"
        " '--no-plots', '--threads', '1']\n"
        "result = runner.invoke(app, demo)\n"
        "assert result.exit_code == 0, result.output\n"
        "result = runner.invoke(app, ['export', sys.argv[1], '-o', 'm/model.onnx'])\n"
        "assert result.exit_code == 0, result.output\n"
    )
    env = {**os.environ, "PYTHONPATH": str(installed_wheel), "PYTHONSAFEPATH": "1"}
    done = subprocess.run(
        [sys.executable, "-c", code, str(tiny_checkpoint)],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert (tmp_path / "m" / "model.onnx").is_file()


def test_version_comes_from_the_installed_metadata() -> None:
    """``__version__`` is what pip recorded from pyproject.toml, never a second hand-kept copy."""
    from importlib.metadata import version

    import pnpgap_infer

    assert pnpgap_infer.__version__ == version("pnpgap")
    text = (Path(__file__).resolve().parents[1] / "pyproject.toml").read_text(encoding="utf-8")
    assert f'version = "{pnpgap_infer.__version__}"' in text
