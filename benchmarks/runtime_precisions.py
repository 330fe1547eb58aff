"""Exported PNPGAP variants for `bench runtime`: precision x evaluation mode, and the FLOP limit.

Variants, each timed through :class:`pnpgap_infer.runtime.DescriptorModel` on the same batch:

- fp32 one-shot: the contract graph, a few scans per ``session.run``;
- fp32 point-chunked: the point-sums graph in runs of ``chunk_points`` points (the sidecar's,
  and again in runs of ``LONG_RUN_POINTS``);
- int8 QDQ: both graphs quantised as ``pnpgap export --precision int8`` does, the sums graph
  rewritten channels-last first (calibrated on the benchmark's own scans: the weights are
  random, only the speed is measured here), chunked at both run lengths too;
- fp16: both graphs converted with onnxruntime's float16 converter, inputs kept fp32; where
  onnxruntime has no fp16 kernel for an operator it falls back to fp32 through inserted casts,
  which the report states. bf16 is not offered by onnxruntime's CPU provider for Conv/MatMul.

The FLOP limit is the model's floating-point operations per batch over the fp32 GEMM rate
measured on this CPU on as many cores (onnxruntime MatMul, K = N = 256, cache-resident). All
variants and the GEMM are timed round-robin in the same loop, so load from other processes on
a shared CPU shifts them together.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from .report import Timing

__all__ = [
    "Variant",
    "fp16_support",
    "gemm_call",
    "interleaved",
    "load_variant",
    "model_flops",
    "variants",
]

logger = logging.getLogger(__name__)

BF16_NOTE = "bf16: not run, onnxruntime's CPU provider has no bf16 Conv/MatMul kernels"
_PEAK_SHAPE = (2048, 256, 256)
LONG_RUN_POINTS = 8192
_PEAK_CALLS = 8


@dataclass(frozen=True)
class Variant:
    """One exported model to time: its graphs and how the runtime evaluates them."""

    precision: str
    one_shot: Path
    sums: Path | None
    note: str = ""
    chunk_points: int | None = None  # None: the sidecar's


def model_flops(model: Any, batch: int, points: int) -> float:
    """Floating-point operations (2 per multiply-add) of one PNPGAP batch.

    The per-point MLP (every Linear of the backbone) and the Gram matrix dominate; the mean,
    the FC and the normalisation are per scan and counted too.
    """
    from torch import nn

    per_point = sum(
        layer.in_features * layer.out_features
        for layer in model.backbone.modules()
        if isinstance(layer, nn.Linear)
    )
    local = model.local_dim
    per_point += local * local + local
    per_scan = model.fc.in_features * model.fc.out_features
    return 2.0 * (batch * points * per_point + batch * per_scan)


def _gemm_graph(path: Path) -> None:
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    m, k, n = _PEAK_SHAPE
    weight = np.random.default_rng(0).random((k, n), dtype=np.float32)
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["A", "W"], ["Y"])],
        "gemm_peak",
        [helper.make_tensor_value_info("A", TensorProto.FLOAT, [m, k])],
        [helper.make_tensor_value_info("Y", TensorProto.FLOAT, [m, n])],
        [numpy_helper.from_array(weight, "W")],
    )
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(path))


def gemm_call(folder: Path, threads: int) -> tuple[Callable[[], object], float, str]:
    """A call that keeps ``threads`` cores busy with fp32 GEMMs: (call, FLOPs per call, what).

    ``threads`` single-thread sessions side by side, each running ``_PEAK_CALLS`` MatMuls of
    ``_PEAK_SHAPE`` (about as long as one benchmark batch): on 2 cores this beat one session
    with 2 intra-op threads (about 160 against 146 GFLOP/s on an idle Zen 3).
    """
    from pnpgap_infer.runtime import build_session

    path = folder / "gemm_peak.onnx"
    _gemm_graph(path)
    m, k, n = _PEAK_SHAPE
    a = np.random.default_rng(1).random((m, k), dtype=np.float32)
    sessions = [
        build_session(path, model_path=path, providers=["CPUExecutionProvider"], threads=1)
        for _ in range(threads)
    ]
    pool = ThreadPoolExecutor(threads, thread_name_prefix="gemm-peak")

    def loop(session: Any) -> None:
        for _ in range(_PEAK_CALLS):
            session.run(None, {"A": a})

    def call() -> None:
        list(pool.map(loop, sessions))

    flops = 2.0 * m * k * n * _PEAK_CALLS * threads
    return call, flops, f"{threads} x {_PEAK_CALLS} MatMul {m}x{k} @ {k}x{n} fp32, 1 thread each"


def interleaved(
    calls: Sequence[Callable[[], object]], *, repeats: int, warmup: int
) -> list[Timing]:
    """Time several calls round-robin, so load from other processes hits them alike."""
    for fn in calls:
        for _ in range(warmup):
            fn()
    samples: list[list[float]] = [[] for _ in calls]
    for _ in range(repeats):
        for fn, out in zip(calls, samples, strict=True):
            start = time.perf_counter()
            fn()
            out.append((time.perf_counter() - start) * 1e3)
    return [Timing.from_samples(out) for out in samples]


def _quantize_pair(model_path: Path, sums: Path | None, scans: npt.NDArray[np.float32]) -> Variant:
    from pnpgap.export.quantize import _quantize, quantize_point_sums

    from pnpgap_infer.meta import read_model_meta
    from pnpgap_infer.point_sums import PointSumsSpec

    one_shot = model_path.with_name(model_path.stem + ".int8.onnx")
    _quantize(model_path, one_shot, scans)
    sums_int8 = None
    if sums is not None:
        meta = read_model_meta(model_path)
        spec = PointSumsSpec.from_extra(meta.extra, model_path)
        sums_int8 = sums.with_name(sums.stem + ".int8.onnx")
        quantize_point_sums(
            sums,
            sums_int8,
            scans,
            num_points=meta.num_points,
            gram_divisor=spec.gram_divisor if spec is not None else None,
            opset=meta.opset,
        )
    return Variant("int8 QDQ", one_shot, sums_int8)


def _with_long_runs(found: list[Variant]) -> list[Variant]:
    """Each point-chunked variant again in runs of ``LONG_RUN_POINTS``: fewer calls per scan
    (two for 10,000 points instead of three) suit int8, whose uint8 activations are a quarter
    of fp32's; both precisions get both sizes, so each is judged at its better one."""
    longer = [
        replace(variant, chunk_points=LONG_RUN_POINTS)
        for variant in found
        if variant.sums is not None and variant.precision in ("fp32", "int8 QDQ")
    ]
    return found + longer


def _cast_count(path: Path) -> int:
    import onnx

    return sum(node.op_type == "Cast" for node in onnx.load(str(path)).graph.node)


def _fp16_copy(path: Path) -> Path:
    import onnx
    from onnxruntime.transformers.float16 import convert_float_to_float16

    out = path.with_name(path.stem + ".fp16.onnx")
    converted = convert_float_to_float16(onnx.load(str(path)), keep_io_types=True)
    onnx.save(converted, str(out))
    return out


def fp16_support(path: Path) -> str:
    """Whether onnxruntime runs the fp16 graph's Conv in fp16 here (from its optimised graph)."""
    import onnx
    import onnxruntime as ort

    options = ort.SessionOptions()
    optimised = path.with_name(path.stem + ".optimised.onnx")
    options.optimized_model_filepath = str(optimised)
    options.log_severity_level = 3
    ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    graph = onnx.load(str(optimised)).graph
    fp16_inputs = {
        init.name for init in graph.initializer if init.data_type == onnx.TensorProto.FLOAT16
    }
    convs = [node for node in graph.node if "Conv" in node.op_type]
    inserted = _cast_count(optimised) - _cast_count(path)
    if convs and any(name in fp16_inputs for node in convs for name in node.input):
        return "fp16 Conv kernels"
    return f"no fp16 Conv kernel on this CPU: onnxruntime inserted {inserted} casts to fp32"


def variants(model_path: Path, scans: npt.NDArray[np.float32]) -> tuple[list[Variant], list[str]]:
    """The variants of an exported fp32 model, and notes on precisions that could not run."""
    from pnpgap_infer.point_sums import sums_path_for

    sums = sums_path_for(model_path)
    sums_path = sums if sums.is_file() else None
    found = [Variant("fp32", model_path, None)]
    if sums_path is not None:
        found.append(Variant("fp32", model_path, sums_path))
    notes = [BF16_NOTE]
    try:
        found.append(_quantize_pair(model_path, sums_path, scans))
    except ImportError as err:
        notes.append(f"int8: not run ({err})")
    found = _with_long_runs(found)
    try:
        fp16_one = _fp16_copy(model_path)
        fp16_sums = _fp16_copy(sums_path) if sums_path is not None else None
        support = fp16_support(fp16_sums or fp16_one)
        found.append(Variant("fp16", fp16_one, fp16_sums, note=support))
        notes.append(f"fp16: {support}")
    except ImportError as err:
        notes.append(f"fp16: not run ({err})")
    return found, notes


def load_variant(
    variant: Variant, meta: Any, *, threads: int | None, workers: int
) -> tuple[Any, dict[str, Any]]:
    """A DescriptorModel over the variant's graphs, and the threads its sessions report."""
    from pnpgap_infer.point_sums import PointSumsSpec
    from pnpgap_infer.runtime import DescriptorModel, build_session

    from .runtime import _os_threads, threads_used

    providers = ["CPUExecutionProvider"]
    before = _os_threads()
    session = build_session(
        variant.one_shot, model_path=variant.one_shot, providers=providers, threads=threads
    )
    sums_session = spec = None
    if variant.sums is not None:
        sums_session = build_session(
            variant.sums, model_path=variant.sums, providers=providers, threads=threads
        )
        spec = PointSumsSpec.from_extra(meta.extra, variant.one_shot)
    after = _os_threads()
    runtime = DescriptorModel(
        session,
        meta,
        model_path=variant.one_shot,
        workers=workers,
        sums_session=sums_session,
        sums_spec=spec,
        chunk_points=variant.chunk_points if sums_session is not None else None,
    )
    used = threads_used(session, runtime, workers, before, after)
    return runtime, used
