"""``pnpgap eval``: the paper's retrieval protocol on sequences, from ONNX models or checkpoints."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import TYPE_CHECKING

import typer
from pnpgap.training.cli._torch_side import import_torch_side

from pnpgap_infer.cli.app import app

if TYPE_CHECKING:
    from pnpgap.training.evaluation.runner import Embedder

logger = logging.getLogger(__name__)


def _positive(value: int | None) -> int | None:
    if value is not None and value < 1:
        raise typer.BadParameter(f"must be >= 1, got {value}")
    return value


def _non_negative(value: int | None) -> int | None:
    if value is not None and value < 0:
        raise typer.BadParameter(f"must be >= 0, got {value}")
    return value


def _radius(value: float) -> float:
    if not value > 0:
        raise typer.BadParameter(f"must be > 0 metres, got {value}")
    return value


def _folds(values: list[str]) -> list[tuple[str, Path]]:
    """``SEQ=MODEL`` pairs; each model file must exist and each sequence appear once."""
    pairs: list[tuple[str, Path]] = []
    for value in values:
        name, sep, path = value.partition("=")
        if not sep or not name or not path:
            raise typer.BadParameter(f"expected SEQ=MODEL, got {value!r}")
        if not Path(path).is_file():
            raise typer.BadParameter(f"{path}: model file not found (in {value!r})")
        if name in dict(pairs):
            raise typer.BadParameter(f"sequence {name!r} given twice")
        pairs.append((name, Path(path)))
    return pairs


def _check_folds(values: list[str]) -> list[str]:
    _folds(values)
    return values


def _load_embedder(path: Path, name: str, *, device: str, threads: int | None) -> Embedder:
    """``.onnx`` through the torch-free runtime; anything else as a torch checkpoint."""
    from pnpgap.training.evaluation.runner import onnx_embedder

    if path.suffix == ".onnx":
        return onnx_embedder(path, name=name, threads=threads)
    evaluate = import_torch_side("pnpgap.training.evaluate", what=f"{path}: a torch checkpoint")
    embedder: Embedder = evaluate.checkpoint_embedder(path, name=name, device=device)
    return embedder


def _unique_names(paths: list[Path]) -> list[str]:
    """File stems as run names; clashing stems get their parent folder prepended."""
    stems = [p.stem for p in paths]
    return [f"{p.parent.name}/{p.stem}" if stems.count(p.stem) > 1 else p.stem for p in paths]


def _write_json(path: Path, payload: object) -> Path:
    from pnpgap_infer.atomic import write_text_atomic

    return write_text_atomic(path, json.dumps(payload, indent=2))


@app.command("eval")
def eval_command(
    sequences: list[Path] = typer.Argument(
        ..., exists=True, file_okay=False, help="Sequence folders or dataset roots."
    ),
    checkpoint: list[Path] = typer.Option(
        [], "--checkpoint", exists=True, dir_okay=False, help="Torch checkpoint (repeatable)."
    ),
    model: list[Path] = typer.Option(
        [], "--model", exists=True, dir_okay=False, help="Exported model.onnx (repeatable)."
    ),
    fold: list[str] = typer.Option(
        [],
        "--fold",
        callback=_check_folds,
        help="SEQ=MODEL: held-out sequence SEQ with its fold's checkpoint or .onnx "
        "(leave-one-sequence-out; repeat for every sequence).",
    ),
    fold_name: str = typer.Option("cross-validation", "--fold-name", help="Run name of --fold."),
    window_frames: int | None = typer.Option(
        None,
        "--window-frames",
        callback=_non_negative,
        help="Recent frames excluded from a query's database (default: sequence's own, else 600).",
    ),
    radius_m: float = typer.Option(
        10.0, "--radius", callback=_radius, help="True-positive radius (m)."
    ),
    top_k: int = typer.Option(
        25, "--top-k", callback=_positive, help="Length of the Recall@k curve."
    ),
    no_segments: bool = typer.Option(
        False, "--no-segments", help="No same-segment rule (KITTI, cross-domain)."
    ),
    json_path: Path | None = typer.Option(
        None, "--json", dir_okay=False, help="Write results as JSON."
    ),
    plots: Path | None = typer.Option(
        None, "--plots", file_okay=False, help="Write PNG plots here."
    ),
    batch_size: int = typer.Option(
        16, "--batch-size", callback=_positive, help="Scans per model call."
    ),
    threads: int | None = typer.Option(None, "--threads", callback=_positive, help="ONNX threads."),
    device: str = typer.Option(
        "cpu", "--device", help="Torch device for --checkpoint (cpu, cuda)."
    ),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Progress bars."),
) -> None:
    """Recall@1, Recall@1%, the authors' Recall@max(25,1%), the Recall@k curve and per-segment
    Recall@1 of each model on each sequence (database = scans before the query minus the
    window; true positive = within the radius and in the query's segment).

    Examples:

        pnpgap eval data/synth/seq0 --model model.onnx

        pnpgap eval HORTO-3DLM/ON22 --checkpoint best.pt --model model.onnx --plots plots/

        pnpgap eval kitti/00 kitti/05 --model model.onnx --no-segments --json kitti.json

        pnpgap eval data/ --fold a=runs/a/best.pt --fold b=runs/b/best.pt
    """
    if bool(fold) == bool(checkpoint or model):
        raise typer.BadParameter(
            "give at least one --checkpoint or --model, or --fold SEQ=MODEL for every held-out "
            "sequence (not both)",
            param_hint="--model",
        )
    from pnpgap.training.evaluation.report import fold_table, print_results
    from pnpgap.training.evaluation.runner import (
        evaluate_folds,
        evaluate_runs,
        expand_sequences,
        summarize_runs,
    )
    from rich.console import Console

    console = Console()
    loaded = expand_sequences(sequences)
    use_segments = not no_segments
    if fold:
        fold_embedders = {
            seq_name: _load_embedder(path, fold_name, device=device, threads=threads)
            for seq_name, path in _folds(fold)
        }
        results = evaluate_folds(
            loaded,
            fold_embedders,
            window_frames=window_frames,
            radius_m=radius_m,
            top_k=top_k,
            use_segments=use_segments,
            batch_size=batch_size,
            show_progress=progress,
        )
        runs = {fold_name: results}
        sources = {f"{fold_name}[{k}]": e.source for k, e in fold_embedders.items()}
    else:
        paths = [*checkpoint, *model]
        embedders = [
            _load_embedder(path, name, device=device, threads=threads)
            for path, name in zip(paths, _unique_names(paths), strict=True)
        ]
        runs = evaluate_runs(
            embedders,
            loaded,
            window_frames=window_frames,
            radius_m=radius_m,
            top_k=top_k,
            use_segments=use_segments,
            batch_size=batch_size,
            show_progress=progress,
        )
        sources = {e.name: e.source for e in embedders}
    for seq in loaded:
        console.rule(f"{seq.name} ({len(seq)} scans)")
        print_results({run: folds[seq.name] for run, folds in runs.items()}, console=console)
    if len(loaded) > 1:
        console.print(fold_table(runs))
    if json_path is not None:
        payload = summarize_runs(runs, include_matches=True)
        payload["settings"] = {
            "window_frames": window_frames,
            "radius_m": radius_m,
            "top_k": top_k,
            "use_segments": use_segments,
            "models": sources,
        }
        console.print(f"wrote {_write_json(json_path, payload)}")
    if plots is not None:
        from pnpgap.training.evaluation.plots import (
            plot_recall_curves,
            plot_segment_recall,
            plot_trajectory_matches,
        )

        for seq in loaded:
            per_run = {run: folds[seq.name] for run, folds in runs.items()}
            written = [
                plot_recall_curves(per_run, plots / f"{seq.name}_recall.png", title=seq.name),
                plot_segment_recall(per_run, plots / f"{seq.name}_segments.png", title=seq.name),
            ]
            for index, (run, result) in enumerate(per_run.items()):
                written.append(
                    plot_trajectory_matches(
                        seq.positions,
                        seq.segments,
                        result,
                        plots / f"{seq.name}_matches_{index}.png",
                        title=f"{seq.name} {run}",
                    )
                )
            console.print(f"wrote {', '.join(str(p) for p in written)}")
