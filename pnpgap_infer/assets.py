"""Where the shipped default model lives: ``pnpgap_infer/assets/default.onnx`` + ``.json``."""

from __future__ import annotations

from pathlib import Path

from .errors import ModelFileError

__all__ = ["ASSETS_DIR", "DEFAULT_MODEL_NAME", "default_model_path"]

ASSETS_DIR = Path(__file__).resolve().parent / "assets"
DEFAULT_MODEL_NAME = "default.onnx"


def default_model_path() -> Path:
    """Path of the default model shipped inside the package.

    Returns:
        ``.../pnpgap_infer/assets/default.onnx``; its sidecar ``default.json`` sits beside it.

    Raises:
        ModelFileError: the model or its sidecar is not installed (e.g. a source checkout
            before a model was trained and exported); the message says how to get one.
    """
    path = ASSETS_DIR / DEFAULT_MODEL_NAME
    missing = [p for p in (path, path.with_suffix(".json")) if not p.is_file()]
    if missing:
        raise ModelFileError(
            f"{missing[0]}: the default model is not installed with this pnpgap; pass a model "
            "explicitly (--model model.onnx / PlaceRecognizer('model.onnx')), e.g. "
            "one made with `pnpgap export CKPT -o model.onnx`"
        )
    return path
