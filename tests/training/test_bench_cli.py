"""Smoke runs of ``pnpgap bench``: tiny settings, checking the JSON/Markdown they write."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pnpgap_infer.cli import app

runner = CliRunner()


def test_bench_runtime_tiny_run_writes_the_table(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    out_json, out_md = tmp_path / "runtime.json", tmp_path / "runtime.md"
    args = ["bench", "runtime", "--repeats", "1", "--heavy-repeats", "1", "--warmup", "0"]
    args += ["--points", "256", "--batch", "2", "--threads", "1", "--e2e-repeats", "2"]
    args += ["--database-size", "20", "--json", str(out_json), "--markdown", str(out_md)]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    data = json.loads(out_json.read_text())
    assert data["benchmark"] == "runtime"
    assert {"cpu", "threads", "torch", "onnxruntime", "faiss", "numpy"} <= set(data["machine"])
    assert data["machine"]["threads"] == 1
    rows = data["models"]
    torch_rows = [r for r in rows if r["backend"] == "torch eager"]
    assert [r["model"] for r in torch_rows] == [
        "pgap",
        "pointnetvlad",
        "overlap_transformer",
        "logg3d",
    ]
    assert any(r["backend"].startswith("onnxruntime") and r["model"] == "pgap" for r in rows)
    for row in rows:
        assert row["params"] > 0 and row["time"]["median_ms"] > 0
        assert {"mean_ms", "median_ms", "std_ms", "min_ms", "max_ms"} <= set(row["time"])
        assert row["ratio_to_pnpgap_torch"] > 0 and row["paper_ms_rtx3090"] > 0
    assert rows[0]["params"] == 89_520 and rows[0]["ratio_to_pnpgap_torch"] == 1.0
    assert {"read", "preprocess", "descriptor", "search"} <= set(data["end_to_end"]["steps"])
    assert data["end_to_end"]["database_size"] == 20
    assert {"meets_fp32", "fp32_over_limit", "fp32_speedup_vs_torch_eager"} <= set(data["targets"])
    markdown = out_md.read_text()
    assert "| model [backend] |" in markdown and "PointNetVLAD" in markdown
    assert "Runtime per batch of 2 scans x 256 points" in result.output


def test_bench_query_scaling_tiny_run(tmp_path: Path) -> None:
    out_json = tmp_path / "scaling.json"
    args = ["bench", "query-scaling", "--sizes", "400", "--queries", "20"]
    args += ["--latency-queries", "5", "--threads", "1", "--json", str(out_json)]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    data = json.loads(out_json.read_text())
    assert data["config"]["sizes"] == [400]
    assert [r["index"] for r in data["results"]] == ["flat", "hnsw", "ivf"]
    for row in data["results"]:
        assert row["size"] == 400 and row["index_bytes"] > 400 * 256 * 4 * 0.9
        assert 0.0 <= row["recall_at_1_vs_exact"] <= 1.0
        assert row["single_query"]["median_ms"] > 0
    flat = data["results"][0]
    assert flat["recall_at_1_vs_exact"] == 1.0 and flat["source_top1_rate"] > 0.9


def test_bench_query_scaling_names_a_bad_milvus_ef() -> None:
    result = runner.invoke(app, ["bench", "query-scaling", "--milvus-ef", "128,wide"])
    assert result.exit_code == 2
    assert "--milvus-ef: 'wide' is not a whole number" in result.output


def test_bench_runtime_rejects_unknown_model() -> None:
    result = runner.invoke(app, ["bench", "runtime", "--models", "pgap,nope"])
    assert result.exit_code == 2
    assert "nope" in result.output and "pointnetvlad" in result.output


def test_parse_sizes_reads_suffixes() -> None:
    from benchmarks.query_scaling import parse_sizes, sizes_with_million

    assert parse_sizes("1k, 10k,2.5k,300") == (1_000, 10_000, 2_500, 300)
    assert sizes_with_million((1_000,), True) == (1_000, 1_000_000)
    with pytest.raises(ValueError, match="cannot read"):
        parse_sizes("ten")


def test_retrieval_tables_have_the_papers_shape() -> None:
    from benchmarks.retrieval import PRESETS, build_variants, retrieval_tables

    variants = build_variants(["pgap", "logg3d"], slc="both", ablation=True, preset=PRESETS["tiny"])
    names = [v.name for v in variants]
    assert names[:4] == ["LOGG3D", "LOGG3D-SLC", "PNPGAP", "PNPGAP-SLC"]
    ablation = [v for v in variants if v.group == "ablation"]
    assert [v.aggregator for v in ablation] == ["gap", "pfi", "gap+pfi", "gem", "mac"]
    # The ablation's GAP+PFI row is the same training setup as PNPGAP-SLC: one run folder.
    assert ablation[2].slug == variants[3].slug
    assert dict(variants[0].hparams) == {"voxel_size_m": 0.5}  # the tiny preset's size

    def fold(r1: float) -> dict[str, object]:
        return {"result": {"recall_at_1": r1, "recall_at_1pct": min(1.0, r1 + 0.2)}}

    seqs = ["A", "B"]
    folds = {
        v.name: {s: fold(0.1 * (i + 1) + 0.01 * j) for j, s in enumerate(seqs)}
        for i, v in enumerate(variants)
    }
    result = {"sequences": seqs, "folds": folds, "variants": [v.__dict__ for v in variants]}
    r1, r1pct, abl = retrieval_tables(result)
    assert r1.columns == ("model", "A", "B", "MEAN")
    assert [row[0] for row in r1.rows] == ["LOGG3D", "PNPGAP"]
    assert r1.rows[0][1] == "0.100/0.200 (+0.100)" and r1.rows[0][3] == "0.105/0.205 (+0.100)"
    assert r1pct.rows[1][1].startswith("0.500/0.600")
    assert abl.columns[0] == "aggregator" and len(abl.rows) == 5 and abl.rows[0][0] == "GAP"


def test_bench_retrieval_baselines_without_training(tmp_path: Path, make_tiny_onnx: object) -> None:
    """--no-train: an exported model and Scan Context side by side, no torch needed."""
    pytest.importorskip("matplotlib")
    from pnpgap.training.synth import SynthConfig, generate_sequence

    data = tmp_path / "data"
    generate_sequence(data / "val_seq", SynthConfig(rows=1, revisits=2, azimuth_steps=90))
    model = make_tiny_onnx(path=tmp_path / "tiny.onnx")  # type: ignore[operator]
    out = tmp_path / "bench"
    args = ["bench", "retrieval", "--data", str(data), "--no-train", "--out", str(out)]
    args += ["--onnx-model", str(model), "--baselines", "scancontext,scancontext-exhaustive"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    payload = json.loads((out / "retrieval.json").read_text())
    assert payload["folds"] == {} and payload["sequences"] == ["val_seq"]
    order = payload["methods_order"]
    assert order == ["tiny", "Scan Context", "Scan Context (exhaustive)"]
    (table,) = [t for t in payload["tables"] if t["title"].startswith("All methods")]
    assert [row[0] for row in table["rows"]] == order
    assert table["columns"][1] == "R@1 % val_seq" and "ms/query MEAN" in table["columns"]
    mean = payload["methods"]["mean"]["Scan Context (exhaustive)"]
    assert 0.0 < mean["recall_at_1"] <= 1.0 and mean["ms_per_query"] > 0
    assert any(p.endswith("val_seq_precision_recall.png") for p in payload["plots"])
    assert "All methods" in (out / "retrieval.md").read_text()

    bad = runner.invoke(app, [*args[:7], "--baselines", "nope"])
    assert bad.exit_code == 2 and "nope" in bad.output


def test_retrieval_presets_compare_the_authors_bev_overlap_transformer() -> None:
    from benchmarks.retrieval import PRESETS

    for name in ("cpu-small", "paper"):
        hparams = dict(dict(PRESETS[name].model_hparams)["overlap_transformer"])
        assert hparams["projection"] == "bev", name
    assert dict(dict(PRESETS["paper"].model_hparams)["overlap_transformer"]) == {
        "projection": "bev"
    }
