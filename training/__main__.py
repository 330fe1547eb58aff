"""``python -m pnpgap.training ...``: the same as ``pnpgap train``.

It runs the train command on a one-command app of its own, never through the runtime CLI,
and is the torchrun target.

Examples:
    python -m pnpgap.training --preset cpu-small --data seq0 --val seq1 --out runs/a
    torchrun --nproc_per_node=2 -m pnpgap.training --preset ci-tiny --data seq0 --out runs/ddp
"""

from __future__ import annotations

import sys

import typer


def main(argv: list[str] | None = None) -> None:
    """Run the train command with ``argv`` (default: the process arguments)."""
    import typer
    from pnpgap.training.cli.train import train_command

    from pnpgap_infer.cli.app import OneLineErrors

    app = typer.Typer(cls=OneLineErrors, add_completion=False, pretty_exceptions_enable=False)
    app.command("train")(train_command)

    @app.callback()
    def _root(ctx: typer.Context) -> None:
        ctx.obj = {"debug": False}

    args = sys.argv[1:] if argv is None else argv
    app(args=["train", *args], prog_name="python -m pnpgap.training")


if __name__ == "__main__":
    main()
