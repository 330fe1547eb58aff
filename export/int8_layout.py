"""A channels-last copy of the point-sums graph: the layout onnxruntime's int8 kernels run in.

onnxruntime evaluates int8 1x1 convolutions (QLinearConv) in NHWC. On the exported NCHW sums
graph it therefore transposes the activations into and out of the int8 layers and reorders the
blocked output of the first layer, which stays fp32 because it reads raw coordinates. On a
4,096-point run (AMD EPYC Zen 3, AVX2, one thread) those copies took 16 % of the int8 time
(1.64 ms per run). This copy computes the first layer as a Gemm over ``(B*n, 3)``, whose output
already is NHWC, and reads the 16 output channels in NHWC, so only the last layer's output is
transposed (1.36 ms per run; fp32 2.2 ms). The maths is the same;
:func:`write_channels_last_sums` checks it on random scans.

Only the GAP+PFI graph (sums of F and of F^T F, the default model) is rewritten; for other
aggregators :func:`read_sums_weights` returns ``None`` and the graph is quantised as exported.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from pnpgap_infer.point_sums import POINT_SUMS_OUTPUT
from pnpgap_infer.runtime import DEFAULT_PROVIDERS, build_session

from .point_sums import SUMS_PARITY_TOLERANCE, chunked_descriptors
from .tracing import trace_points_graph

__all__ = ["ChannelsLastPointSums", "SumsWeights", "read_sums_weights", "write_channels_last_sums"]

logger = logging.getLogger(__name__)

_SEED = 2468

Array = npt.NDArray[np.float32]


@dataclass(frozen=True)
class SumsWeights:
    """The weights of an exported GAP+PFI point-sums graph.

    Attributes:
        layers: per-point layers in order, each (weight ``(out, in)``, bias ``(out,)``).
        mean_weight: ``(c, D)``, the FC columns that read sum F.
        gram_weight: ``(c*c, D)``, the FC columns that read vec(sum F^T F).
        bias: ``(D,)``, the FC bias (added n times per run).
    """

    layers: tuple[tuple[Array, Array], ...]
    mean_weight: Array
    gram_weight: Array
    bias: Array


def read_sums_weights(sums_path: str | Path) -> SumsWeights | None:
    """The weights of ``sums_path`` found by the graph's structure, or ``None`` if it is not
    the exporter's GAP+PFI layout (1x1 Conv + Relu stack, mean and Gram MatMuls, FC bias)."""
    import onnx
    from onnx import numpy_helper

    graph = onnx.load(str(sums_path)).graph
    values = {init.name: numpy_helper.to_array(init) for init in graph.initializer}
    nodes = list(graph.node)
    convs = [node for node in nodes if node.op_type == "Conv"]
    relus = [node for node in nodes if node.op_type == "Relu"]
    if not convs or len(relus) != len(convs):
        return None
    layers: list[tuple[Array, Array]] = []
    for node in convs:
        if len(node.input) != 3 or not all(name in values for name in node.input[1:]):
            return None
        weight, bias = values[node.input[1]], values[node.input[2]]
        if weight.ndim != 4 or weight.shape[2:] != (1, 1):
            return None
        layers.append((weight[:, :, 0, 0].astype(np.float32), bias.astype(np.float32)))
    widths = [3] + [weight.shape[0] for weight, _ in layers]
    if any(weight.shape[1] != width for (weight, _), width in zip(layers, widths, strict=False)):
        return None
    local = widths[-1]
    matmuls = [values[n.input[1]] for n in nodes if n.op_type == "MatMul" and n.input[1] in values]
    means = [w for w in matmuls if w.ndim == 2 and w.shape[0] == local]
    grams = [w for w in matmuls if w.ndim == 2 and w.shape[0] == local * local]
    biases = [
        values[name]
        for node in nodes
        if node.op_type == "Mul"
        for name in node.input
        if name in values and values[name].ndim == 1
    ]
    if len(means) != 1 or len(grams) != 1 or len(biases) != 1:
        return None
    dim = means[0].shape[1]
    if grams[0].shape[1] != dim or biases[0].shape != (dim,):
        return None
    return SumsWeights(
        layers=tuple(layers),
        mean_weight=means[0].astype(np.float32),
        gram_weight=grams[0].astype(np.float32),
        bias=biases[0].astype(np.float32),
    )


def _tensor(values: Array) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(values))


class ChannelsLastPointSums(nn.Module):
    """points (B, n, 3) -> partial (B, 2, D), the first layer over (B*n, 3) and NHWC after it."""

    mean_weight: torch.Tensor
    gram_weight: torch.Tensor
    bias: torch.Tensor

    def __init__(self, weights: SumsWeights) -> None:
        super().__init__()
        (first_weight, first_bias), *rest = weights.layers
        self.first = nn.Linear(first_weight.shape[1], first_weight.shape[0])
        self.first.weight.data = _tensor(first_weight)
        self.first.bias.data = _tensor(first_bias)
        layers: list[nn.Module] = []
        for weight, bias in rest:
            conv = nn.Conv2d(weight.shape[1], weight.shape[0], kernel_size=1)
            conv.weight.data = _tensor(weight[:, :, None, None])
            conv.bias = nn.Parameter(_tensor(bias))
            layers += [conv, nn.ReLU()]
        self.mlp = nn.Sequential(*layers)
        self.register_buffer("mean_weight", _tensor(weights.mean_weight))
        self.register_buffer("gram_weight", _tensor(weights.gram_weight))
        self.register_buffer("bias", _tensor(weights.bias))

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """points (B, n, 3) -> (B, 2, D)."""
        b, n = points.shape[0], points.shape[1]
        first = self.first(points.reshape(-1, points.shape[2]))  # (B*n, w)
        # (B, n, 1, w) is NHWC of (B, w, n, 1): onnxruntime cancels this permute with its own.
        # The Relu comes after it so that quantisation folds it into the uint8 range.
        x = torch.relu(first.reshape(b, -1, 1, first.shape[1]).permute(0, 3, 1, 2))
        features = self.mlp(x)  # (B, c, n, 1)
        # Sums and the Gram from the 4-D tensor: no reshape of it, so no shape arithmetic.
        rows = features.permute(0, 3, 1, 2)  # (B, 1, c, n)
        mean_part = rows.sum(dim=3).flatten(1) @ self.mean_weight + self.bias * n
        gram = torch.matmul(rows, rows.transpose(2, 3)).flatten(1)  # (B, c*c)
        return torch.stack([mean_part, gram @ self.gram_weight], dim=1)


def channels_last_parity(
    sums_path: Path, channels_last_path: Path, *, num_points: int, gram_divisor: float | None
) -> float:
    """Max |descriptor difference| between the two graphs on random scans, in several runs."""
    reference = build_session(
        sums_path, model_path=sums_path, providers=DEFAULT_PROVIDERS, threads=1
    )
    rewritten = build_session(
        channels_last_path, model_path=channels_last_path, providers=DEFAULT_PROVIDERS, threads=1
    )
    rng = np.random.default_rng(_SEED)
    worst = 0.0
    for batch, points, run_points in ((3, num_points, max(1, num_points // 3)), (2, 517, 200)):
        scans = (rng.standard_normal((batch, points, 3)) * 10.0).astype(np.float32)
        expected = chunked_descriptors(reference, scans, run_points, gram_divisor)
        actual = chunked_descriptors(rewritten, scans, run_points, gram_divisor)
        worst = max(worst, float(np.abs(actual - expected).max()))
    return worst


def write_channels_last_sums(
    sums_path: str | Path,
    out_path: str | Path,
    *,
    num_points: int,
    gram_divisor: float | None,
    opset: int,
) -> float | None:
    """Write the channels-last copy of ``sums_path`` to ``out_path`` and return its parity.

    Returns ``None`` (nothing written) when the graph is not the GAP+PFI layout, or when the
    copy's descriptors differ from the original's by ``SUMS_PARITY_TOLERANCE`` or more.
    """
    sums_path, out_path = Path(sums_path), Path(out_path)
    weights = read_sums_weights(sums_path)
    if weights is None:
        logger.info("%s: not the GAP+PFI sums layout; quantised as exported", sums_path)
        return None
    trace_points_graph(
        ChannelsLastPointSums(weights).eval(), out_path, opset, output_name=POINT_SUMS_OUTPUT
    )
    parity = channels_last_parity(
        sums_path, out_path, num_points=num_points, gram_divisor=gram_divisor
    )
    if not parity < SUMS_PARITY_TOLERANCE:
        logger.warning(
            "%s: channels-last copy differs by %.2e (limit %.0e); quantised as exported",
            sums_path,
            parity,
            SUMS_PARITY_TOLERANCE,
        )
        out_path.unlink(missing_ok=True)
        return None
    return parity
