"""The one TorchScript trace every exported points graph goes through (contract and sums graphs)."""

from __future__ import annotations

import warnings
from pathlib import Path

import torch
from torch import nn

from pnpgap_infer.contract import INPUT_NAME

__all__ = ["TRACE_SHAPE", "trace_points_graph"]

#: Example batch traced: 2 scans of 128 points, scaled like metres (B and n stay dynamic).
TRACE_SHAPE = (2, 128, 3)


def trace_points_graph(module: nn.Module, path: Path, opset: int, *, output_name: str) -> None:
    """Write ``module`` (points (B, n, 3) -> (B, ...)) as ONNX with dynamic B and n."""
    with torch.no_grad(), warnings.catch_warnings():
        # The TorchScript exporter is deprecated in favour of dynamo; we pin it on purpose.
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            module,
            (torch.randn(*TRACE_SHAPE) * 10.0,),
            str(path),
            dynamo=False,
            input_names=[INPUT_NAME],
            output_names=[output_name],
            dynamic_axes={INPUT_NAME: {0: "batch", 1: "points"}, output_name: {0: "batch"}},
            opset_version=opset,
            do_constant_folding=True,
        )
