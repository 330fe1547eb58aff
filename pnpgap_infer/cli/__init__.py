"""The ``pnpgap`` command line.

Every command is a thin wrapper over a library function. Heavy imports (onnxruntime, faiss,
torch for ``export``/``train``) happen inside command bodies so ``pnpgap --help`` is instant.
The runtime commands (``index``, ``query``, ``info``, ``replay``) live here; the research commands
(``synth``, ``train``, ``eval``, ``export``, ``bench``, ``demo``) live in ``pnpgap.training.cli``
and join the same app when that package is installed.
"""

from __future__ import annotations

from . import replay_cmd as _replay_cmd  # noqa: F401  (registers replay)
from . import runtime_cmds as _runtime_cmds  # noqa: F401  (registers index, query, info)
from .app import app

__all__ = ["app", "main"]


def _register_training_commands() -> None:
    """Add the research commands when ``pnpgap.training`` is installed (it is, in the wheel)."""
    try:
        import pnpgap.training.cli  # noqa: F401
    except ModuleNotFoundError as err:
        if err.name not in ("pnpgap", "pnpgap.training", "pnpgap.training.cli"):
            raise


_register_training_commands()


def main() -> None:
    """Console-script entry point."""
    app()
