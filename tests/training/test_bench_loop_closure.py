"""``pnpgap bench loop-closure`` on a tiny field: the JSON it writes and that its numbers agree."""

from __future__ import annotations

import json
from pathlib import Path

from typer.testing import CliRunner

from pnpgap_infer.cli import app

runner = CliRunner()
METHODS = ("stage1", "scan_context_exhaustive", "two_stage")


def _in_unit(value: float | None) -> bool:
    return value is None or 0.0 <= value <= 1.0


def test_loop_closure_tiny_field_json_is_consistent(
    tiny_sequences: dict[str, Path], tmp_path: Path
) -> None:
    out_json, out_md = tmp_path / "lc.json", tmp_path / "lc.md"
    args = ["bench", "loop-closure", "--sequence", str(tiny_sequences["val"])]
    args += ["--max-scans", "110", "--top-k", "3,200", "--sweep-stride", "2"]
    args += ["--json", str(out_json), "--markdown", str(out_md)]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    data = json.loads(out_json.read_text())
    assert data["benchmark"] == "loop_closure" and "cpu" in data["machine"]
    (field,) = data["fields"]
    assert field["num_scans"] == 110
    assert field["num_queries"] == 110 - 31  # every scan q >= W + 1 asks
    # Passes 3-4 revisit rows driven in passes 1-2 (51 scans each): from scan 102 on.
    assert 0 < field["num_positives"] <= field["num_queries"]
    for key in METHODS:
        method = field["methods"][key]
        pr = method["pr"]
        assert _in_unit(method["recall_at_1"]) and _in_unit(pr["f1_max"])
        assert method["recall_at_1"] == pr["num_true_top1"] / pr["num_positives"]
        levels = pr["recall_at_precision"]
        assert set(levels) == {"0.95", "0.99", "1"}
        # Demanding more precision never buys recall.
        assert levels["1"] <= levels["0.99"] <= levels["0.95"] <= method["recall_at_1"] + 1e-12
        assert method["median_query_ms"] > 0
    for key in ("verified", "gate"):
        acc = field[key]
        assert acc["true_positives"] + acc["false_positives"] == acc["accepted"]
        assert _in_unit(acc["precision"]) and _in_unit(acc["recall"])
        assert acc["true_positives"] <= field["num_positives"]
    # The gate only accepts answers that already passed its score threshold.
    gate = field["gate"]
    assert gate["config"]["consecutive"] >= 1 and gate["from_sidecar"]
    sweep = {row["top_k"]: row for row in field["top_k_sweep"]}
    assert set(sweep) == {3, field["default_top_k"]}
    for row in sweep.values():
        assert row["num_queries"] == (field["num_queries"] + 1) // 2
        assert _in_unit(row["recall_at_1"]) and row["median_query_ms"] > 0
    titles = [t["title"] for t in data["tables"]]
    assert titles[0].startswith(field["name"]) and "top_k" in titles[1]
    rows = [r[0] for r in data["tables"][0]["rows"]]
    assert any(r.startswith("two-stage (top_k=") for r in rows)
    assert any(r.startswith("gate (min_score") for r in rows)
    assert "| method |" in out_md.read_text()


def test_loop_closure_rejects_too_few_scans(tiny_sequences: dict[str, Path]) -> None:
    args = ["bench", "loop-closure", "--sequence", str(tiny_sequences["val"])]
    result = runner.invoke(app, [*args, "--max-scans", "10"])
    assert result.exit_code != 0
    assert "--max-scans" in result.output and "10" in result.output
