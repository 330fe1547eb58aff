"""``bench runtime`` reports what ran: thread counts read back from torch and onnxruntime, the
same warm-ups for every model, preprocessing timed apart; every ``bench`` command says which
extra it needs when it is missing."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def tiny_result(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    torch = pytest.importorskip("torch")
    pytest.importorskip("onnx")
    from pnpgap.training.models.pgap_net import PGAPNet

    from benchmarks.runtime import RuntimeConfig, _export_pgap, run_runtime

    folder = tmp_path_factory.mktemp("rt")
    torch.manual_seed(0)
    extra = _export_pgap(PGAPNet().eval(), folder, 128)
    config = RuntimeConfig(
        batch=2,
        points=128,
        repeats=1,
        heavy_repeats=1,
        warmup=0,
        threads=1,
        models=("pgap", "overlap_transformer", "logg3d"),
        end_to_end=False,
        extra_onnx=(extra,),
    )
    return run_runtime(config)


def test_threads_are_read_back_from_the_libraries(tiny_result: dict[str, object]) -> None:
    used = tiny_result["threads_used"]
    assert used["torch"]["intra_op_threads"] == 1  # type: ignore[index]
    ort = used["onnxruntime"]  # type: ignore[index]
    assert ort and all(t["intra_op_threads"] == 1 and t["workers"] == 1 for t in ort)
    rows = tiny_result["models"]
    extra = [r for r in rows if "model.onnx" in r["backend"]]  # type: ignore[union-attr]
    assert len(extra) == 1
    assert (
        extra[0]["backend"]
        == "onnxruntime fp32 model.onnx point-chunked 4096 (threads=1, workers=1)"
    )


def test_precisions_and_modes_side_by_side_with_the_flop_limit(
    tiny_result: dict[str, object],
) -> None:
    backends = [r["backend"] for r in tiny_result["models"]]  # type: ignore[union-attr]
    for part in ("fp32 one-shot", "fp32 point-chunked", "int8 QDQ point-chunked", "FLOP limit"):
        assert any(part in b for b in backends), part
    assert backends[0] == "torch eager"
    limit = tiny_result["flop_limit"]
    # 2 FLOPs per multiply-add: per point 3*64 + 64*64 + 64*64 + 64*128 + 128*16 + 16*16 + 16.
    per_point = 3 * 64 + 64 * 64 + 64 * 64 + 64 * 128 + 128 * 16 + 16 * 16 + 16
    assert limit["gflop_per_batch"] == pytest.approx(  # type: ignore[index]
        2 * (2 * 128 * per_point + 2 * 272 * 256) / 1e9
    )
    targets = tiny_result["targets"]
    assert {"fp32_over_limit", "reduced_speedup_vs_fp32"} <= set(targets)  # type: ignore[arg-type]
    notes = " ".join(tiny_result["precision_notes"])  # type: ignore[arg-type]
    assert "bf16" in notes and "fp16" in notes


def test_every_model_gets_the_same_warmups_and_a_preprocessing_split(
    tiny_result: dict[str, object],
) -> None:
    assert tiny_result["config"]["warmup_used"] == 3  # type: ignore[index]
    rows = {r["model"]: r for r in tiny_result["models"] if r["backend"] == "torch eager"}  # type: ignore[union-attr]
    for kind in ("overlap_transformer", "logg3d"):
        assert rows[kind]["preprocess_time"]["median_ms"] > 0
        assert rows[kind]["network_time"]["median_ms"] > 0
    assert rows["pgap"]["preprocess_time"] is None
    # The compared OverlapTransformer is the authors' BEV model.
    assert rows["overlap_transformer"]["params"] == 18_456_368
    text = repr(tiny_result["tables"])
    assert "issue" not in text.lower()
    assert "prep [ms]" in text and "threads=1" in text


def test_ort_label_states_the_library_default() -> None:
    from benchmarks.runtime import _ort_label

    used = {"intra_op_threads": 0, "pool_threads_started": 3, "workers": 1}
    assert (
        _ort_label("int8", used, "m.onnx")
        == "onnxruntime int8 m.onnx (threads=default=4, workers=1)"
    )


_NO_TORCH = textwrap.dedent(
    """
    import sys
    sys.modules["torch"] = None
    from typer.testing import CliRunner
    from pnpgap_infer.cli import app
    runner = CliRunner()
    for args in (
        ["bench", "query-scaling", "--sizes", "200", "--queries", "5", "--latency-queries", "2",
         "--index", "flat"],
        ["bench", "runtime", "--repeats", "1", "--points", "64", "--batch", "1"],
        ["bench", "train"],
    ):
        result = runner.invoke(app, args)
        print(args[1], result.exit_code, result.output.strip().splitlines()[-1])
    """
)


def test_bench_commands_run_without_torch_or_name_the_extra() -> None:
    out = subprocess.run(
        [sys.executable, "-c", _NO_TORCH],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    ).stdout.splitlines()
    assert out[0].startswith("query-scaling 0 ")
    for line, name in zip(out[1:], ("runtime", "train"), strict=True):
        assert line.startswith(f"{name} 1 error (ImportError)")
        assert "needs torch" in line and ".[train]" in line
