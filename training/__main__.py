"""``python -m training ...``: the same command as ``pnpgap train`` (and the torchrun target).

Examples:
    python -m training --preset cpu-small --data seq0 --val seq1 --out runs/a
    torchrun --nproc_per_node=2 -m training --preset ci-tiny --data seq0 --out runs/ddp
"""

from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> None:
    """Run ``pnpgap train`` with ``argv`` (default: the process arguments)."""
    from pnpgap_infer.cli import app

    args = sys.argv[1:] if argv is None else argv
    app(args=["train", *args], prog_name="python -m training")


if __name__ == "__main__":
    main()
