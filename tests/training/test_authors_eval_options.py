"""The authors' defaults as options: 0.5 m query spacing, the 200-frame anchor warm-up, and a
warning when the frame-counted evaluation window does not suit a sequence."""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from pnpgap.training.config import ConfigError, load_config
from pnpgap.training.evaluation.orchestration import ProtocolSettings
from pnpgap.training.evaluation.protocol import eval_window_problem
from pnpgap.training.evaluation.runner import eval_queries_for, evaluate_sequence
from pnpgap.training.sequences import load_sequence


def _line(count: int, step_m: float) -> np.ndarray:
    return np.column_stack([np.arange(count) * step_m, np.zeros(count), np.zeros(count)])


def test_window_problem_names_gtj23_like_sequences() -> None:
    gtj23 = _line(661, 0.5)  # 661 scans, as GTJ23
    problem = eval_window_problem(gtj23, 600)
    assert problem is not None and "at least half of the 661 scans" in problem
    assert eval_window_problem(gtj23, 100) is None  # the authors' GTJ23 window
    dense = _line(5000, 0.0125)  # 1.25 cm per frame: 600 frames are 7.5 m, under the 10 m radius
    problem = eval_window_problem(dense, 600, radius_m=10.0)
    assert problem is not None and "at least 800 frames" in problem
    assert eval_window_problem(_line(5000, 0.05), 600) is None


def test_evaluation_warns_about_an_unsuitable_window(
    make_corridor: Callable[..., Path],
    tmp_path: Path,
    caplog: pytest.LogCaptureFixture,
) -> None:
    root = make_corridor(tmp_path / "c", length=12, window=4, world_points=500)
    seq = load_sequence(root)

    def embed(batch: np.ndarray) -> np.ndarray:
        out = np.zeros((len(batch), 4), dtype=np.float32)
        out[:, 0] = 1.0
        return out

    from pnpgap.training.evaluation.runner import Embedder

    from pnpgap_infer.contract import PreprocessConfig

    embedder = Embedder("const", PreprocessConfig(num_points=64, min_points=8), embed, "onnx")
    with caplog.at_level(logging.WARNING):
        evaluate_sequence(seq, embedder, window_frames=len(seq) - 2)
    assert "at least half" in caplog.text


def test_query_spacing_thins_selected_queries(
    make_corridor: Callable[..., Path], tmp_path: Path
) -> None:
    seq = load_sequence(make_corridor(tmp_path / "c", length=20, window=2, world_points=500))
    every = eval_queries_for(seq, window_frames=2)
    spaced = eval_queries_for(seq, window_frames=2, query_spacing_m=2.5)
    assert 0 < len(spaced) < len(every)
    steps = np.linalg.norm(np.diff(seq.positions[spaced.anchors][:, :2], axis=0), axis=1)
    assert (steps >= 2.5 - 1e-9).all()
    with pytest.raises(ValueError, match="query_spacing_m"):
        ProtocolSettings(query_spacing_m=-1.0)


def test_warmup_and_spacing_are_config_options() -> None:
    config = load_config(overrides=["data.warmup_frames=200", "train.eval_query_spacing_m=0.5"])
    assert config.data.warmup_frames == 200 and config.train.eval_query_spacing_m == 0.5
    defaults = load_config(preset="cpu-small")
    assert defaults.data.warmup_frames == 0 and defaults.train.eval_query_spacing_m == 0.0
    with pytest.raises(ConfigError, match="warmup_frames"):
        load_config(overrides=["data.warmup_frames=-1"])


def test_warmup_frames_keep_early_scans_from_being_anchors(
    tiny_sequences: dict[str, Path], tmp_path: Path
) -> None:
    pytest.importorskip("torch")
    from pnpgap.training.datasets import TupleDataset, build_scan_cache

    from pnpgap_infer.contract import PreprocessConfig

    seq = load_sequence(tiny_sequences["train"])
    cache = build_scan_cache(
        seq.scan_paths, PreprocessConfig(num_points=32), tmp_path, name=seq.name, resamplings=1
    )
    common = {"num_negatives": 4, "roi_frames": 5, "use_shipped_tuples": False}
    plain = TupleDataset([seq], [cache], **common)  # type: ignore[arg-type]
    warm = TupleDataset([seq], [cache], warmup_frames=120, **common)  # type: ignore[arg-type]
    assert plain.anchors.min() < 120 <= warm.anchors.min()
