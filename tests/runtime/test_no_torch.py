"""The robot runtime must never pull torch, training or export into the process."""

from __future__ import annotations

import subprocess
import sys


def test_runtime_and_cli_import_without_torch() -> None:
    code = (
        "import sys, pnpgap_infer, pnpgap_infer.cli\n"
        "from pnpgap_infer.cli import app\n"
        "bad = [m for m in ('torch', 'training', 'export') if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
