"""The ``pnpgap`` command line: one typer app; each command module registers itself here.

Every command is a thin wrapper over a library function. Heavy imports (onnxruntime, faiss,
torch for ``export``/``train``) happen inside command bodies so ``pnpgap --help`` is instant.
A :class:`PnpgapError` (or a missing optional dependency) becomes one red line on stderr and
exit code 1; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

from typing import Any

import typer
from rich.console import Console
from rich.markup import escape
from typer._click.core import Context as ClickContext
from typer.core import TyperGroup

from ..errors import PnpgapError

__all__ = ["app", "main"]

err_console = Console(stderr=True)


class _OneLineErrors(TyperGroup):
    """Turns library errors raised by any (sub)command into one clear line and exit code 1."""

    def invoke(self, ctx: ClickContext) -> Any:
        try:
            return super().invoke(ctx)
        except (PnpgapError, ImportError, OSError) as err:
            if isinstance(ctx.obj, dict) and ctx.obj.get("debug"):
                raise
            kind = type(err).__name__
            err_console.print(
                f"[bold red]error[/bold red] ({kind}): {escape(str(err))}", soft_wrap=True
            )
            raise typer.Exit(1) from err


app = typer.Typer(
    name="pnpgap",
    cls=_OneLineErrors,
    help="PointNetPGAP-SLC LiDAR place recognition: synthesise, train, export, index, query.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    rich_markup_mode="rich",
)


def _show_version(value: bool) -> None:
    if value:
        from .. import __version__

        typer.echo(f"pnpgap {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    ctx: typer.Context,
    debug: bool = typer.Option(False, "--debug", help="Show full tracebacks on errors."),
    version: bool = typer.Option(
        False,
        "--version",
        callback=_show_version,
        is_eager=True,
        help="Print the version and exit.",
    ),
) -> None:
    """PointNetPGAP-SLC LiDAR place recognition for horticulture and beyond."""
    ctx.obj = {"debug": debug}
    if debug:
        import logging

        from rich.logging import RichHandler

        logging.basicConfig(level=logging.DEBUG, handlers=[RichHandler(console=err_console)])


# Command modules register their commands on `app` when imported (explicit list, no discovery).
# --- command registrations (one line per module) ---
from . import bench as _bench  # noqa: E402,F401
from . import demo as _demo  # noqa: E402,F401
from . import eval as _eval  # noqa: E402,F401
from . import export as _export  # noqa: E402,F401
from . import runtime_cmds as _runtime_cmds  # noqa: E402,F401
from . import synth as _synth  # noqa: E402,F401
from . import train as _train  # noqa: E402,F401

# --- end of command registrations ---


def main() -> None:
    """Console-script entry point."""
    app()
