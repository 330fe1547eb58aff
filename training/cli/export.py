"""``pnpgap export``: checkpoint -> ``model.onnx`` + ``model.json`` (SLC head stripped).

torch and the ``export`` package are imported inside the command body only: the rest of the
CLI, and every robot, runs without torch.
"""

from __future__ import annotations

import logging
from pathlib import Path

import typer
from pnpgap.training.cli._torch_side import EXPORT_HINT, import_torch_side

from pnpgap_infer.cli.app import app

logger = logging.getLogger(__name__)

_PRECISIONS = ("fp32", "int8")


def _check_precision(value: str) -> str:
    if value not in _PRECISIONS:
        raise typer.BadParameter(
            f"{value!r} is not available; choose one of {', '.join(_PRECISIONS)} "
            "(fp16 is not offered: onnxruntime has no fast fp16 CPU kernels on x86)"
        )
    return value


def _check_output(value: Path | None) -> Path | None:
    if value is not None and value.suffix != ".onnx":
        raise typer.BadParameter(f"{value}: the model file must end in .onnx (sidecar: .json)")
    return value


def _paths(checkpoint: Path, output: Path | None, precision: str) -> tuple[Path, Path | None]:
    """(fp32 path, int8 path or None). With int8, ``-o`` names the int8 file and the fp32
    reference goes beside it: ``model.int8.onnx`` -> ``model.onnx``, ``x.onnx`` -> ``x.fp32.onnx``.
    """
    if precision == "fp32":
        return (output or checkpoint.with_suffix(".onnx")), None
    if output is None:
        return checkpoint.with_suffix(".onnx"), checkpoint.with_suffix(".int8.onnx")
    stem = output.name[: -len(".onnx")]
    if stem.endswith(".int8"):
        return output.with_name(stem[: -len(".int8")] + ".onnx"), output
    return output.with_name(stem + ".fp32.onnx"), output


@app.command("export")
def export_command(
    checkpoint: Path = typer.Argument(
        ...,
        exists=True,
        file_okay=True,
        dir_okay=False,
        readable=True,
        help="Checkpoint from 'pnpgap train' or in the authors' layout.",
    ),
    output: Path | None = typer.Option(
        None,
        "--output",
        "-o",
        callback=_check_output,
        help="ONNX file to write (default: the checkpoint's name with .onnx / .int8.onnx).",
    ),
    precision: str = typer.Option(
        "fp32",
        "--precision",
        callback=_check_precision,
        help="fp32, or int8 (also writes the fp32 reference; needs --held-out).",
    ),
    held_out: Path | None = typer.Option(
        None,
        "--held-out",
        exists=True,
        file_okay=False,
        dir_okay=True,
        help="int8 only: sequence not used in training; Recall@1 must stay within 1 point.",
    ),
    calibration: Path | None = typer.Option(
        None,
        "--calibration",
        exists=True,
        file_okay=False,
        dir_okay=True,
        help="int8 only: sequence whose scans calibrate activation ranges (default: held-out).",
    ),
) -> None:
    """Export the descriptor network of a checkpoint to ONNX, check parity, write the sidecar.

    The SLC head is left out; BatchNorm is folded; torch and onnxruntime must agree within
    1e-4 on random scans or nothing is written. An int8 model is kept only when its Recall@1
    on the held-out sequence is within 1 percentage point of fp32.

    Examples:

        pnpgap export runs/horto/best.pt -o model.onnx

        pnpgap export authors_checkpoint.pth

        pnpgap export best.pt -o model.int8.onnx --precision int8 --held-out data/SJ23
    """
    from rich.console import Console
    from rich.table import Table

    if precision == "int8" and held_out is None:
        raise typer.BadParameter(
            "--precision int8 needs --held-out SEQUENCE", param_hint="--held-out"
        )
    if precision == "fp32" and (held_out is not None or calibration is not None):
        raise typer.BadParameter(
            "--held-out/--calibration only apply to --precision int8", param_hint="--held-out"
        )
    onnx_export = import_torch_side(
        "pnpgap.export.onnx_export", what="pnpgap export", hint=EXPORT_HINT
    )

    from pnpgap_infer.meta import read_model_meta

    fp32_path, int8_path = _paths(checkpoint, output, precision)
    out_path = onnx_export.export_checkpoint(checkpoint, fp32_path)
    rows: list[tuple[str, str]] = []
    if int8_path is not None and held_out is not None:
        quantize = import_torch_side(
            "pnpgap.export.quantize", what="pnpgap export", hint=EXPORT_HINT
        )
        report = quantize.quantize_int8(out_path, held_out, int8_path, calibration=calibration)
        rows += [
            ("fp32 reference", str(out_path)),
            (
                f"Recall@1 on {report.sequence}",
                f"fp32 {report.recall_at_1_fp32:.2%}, int8 {report.recall_at_1_int8:.2%} "
                f"({report.num_queries} queries, drop {report.drop_pp:.2f} points)",
            ),
        ]
        out_path = report.path
    meta = read_model_meta(out_path)
    table = Table(title=f"exported {out_path}", show_header=False)
    table.add_column("field", style="bold")
    table.add_column("value")
    parity = read_model_meta(fp32_path).parity_max_abs_error
    rows = [
        ("model", f"{meta.model_kind} ({meta.extra.get('layout', '?')} layout, {meta.precision})"),
        ("descriptor", f"{meta.descriptor_dim}-d, {meta.num_points} points per scan"),
        ("SLC in training", "yes (head stripped)" if meta.slc_trained else "no"),
        ("parity max |torch - ort| (fp32)", f"{parity:.2e}" if parity is not None else "n/a"),
        *rows,
        ("onnx size", f"{out_path.stat().st_size / 1024:.1f} KiB"),
        ("checkpoint size", f"{checkpoint.stat().st_size / 1024:.1f} KiB"),
        ("onnx sha256", meta.onnx_sha256),
        ("checkpoint sha256", meta.checkpoint_sha256 or "n/a"),
        ("sidecar", str(out_path.with_suffix(".json"))),
    ]
    for field, value in rows:
        table.add_row(field, value)
    Console().print(table)
