"""Write a randomly initialised PointNetPGAP checkpoint: the 'untrained network' baseline.

Usage: python scripts/untrained_checkpoint.py OUT.pt [--num-points 2048] [--seed 0]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from pnpgap.training.checkpoint import build_place_model, save_checkpoint

from pnpgap_infer.contract import PreprocessConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("out", type=Path)
    parser.add_argument("--num-points", type=int, default=2048)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.manual_seed(args.seed)
    model = build_place_model("pgap", {}, 0, slc=False).eval()
    save_checkpoint(
        args.out,
        model=model,
        model_kind="pgap",
        preprocess=PreprocessConfig(num_points=args.num_points),
        train_config={"note": "untrained baseline", "seed": args.seed},
        epoch=0,
        metrics={},
    )


if __name__ == "__main__":
    main()
