"""Which training settings give the default model a descriptor that separates places? Measured.

Every variant changes one setting of the default model's recipe (``--preset cpu-small`` +
``scripts/default_model.yaml``, no SLC) and trains for the same number of tuples from the same
initialisation seed; the base recipe and SLC are trained over three seeds, which gives the spread
that a one-setting difference has to beat. Each run is then measured on the validation fields
(never the test fields): Recall@1 of row and of headland queries, and how well the top-1
similarity separates true from false matches (ROC AUC; 0.5 = no separation).

Runs are resumable (``pnpgap train --resume``) and finished runs are skipped, so the study can be
split over workers (``--worker 0/2`` and ``--worker 1/2`` in two processes) and restarted.

Usage::

    python -m benchmarks.training_study --data runs/default --out runs/study --worker 0/2
    python -m benchmarks.training_study --data runs/default --out runs/study --report
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
from rich.console import Console
from rich.table import Table

REPO = Path(__file__).resolve().parents[1]
RECIPE = REPO / "scripts" / "default_model.yaml"
RESULT_FILE = "study_result.json"
EPOCHS = 30  # x 640 tuples = 19,200 tuples per run (the shipped model saw about 26k)


@dataclass(frozen=True)
class Variant:
    """One training run of the study: a name, its overrides and whether SLC is on."""

    name: str
    overrides: tuple[str, ...] = ()
    slc: bool = False
    seed: int = 0
    setting: str = "base"  # the setting this variant changes (the table's grouping)
    epochs: int = EPOCHS


VARIANTS: tuple[Variant, ...] = (
    *(Variant(f"base-s{seed}", seed=seed) for seed in (0, 1, 2)),
    *(
        Variant(f"slc-s{seed}", ("data.segment_labels=shared",), slc=True, seed=seed, setting="slc")
        for seed in (0, 1, 2)
    ),
    Variant("margin-0.25", ("loss.margin=0.25",), setting="margin"),
    Variant("margin-1.0", ("loss.margin=1.0",), setting="margin"),
    Variant("lr-3e-4", ("train.lr=0.0003",), setting="learning rate"),
    Variant("lr-3e-3", ("train.lr=0.003",), setting="learning rate"),
    Variant("negatives-4", ("loss.pool_negatives=4",), setting="negatives"),
    Variant(
        "schedule-mean-10", ("loss.mean_negative_epochs=10",), setting="hard-negative schedule"
    ),
    Variant("rotation-none", ("data.rotation=none",), setting="rotation"),
    Variant("points-4096", ("data.num_points=4096",), setting="points"),
    Variant("points-10000", ("data.num_points=10000",), setting="points"),
    # 10,000 points cost about 5x per tuple: a shorter run, compared with the others' figures
    # after the same 10 epochs (their metrics.csv) in the table's short-budget column.
    Variant("points-10000-10ep", ("data.num_points=10000",), setting="points", epochs=10),
)
# What the base recipe sets for each studied setting (the table's "base" row of each group).
BASE_VALUES = {
    "margin": "0.5",
    "learning rate": "1e-3",
    "negatives": "pool 0 (in-batch only)",
    "hard-negative schedule": "hardest from epoch 0",
    "rotation": "continuous",
    "points": "2048",
}


@dataclass(frozen=True)
class FieldScores:
    """One run's figures on one validation field."""

    field: str
    recall_at_1: float
    row_recall_at_1: float
    headland_recall_at_1: float
    row_queries: int
    headland_queries: int
    similarity_auc: float


def _folders(root: Path) -> list[Path]:
    return sorted(p for p in root.iterdir() if p.is_dir())


def _train_command(variant: Variant, data: Path, out: Path, cache: Path) -> list[str]:
    command = [
        sys.executable,
        "-m",
        "pnpgap.training",
        "--preset",
        "cpu-small",
        "--config",
        str(RECIPE),
        "--out",
        str(out),
        "--set",
        f"train.epochs={variant.epochs}",
        "--set",
        "train.patience=0",
        "--set",
        "train.eval_every=5",
        "--set",
        "train.threads=1",
        "--set",
        f"train.seed={variant.seed}",
        "--set",
        f"data.cache_dir={cache}",
        "--set",
        "train.show_progress=false",
    ]
    for override in variant.overrides:
        command += ["--set", override]
    if not variant.slc:
        command.append("--no-slc")
    for folder in _folders(data / "train"):
        command += ["--data", str(folder)]
    for folder in _folders(data / "val"):
        command += ["--val", str(folder)]
    if (out / "last.pt").is_file():
        command.append("--resume")
    return command


def similarity_auc(similarities: npt.ArrayLike, is_true: npt.ArrayLike) -> float:
    """ROC AUC of the top-1 similarity as a true-match score (ties count one half)."""
    scores = np.asarray(similarities, dtype=np.float64)
    labels = np.asarray(is_true, dtype=bool)
    positives, negatives = scores[labels], scores[~labels]
    if positives.size == 0 or negatives.size == 0:
        return float("nan")
    greater = (positives[:, None] > negatives[None, :]).mean()
    ties = (positives[:, None] == negatives[None, :]).mean()
    return float(greater + 0.5 * ties)


def score_checkpoint(checkpoint: Path, val_root: Path) -> list[FieldScores]:
    """Recall@1 (rows, headlands) and similarity separation of one checkpoint per val field."""
    from pnpgap.training.evaluate import checkpoint_embedder
    from pnpgap.training.evaluation.runner import compute_descriptors, evaluate_sequence
    from pnpgap.training.sequences import SYNTH_INFO_FILE, load_sequence

    embedder = checkpoint_embedder(checkpoint)
    scores: list[FieldScores] = []
    for folder in _folders(val_root):
        sequence = load_sequence(folder)
        descriptors = compute_descriptors(sequence, embedder)
        result = evaluate_sequence(sequence, embedder, descriptors=descriptors)
        names = json.loads((sequence.root / SYNTH_INFO_FILE).read_text(encoding="utf-8"))[
            "segment_names"
        ]
        headland_labels = {i for i, name in enumerate(names) if str(name).startswith("headland")}
        queries = np.asarray(result.query_indices, dtype=np.int64)
        top1 = np.asarray(result.top1_indices, dtype=np.int64)
        correct = np.asarray(result.top1_is_true, dtype=bool)
        is_headland = np.isin(sequence.segments[queries], list(headland_labels))
        similarity = np.einsum("ij,ij->i", descriptors[queries], descriptors[top1])

        scores.append(
            FieldScores(
                field=folder.name,
                recall_at_1=float(result.recall_at_1),
                row_recall_at_1=_rate(correct, ~is_headland),
                headland_recall_at_1=_rate(correct, is_headland),
                row_queries=int((~is_headland).sum()),
                headland_queries=int(is_headland.sum()),
                similarity_auc=similarity_auc(similarity, correct),
            )
        )
    return scores


def _rate(correct: npt.NDArray[np.bool_], mask: npt.NDArray[np.bool_]) -> float:
    return float(correct[mask].mean()) if mask.any() else float("nan")


SHORT_EPOCHS = 10  # the short-budget column: validation Recall@1 after this many epochs


def _val_recall_after(out: Path, epochs: int) -> float:
    """The trainer's own validation Recall@1 (mean over the val fields) after ``epochs``."""
    with (out / "metrics.csv").open(encoding="utf-8") as handle:
        for row in csv.DictReader(handle):
            if int(row["epoch"]) == epochs - 1 and row.get("val_recall_at_1"):
                return float(row["val_recall_at_1"])
    return float("nan")


def _training_seconds(out: Path) -> float:
    with (out / "metrics.csv").open(encoding="utf-8") as handle:
        return float(sum(float(row["seconds"]) for row in csv.DictReader(handle)))


def run_variant(variant: Variant, data: Path, root: Path, console: Console) -> None:
    """Train one variant (resuming) and score its best checkpoint, unless already done."""
    out = root / variant.name
    if (out / RESULT_FILE).is_file():
        return
    out.mkdir(parents=True, exist_ok=True)
    console.print(f"[bold]{variant.name}[/bold]: training ({variant.epochs} epochs)")
    started = time.perf_counter()
    with (out / "train.log").open("a", encoding="utf-8") as log:
        subprocess.run(
            _train_command(variant, data, out, root / "cache"),
            check=True,
            stdout=log,
            stderr=subprocess.STDOUT,
            env={**os.environ, "OMP_NUM_THREADS": "1"},
        )
    console.print(f"{variant.name}: trained in {time.perf_counter() - started:.0f} s; scoring")
    fields = score_checkpoint(out / "best.pt", data / "val")
    result = {
        "variant": asdict(variant),
        "tuples": variant.epochs * 640,
        "training_seconds": _training_seconds(out),
        "fields": [asdict(f) for f in fields],
    }
    (out / RESULT_FILE).write_text(json.dumps(result, indent=2), encoding="utf-8")


def _mean(values: Sequence[float]) -> float:
    finite = [v for v in values if np.isfinite(v)]
    return float(np.mean(finite)) if finite else float("nan")


def summarise(root: Path) -> list[dict[str, object]]:
    """One row per finished variant: means over the validation fields."""
    rows: list[dict[str, object]] = []
    for variant in VARIANTS:
        path = root / variant.name / RESULT_FILE
        if not path.is_file():
            continue
        result = json.loads(path.read_text(encoding="utf-8"))
        fields = result["fields"]
        rows.append(
            {
                "name": variant.name,
                "setting": variant.setting,
                "seed": variant.seed,
                "recall_at_1": _mean([f["recall_at_1"] for f in fields]),
                "row_recall_at_1": _mean([f["row_recall_at_1"] for f in fields]),
                "headland_recall_at_1": _mean([f["headland_recall_at_1"] for f in fields]),
                "similarity_auc": _mean([f["similarity_auc"] for f in fields]),
                "per_field": {f["field"]: f["recall_at_1"] for f in fields},
                "val_recall_at_1_after_10_epochs": _val_recall_after(
                    root / variant.name, SHORT_EPOCHS
                ),
                "tuples_per_second": result["tuples"] / max(result["training_seconds"], 1e-9),
            }
        )
    return rows


def _percent(value: object) -> str:
    number = float(value)  # type: ignore[arg-type]
    return "-" if not np.isfinite(number) else f"{100 * number:.1f}"


def markdown_table(rows: Sequence[dict[str, object]]) -> str:
    """The study table, with the mean and spread of the seeded groups (base, SLC)."""
    lines = [
        "| run | setting | val R@1 | rows R@1 | headlands R@1 | similarity AUC | val R@1 after "
        "10 epochs | tuples/s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        lines.append(
            f"| {row['name']} | {row['setting']} | {_percent(row['recall_at_1'])} | "
            f"{_percent(row['row_recall_at_1'])} | {_percent(row['headland_recall_at_1'])} | "
            f"{float(row['similarity_auc']):.3f} | "  # type: ignore[arg-type]
            f"{_percent(row['val_recall_at_1_after_10_epochs'])} | "
            f"{float(row['tuples_per_second']):.0f} |"  # type: ignore[arg-type]
        )
    for group in ("base", "slc"):
        members = [r for r in rows if r["setting"] == group]
        if len(members) > 1:
            values = {
                key: [float(r[key]) for r in members]  # type: ignore[arg-type]
                for key in ("recall_at_1", "row_recall_at_1", "headland_recall_at_1")
            }
            lines.append(
                f"| **{group}, {len(members)} seeds** | mean ± sd | "
                + " | ".join(
                    f"{100 * np.mean(v):.1f} ± {100 * np.std(v, ddof=1):.1f}"
                    for v in values.values()
                )
                + " | | | |"
            )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="root with train/ and val/")
    parser.add_argument("--out", type=Path, required=True, help="the study's run folders")
    parser.add_argument("--worker", default="0/1", help="i/n: run every n-th variant from i")
    parser.add_argument("--only", nargs="*", default=None, help="variant names to run, in order")
    parser.add_argument("--report", action="store_true", help="only print/write the table")
    args = parser.parse_args(argv)
    console = Console()
    if not args.report:
        index, count = (int(part) for part in args.worker.split("/"))
        chosen = [v for i, v in enumerate(VARIANTS) if i % count == index]
        if args.only:
            by_name = {v.name: v for v in VARIANTS}
            chosen = [by_name[name] for name in args.only]  # in the order given
        for variant in chosen:
            run_variant(variant, args.data, args.out, console)
    rows = summarise(args.out)
    table = Table(title="training study (validation fields)")
    for column in ("run", "setting", "val R@1", "rows", "headlands", "AUC", "tuples/s"):
        table.add_column(column)
    for row in rows:
        table.add_row(
            str(row["name"]),
            str(row["setting"]),
            _percent(row["recall_at_1"]),
            _percent(row["row_recall_at_1"]),
            _percent(row["headland_recall_at_1"]),
            f"{float(row['similarity_auc']):.3f}",  # type: ignore[arg-type]
            f"{float(row['tuples_per_second']):.0f}",  # type: ignore[arg-type]
        )
    console.print(table)
    (args.out / "study.md").write_text(markdown_table(rows) + "\n", encoding="utf-8")
    (args.out / "study.json").write_text(json.dumps(rows, indent=2), encoding="utf-8")


if __name__ == "__main__":
    main()
