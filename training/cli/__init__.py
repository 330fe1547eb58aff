"""The research commands of ``pnpgap``: synth, train, eval, export, bench, demo.

Importing this package registers them on :data:`pnpgap_infer.cli.app.app`. None of them loads
torch at import time; ``train``, ``export`` and ``eval --checkpoint`` do in their bodies.
"""

from __future__ import annotations

from . import bench, bench_loop, bench_train, demo, eval, export, synth, train

__all__ = ["bench", "bench_loop", "bench_train", "demo", "eval", "export", "synth", "train"]
