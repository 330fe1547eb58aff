"""Which precision to recommend, measured on the machine that exports (never assumed).

The fp32 and the reduced-precision model embed the same real scans, alternating batch by
batch so that load from other processes hits both alike; the medians go into the sidecar with
the CPU they were measured on. A reduced model is recommended only when it passed its recall
gate and is at least ``MIN_SPEEDUP`` times faster here: on CPUs without int8 dot-product
instructions (AVX2 without VNNI) int8 is often no faster than fp32.
"""

from __future__ import annotations

import os
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["MIN_SPEEDUP", "cpu_name", "measure_precisions"]

MIN_SPEEDUP = 1.1
_WARMUP = 3
_REPEATS = 7


def cpu_name() -> str:
    """The CPU model as the OS names it (Linux ``/proc/cpuinfo``), else the architecture."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as info:
            for line in info:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def measure_precisions(
    fp32_path: Path,
    reduced_path: Path,
    scans: npt.NDArray[np.float32],
    *,
    reduced: str = "int8",
    threads: int | None = None,
) -> dict[str, Any]:
    """Median ms per batch of ``scans`` for both models, and the recommendation.

    Both load as a robot loads them (:class:`pnpgap_infer.runtime.DescriptorModel`, point
    chunks when the sidecar names a sums graph).
    """
    from pnpgap_infer.runtime import DescriptorModel

    models = {
        "fp32": DescriptorModel.from_files(fp32_path, threads=threads),
        reduced: DescriptorModel.from_files(reduced_path, threads=threads),
    }
    for model in models.values():
        for _ in range(_WARMUP):
            model.embed(scans)
    times: dict[str, list[float]] = {name: [] for name in models}
    for _ in range(_REPEATS):
        for name, model in models.items():
            start = time.perf_counter()
            model.embed(scans)
            times[name].append((time.perf_counter() - start) * 1e3)
    fp32_ms = float(np.median(times["fp32"]))
    reduced_ms = float(np.median(times[reduced]))
    speedup = fp32_ms / reduced_ms
    return {
        "recommended": reduced if speedup >= MIN_SPEEDUP else "fp32",
        "rule": f"{reduced} if it passed the recall gate and is >= {MIN_SPEEDUP}x faster here",
        "fp32_ms_per_batch": round(fp32_ms, 3),
        f"{reduced}_ms_per_batch": round(reduced_ms, 3),
        "speedup": round(speedup, 3),
        "batch": f"{scans.shape[0]} scans x {scans.shape[1]} points",
        "repeats": _REPEATS,
        "threads": threads if threads is not None else "onnxruntime default",
        "point_chunked": models["fp32"].point_chunked,
        "cpu": cpu_name(),
        "logical_cores": os.cpu_count(),
    }
