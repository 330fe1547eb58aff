"""The whole export chain behind ``pnpgap export``: checkpoint -> fp32 ONNX -> optional int8.

File naming lives here so scripts and the command agree: fp32 goes to ``-o`` or beside the
checkpoint; with int8, ``-o`` names the int8 file and the fp32 reference goes beside it. That
reference path was never asked for, so a model already there from another checkpoint is never
replaced (maps built with it would stop loading): the export stops and says so. torch is
imported only when :func:`export_model` runs, so the request checks work without it.

``auto`` exports both, times them on this machine (:mod:`.speed`) and deploys the faster one
that passed the recall gate; both sidecars record the choice and the figures.

int8 calibration uses training scans: ``--calibration``, else the first training sequence the
checkpoint's config names that exists here; never the held-out sequence unless asked for.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from pnpgap_infer.errors import ModelFileError, PnpgapError
from pnpgap_infer.meta import (
    ModelMeta,
    file_sha256,
    meta_path_for,
    read_model_meta,
    write_model_meta,
)

if TYPE_CHECKING:
    from .quantize import QuantizeReport

__all__ = [
    "EXPORT_PRECISIONS",
    "ExportResult",
    "check_export_request",
    "export_model",
    "export_paths",
]

#: What ``pnpgap export --precision`` offers: ``auto`` measures fp32 against int8 here and
#: deploys the faster one that keeps recall. fp16 and bf16 are not offered: onnxruntime has no
#: fp16/bf16 CPU kernels for these convolutions on x86 without AVX-512 FP16/BF16 (it casts back
#: to fp32 kernels), so they would not be faster on the robots this targets.
EXPORT_PRECISIONS = ("fp32", "int8", "auto")
_REDUCED = ("int8", "auto")


@dataclass(frozen=True)
class ExportResult:
    """What an export wrote.

    Attributes:
        model_path: the file to deploy (the int8 one when int8 was asked for; with auto, the
            one measured faster here that passed the recall gate).
        fp32_path: the fp32 model (the same file as ``model_path`` for an fp32 export).
        meta: the sidecar of ``model_path``.
        fp32_parity: max |torch - onnxruntime| of the fp32 export.
        checkpoint: the source checkpoint.
        quantize: the int8 recall check, or None for fp32.
    """

    model_path: Path
    fp32_path: Path
    meta: ModelMeta
    fp32_parity: float | None
    checkpoint: Path
    quantize: QuantizeReport | None = None

    @property
    def sidecar_path(self) -> Path:
        """The ``.json`` beside ``model_path``."""
        return meta_path_for(self.model_path)


def check_export_request(
    precision: str, output: Path | None, held_out: Path | None, calibration: Path | None
) -> None:
    """Refuse impossible combinations before any work (ValueError with the option named).

    Raises:
        ValueError: unknown precision, an output not ending in ``.onnx``, int8 without a
            held-out sequence, or held-out/calibration given for fp32.
    """
    if precision not in EXPORT_PRECISIONS:
        raise ValueError(
            f"--precision {precision!r} is not available; choose one of "
            f"{', '.join(EXPORT_PRECISIONS)} (fp16 is not offered: onnxruntime has no fast fp16 "
            "CPU kernels on x86)"
        )
    if output is not None and output.suffix != ".onnx":
        raise ValueError(f"--output {output}: the model file must end in .onnx (sidecar: .json)")
    if precision in _REDUCED and held_out is None:
        raise ValueError(f"--precision {precision} needs --held-out SEQUENCE")
    if precision == "fp32" and (held_out is not None or calibration is not None):
        raise ValueError("--held-out/--calibration only apply to --precision int8 or auto")


def export_paths(checkpoint: Path, output: Path | None, precision: str) -> tuple[Path, Path | None]:
    """(fp32 path, int8 path or None) for a request.

    fp32: ``output`` or ``<checkpoint stem>.onnx``. int8: ``output`` or
    ``<checkpoint stem>.int8.onnx``, with the fp32 reference beside it
    (``model.int8.onnx`` -> ``model.onnx``, ``x.onnx`` -> ``x.fp32.onnx``). auto: fp32 at
    ``output`` or ``<checkpoint stem>.onnx``, int8 beside it as ``<stem>.int8.onnx``.
    """
    if precision == "auto":
        fp32 = output or checkpoint.with_suffix(".onnx")
        return fp32, fp32.with_name(fp32.name[: -len(".onnx")] + ".int8.onnx")
    if precision == "fp32":
        return (output or checkpoint.with_suffix(".onnx")), None
    if output is None:
        return checkpoint.with_suffix(".onnx"), checkpoint.with_suffix(".int8.onnx")
    stem = output.name[: -len(".onnx")]
    if stem.endswith(".int8"):
        return output.with_name(stem[: -len(".int8")] + ".onnx"), output
    return output.with_name(stem + ".fp32.onnx"), output


def _check_reference_path(fp32_path: Path, checkpoint: Path) -> None:
    """Refuse to replace a model of another checkpoint at the implicit fp32 reference path."""
    if not fp32_path.exists():
        return
    try:
        existing = read_model_meta(fp32_path, verify_hash=False).checkpoint_sha256
    except PnpgapError:
        existing = None
    if existing is not None and existing == file_sha256(checkpoint):
        return  # a re-export of the same checkpoint
    found = f"checkpoint sha256 {existing[:12]}" if existing else "no readable sidecar"
    raise ModelFileError(
        f"{fp32_path}: the int8 export writes its fp32 reference here, but this file holds "
        f"another model ({found}; this checkpoint is {checkpoint}); move it away or choose "
        "another -o so the reference lands elsewhere"
    )


def _training_calibration(checkpoint: Path) -> Path:
    """The first training sequence of the checkpoint's config that exists on this machine."""
    from pnpgap.training.checkpoint import load_checkpoint
    from pnpgap.training.config import config_from_dict
    from pnpgap.training.sequences import list_sequences

    train_config = load_checkpoint(checkpoint).train_config
    candidates: list[Path] = []
    if train_config:
        data = config_from_dict(train_config, str(checkpoint)).data
        candidates = [p for p in data.sequence_paths("train") if p.is_dir()]
    for entry in candidates:
        try:
            found: Path = list_sequences(entry)[0]
            return found
        except PnpgapError:
            continue
    raise ValueError(
        f"--precision int8 needs --calibration SEQUENCE (training scans): {checkpoint} names "
        "no training sequence that exists here"
    )


def _record_choice(fp32_path: Path, report: QuantizeReport) -> None:
    """Write the measured choice into the fp32 sidecar too (the int8 one already has it)."""
    meta = read_model_meta(fp32_path)
    choice = {**report.speed, "int8_file": report.path.name, "recall_drop_pp": report.drop_pp}
    write_model_meta(
        dataclasses.replace(meta, extra={**meta.extra, "precision_choice": choice}), fp32_path
    )


def export_model(
    checkpoint: str | Path,
    output: str | Path | None = None,
    *,
    precision: str = "fp32",
    held_out: str | Path | None = None,
    calibration: str | Path | None = None,
    calibrate_on_held_out: bool = False,
    show_progress: bool = False,
    num_points: int | None = None,
) -> ExportResult:
    """Export a checkpoint's descriptor network; with int8, also quantise and check recall.

    Args:
        checkpoint: a ``pnpgap train`` checkpoint or one in the authors' layout.
        output: the ``.onnx`` to write (see :func:`export_paths` for the defaults).
        precision: ``"fp32"`` or ``"int8"``.
        held_out: int8 only: a sequence not used in training; Recall@1 must hold on it.
        calibration: int8 only: sequence whose scans set activation ranges (default: the
            checkpoint's first training sequence found here).
        calibrate_on_held_out: int8 only: allow ``calibration`` to be ``held_out`` itself.
        show_progress: progress bars during the int8 recall check.
        num_points: points per scan at inference (default: the training count).

    Raises:
        ValueError: see :func:`check_export_request`.
        ModelFileError: unreadable checkpoint, or the int8 export's fp32 reference path
            holds a model of another checkpoint. ModelContractError: failed parity or int8
            check (nothing is left at the failing path).
    """
    from .onnx_export import export_checkpoint

    checkpoint = Path(checkpoint)
    out = Path(output) if output is not None else None
    held = Path(held_out) if held_out is not None else None
    calib = Path(calibration) if calibration is not None else None
    check_export_request(precision, out, held, calib)
    fp32_path, int8_path = export_paths(checkpoint, out, precision)
    if int8_path is not None:
        if precision == "int8" or out is None:
            _check_reference_path(fp32_path, checkpoint)
        if calib is None and not calibrate_on_held_out:
            calib = _training_calibration(checkpoint)
    written = export_checkpoint(checkpoint, fp32_path, num_points=num_points)
    fp32_parity = read_model_meta(written).parity_max_abs_error
    report = None
    if int8_path is not None and held is not None:
        from .quantize import quantize_int8

        report = quantize_int8(
            written,
            held,
            int8_path,
            calibration=calib,
            calibrate_on_held_out=calibrate_on_held_out,
            show_progress=show_progress,
        )
        _record_choice(fp32_path, report)
        deploy_int8 = precision == "int8" or report.recommended == "int8"
        written = report.path if deploy_int8 else fp32_path
    return ExportResult(
        model_path=written,
        fp32_path=fp32_path,
        meta=read_model_meta(written),
        fp32_parity=fp32_parity,
        checkpoint=checkpoint,
        quantize=report,
    )
