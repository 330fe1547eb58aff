"""The training study's figures: similarity separation, seed spread and the 10-epoch column."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from benchmarks.training_study import (
    RESULT_FILE,
    VARIANTS,
    markdown_table,
    similarity_auc,
    summarise,
)


def test_similarity_auc_on_hand_made_scores() -> None:
    assert similarity_auc([0.9, 0.8, 0.1, 0.2], [True, True, False, False]) == 1.0
    assert similarity_auc([0.1, 0.2, 0.9, 0.8], [True, True, False, False]) == 0.0
    assert similarity_auc([0.5, 0.5], [True, False]) == 0.5  # a tie counts one half


def _finished(root: Path, name: str, recalls: list[float], val_after_10: float) -> None:
    out = root / name
    out.mkdir(parents=True)
    fields = [
        {
            "field": f"f{i}",
            "recall_at_1": r,
            "row_recall_at_1": r - 0.1,
            "headland_recall_at_1": r + 0.1,
            "row_queries": 10,
            "headland_queries": 5,
            "similarity_auc": 0.6,
        }
        for i, r in enumerate(recalls)
    ]
    result = {"variant": {}, "tuples": 19_200, "training_seconds": 960.0, "fields": fields}
    (out / RESULT_FILE).write_text(json.dumps(result))
    rows = [f"{e},0.5,0.001,32.0,40,0.5,{val_after_10 if e == 9 else ''}" for e in range(12)]
    header = "epoch,loss,lr,seconds,steps,triplet_loss,val_recall_at_1"
    (out / "metrics.csv").write_text("\n".join([header, *rows]) + "\n")


def test_summary_means_the_fields_and_the_table_gives_the_seed_spread(tmp_path: Path) -> None:
    _finished(tmp_path, "base-s0", [0.30, 0.40], 0.25)
    _finished(tmp_path, "base-s1", [0.40, 0.50], 0.30)
    rows = summarise(tmp_path)
    assert [r["name"] for r in rows] == ["base-s0", "base-s1"]
    assert rows[0]["recall_at_1"] == pytest.approx(0.35)
    assert rows[1]["val_recall_at_1_after_10_epochs"] == pytest.approx(0.30)
    assert rows[0]["tuples_per_second"] == pytest.approx(20.0)
    table = markdown_table(rows)
    assert "| **base, 2 seeds** | mean ± sd | 40.0 ± 7.1 |" in table


def test_every_variant_changes_one_setting_or_the_seed() -> None:
    names = [v.name for v in VARIANTS]
    assert len(names) == len(set(names))
    for variant in VARIANTS:
        if variant.setting in ("base", "slc"):
            assert variant.seed in (0, 1, 2)
        else:
            assert variant.seed == 0 and len(variant.overrides) == 1


def test_similarity_auc_is_undefined_without_both_outcomes() -> None:
    import math

    assert math.isnan(similarity_auc([0.5, 0.7], [True, True]))
