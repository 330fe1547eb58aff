"""Model and aggregator names have one source (pnpgap.training.names) that builders match."""

from __future__ import annotations

import subprocess
import sys

import pytest
from pnpgap.training.names import AGGREGATORS, MODEL_KINDS

torch = pytest.importorskip("torch")


def test_registry_builds_exactly_the_named_models() -> None:
    from pnpgap.training.models.registry import MODEL_BUILDERS

    assert tuple(MODEL_BUILDERS) == MODEL_KINDS


def test_every_named_aggregator_builds() -> None:
    from pnpgap.training.models.aggregators import build_aggregator

    features = torch.rand(2, 7, 4)
    for name in AGGREGATORS:
        pooled = build_aggregator(name, 4)(features)
        assert pooled.shape[0] == 2, name
    with pytest.raises(ValueError, match="gap\\+pfi"):
        build_aggregator("avg", 4)


def test_bench_and_benchmarks_use_the_same_names() -> None:
    from pnpgap.training.cli.bench import _MODEL_NAMES

    from benchmarks.runtime import MODELS

    assert MODELS is MODEL_KINDS and _MODEL_NAMES is MODEL_KINDS


def test_names_load_no_torch() -> None:
    code = "import sys, pnpgap.training.names; assert 'torch' not in sys.modules"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
