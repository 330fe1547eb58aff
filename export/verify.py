"""Parity of an exported model: the same random scans through torch and onnxruntime.

Every export runs this; a max abs difference on the unit descriptors of 1e-4 or more fails the
export (STYLE section 8). Shapes cover batch sizes 1 and 3 at the trained point count and a
non-default point count, so a graph that froze the batch or point axis is caught here.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn

from pnpgap_infer.contract import INPUT_NAME, OUTPUT_NAME
from pnpgap_infer.errors import ModelContractError
from pnpgap_infer.runtime import DEFAULT_PROVIDERS, build_session

__all__ = ["PARITY_TOLERANCE", "measure_parity", "parity_shapes", "verify_export"]

logger = logging.getLogger(__name__)

PARITY_TOLERANCE = 1e-4
_SEED = 1234
_SPREAD_M = 10.0  # random points a few tens of metres around the sensor, like a LiDAR scan


def parity_shapes(num_points: int) -> tuple[tuple[int, int], ...]:
    """(batch, points) pairs checked: B = 1 and 3 at ``num_points``, B = 2 at an odd count."""
    other = max(1, num_points // 2 + 7)
    return ((1, num_points), (3, num_points), (2, other))


def measure_parity(
    descriptor: nn.Module,
    onnx_path: str | Path,
    *,
    shapes: Sequence[tuple[int, int]],
    seed: int = _SEED,
) -> float:
    """Max |torch - onnxruntime| over all descriptors of random batches of the given shapes.

    Raises:
        ModelContractError: onnxruntime's output has another shape than torch's.
    """
    onnx_path = Path(onnx_path)
    session = build_session(onnx_path, model_path=onnx_path, providers=DEFAULT_PROVIDERS, threads=1)
    rng = np.random.default_rng(seed)
    descriptor = descriptor.eval()
    worst = 0.0
    for batch, points in shapes:
        scans = (rng.standard_normal((batch, points, 3)) * _SPREAD_M).astype(np.float32)
        with torch.no_grad():
            expected = descriptor(torch.from_numpy(scans)).numpy()
        (actual,) = session.run([OUTPUT_NAME], {INPUT_NAME: scans})
        if actual.shape != expected.shape:
            raise ModelContractError(
                f"{onnx_path}: onnxruntime gives shape {actual.shape} for input "
                f"{scans.shape}, torch gives {expected.shape}"
            )
        error = float(np.abs(actual - expected).max())
        logger.debug("parity %s: %.3e", scans.shape, error)
        worst = max(worst, error)
    return worst


def verify_export(
    descriptor: nn.Module,
    onnx_path: str | Path,
    *,
    num_points: int,
    tolerance: float = PARITY_TOLERANCE,
    shapes: Sequence[tuple[int, int]] | None = None,
) -> float:
    """Check parity and return the max abs error.

    Raises:
        ModelContractError: the error is not below ``tolerance`` (or is NaN).
    """
    checked = tuple(shapes) if shapes is not None else parity_shapes(num_points)
    error = measure_parity(descriptor, onnx_path, shapes=checked)
    if not error < tolerance:
        raise ModelContractError(
            f"{onnx_path}: torch vs onnxruntime max abs difference {error:.3e} on unit "
            f"descriptors is not below {tolerance:.0e} (checked (batch, points) {list(checked)}); "
            "the export is wrong and was not kept"
        )
    return error
