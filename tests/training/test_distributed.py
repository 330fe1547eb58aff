"""Two CPU processes on gloo through torchrun and the real entry point (``-m pnpgap.training``)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from pnpgap.training.checkpoint import load_checkpoint  # noqa: E402


def test_two_process_gloo_run(tiny_sequences: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "ddp"
    command = [
        sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
        "-m", "pnpgap.training", "--preset", "ci-tiny",
        "--data", str(tiny_sequences["train"]), "--val", str(tiny_sequences["val"]),
        "--out", str(out), "--set", "train.eval_window_frames=20", "--set", "train.batch_tuples=4",
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(command, capture_output=True, text=True, timeout=240, env=env)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "rank 1 of 2 (gloo)" in done.stderr + done.stdout
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [0, 1]  # written once, by rank 0
    # 102 tuples sharded over 2 ranks -> 51 each, batches of 4, capped at 4 steps per epoch.
    assert all(r["steps"] == 4 for r in rows)
    loaded = load_checkpoint(out / "last.pt")
    assert loaded.epoch == 1 and loaded.source == "pnpgap"
