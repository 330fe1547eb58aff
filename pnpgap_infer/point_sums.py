"""Point-chunked evaluation of PNPGAP: the same descriptor, one cache-sized run of points at a time.

PNPGAP's descriptor depends on the points only through sums over them (sum F and sum F^T F),
and the FC that follows is linear. So an exporter can write a second graph, ``<stem>.sums.onnx``,
that maps any run of points ``(B, n, 3)`` to ``partial`` ``(B, 2, D)``:

- ``partial[:, 0] = W_mean (sum_n F) + n b`` (the GAP block of the FC, plus n times its bias),
- ``partial[:, 1] = W_gram vec(sum_n F^T F)`` (the PFI block).

Adding the partials of the runs of one scan and dividing the first by N and the second by N (or
by the fixed ``gram_divisor``) gives the FC output of the whole scan; its L2 normalisation is the
descriptor. Evaluated in runs of a few thousand points, the per-point activations (up to 128
channels) stay in the core's L2 cache instead of streaming 100 MB per layer through memory.

The sidecar names the graph under ``extra["point_sums"]`` with its sha256; models exported
before (no such entry) run the one-shot graph as they always did.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from .errors import ModelFileError

__all__ = [
    "DEFAULT_CHUNK_POINTS",
    "POINT_SUMS_KEY",
    "POINT_SUMS_OUTPUT",
    "PointSumsSpec",
    "finish_partials",
    "plan_runs",
    "sums_path_for",
]

POINT_SUMS_KEY = "point_sums"
POINT_SUMS_OUTPUT = "partial"
# Points per session.run call. 4096 points x 128 channels x 4 bytes = 2 MB of the widest
# activation: within a Zen 3 core's 512 KB L2 plus its share of L3, and the run-call overhead
# (about 30 us) stays under 2 % of the run's ~2 ms.
DEFAULT_CHUNK_POINTS = 4096
_NORM_EPS = 1e-12


def sums_path_for(onnx_path: str | Path) -> Path:
    """``model.onnx`` -> ``model.sums.onnx``, the point-sums graph beside it."""
    path = Path(onnx_path)
    return path.with_name(path.name[: -len(".onnx")] + ".sums.onnx")


@dataclass(frozen=True)
class PointSumsSpec:
    """The sidecar's ``extra["point_sums"]`` entry.

    Attributes:
        file: the graph's file name, beside the model.
        sha256: its hash (verified on load).
        gram_divisor: what the PFI block is divided by; ``None`` means the scan's point count.
        chunk_points: points per run the exporter recommends.
        parity_max_abs_error: max |one-shot - chunked| measured at export.
    """

    file: str
    sha256: str
    gram_divisor: float | None
    chunk_points: int = DEFAULT_CHUNK_POINTS
    parity_max_abs_error: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form for the sidecar."""
        return {
            "file": self.file,
            "sha256": self.sha256,
            "gram_divisor": self.gram_divisor,
            "chunk_points": self.chunk_points,
            "output_name": POINT_SUMS_OUTPUT,
            "parity_max_abs_error": self.parity_max_abs_error,
        }

    @classmethod
    def from_extra(cls, extra: dict[str, Any], model_path: Path) -> PointSumsSpec | None:
        """The entry of a sidecar's ``extra``, or None when the model has no point-sums graph.

        Raises:
            ModelFileError: the entry exists but is malformed.
        """
        entry = extra.get(POINT_SUMS_KEY)
        if entry is None:
            return None
        where = f"{model_path}: sidecar extra.{POINT_SUMS_KEY}"
        if not isinstance(entry, dict):
            raise ModelFileError(f"{where} must be an object, found {type(entry).__name__}")
        file, sha = entry.get("file"), entry.get("sha256")
        if not isinstance(file, str) or Path(file).name != file or not file.endswith(".onnx"):
            raise ModelFileError(f"{where}.file must be an .onnx file name, found {file!r}")
        if not isinstance(sha, str) or len(sha) != 64:
            raise ModelFileError(f"{where}.sha256 must be 64 hex digits, found {sha!r}")
        divisor = entry.get("gram_divisor")
        if divisor is not None and not (
            isinstance(divisor, int | float) and math.isfinite(divisor) and divisor > 0
        ):
            raise ModelFileError(f"{where}.gram_divisor must be null or > 0, found {divisor!r}")
        chunk = entry.get("chunk_points", DEFAULT_CHUNK_POINTS)
        if not isinstance(chunk, int) or isinstance(chunk, bool) or chunk < 1:
            raise ModelFileError(f"{where}.chunk_points must be an integer >= 1, found {chunk!r}")
        output = entry.get("output_name", POINT_SUMS_OUTPUT)
        if output != POINT_SUMS_OUTPUT:
            raise ModelFileError(
                f"{where}.output_name must be {POINT_SUMS_OUTPUT!r}, found {output!r}"
            )
        parity = entry.get("parity_max_abs_error")
        return cls(
            file=file,
            sha256=sha,
            gram_divisor=float(divisor) if divisor is not None else None,
            chunk_points=chunk,
            parity_max_abs_error=float(parity) if isinstance(parity, int | float) else None,
        )


def plan_runs(scans: int, points: int, chunk_points: int) -> list[tuple[int, int, int, int]]:
    """Runs ``(first scan, end scan, first point, end point)`` covering a (scans, points) batch.

    A scan of more than ``chunk_points`` points is cut into equal runs of at most that many
    (each a contiguous slice of the batch, so no copy); smaller scans are grouped whole, as
    many as fit in ``chunk_points``.
    """
    if scans < 1 or points < 1:
        return []
    if points >= chunk_points:
        parts = -(-points // chunk_points)
        edges = [points * i // parts for i in range(parts + 1)]
        return [(b, b + 1, edges[i], edges[i + 1]) for b in range(scans) for i in range(parts)]
    per_run = max(1, chunk_points // points)
    return [(b, min(b + per_run, scans), 0, points) for b in range(0, scans, per_run)]


def finish_partials(
    partials: npt.NDArray[np.float64], points: int, gram_divisor: float | None
) -> npt.NDArray[np.float32]:
    """Summed partials (B, 2, D) of scans of ``points`` points -> unit descriptors (B, D).

    The same maths as the one-shot graph's ``[mean, gram / divisor] -> FC -> L2 normalise``
    (``F.normalize`` clamps the norm at 1e-12).
    """
    divisor = float(points) if gram_divisor is None else gram_divisor
    fc_out = partials[:, 0] / float(points) + partials[:, 1] / divisor
    norms = np.maximum(np.linalg.norm(fc_out, axis=1, keepdims=True), _NORM_EPS)
    descriptors: npt.NDArray[np.float32] = (fc_out / norms).astype(np.float32)
    return descriptors
