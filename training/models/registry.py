"""Explicit registry of descriptor networks, so checkpoints rebuild models by name.

Every descriptor model maps points (B, N, 3) to unit descriptors (B, d), exposes
``descriptor_dim`` and ``hparams()`` (its constructor arguments, JSON-ready).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from torch import nn

__all__ = ["MODEL_BUILDERS", "build_descriptor_model"]


def _build_pgap(hparams: dict[str, Any]) -> nn.Module:
    from .pgap_net import PGAPNet

    return PGAPNet(**hparams)


def _build_pointnetvlad(hparams: dict[str, Any]) -> nn.Module:
    from .pointnetvlad import PointNetVLAD

    return PointNetVLAD(**hparams)


def _build_overlap_transformer(hparams: dict[str, Any]) -> nn.Module:
    from .overlap_transformer import OverlapTransformer

    return OverlapTransformer(**hparams)


def _build_logg3d(hparams: dict[str, Any]) -> nn.Module:
    from .logg3d import LOGG3D

    return LOGG3D(**hparams)


MODEL_BUILDERS: dict[str, Callable[[dict[str, Any]], nn.Module]] = {
    "pgap": _build_pgap,
    "pointnetvlad": _build_pointnetvlad,
    "overlap_transformer": _build_overlap_transformer,
    "logg3d": _build_logg3d,
}


def build_descriptor_model(kind: str, hparams: dict[str, Any] | None = None) -> nn.Module:
    """Build a descriptor network by registry name; an unknown name lists the valid ones."""
    if kind not in MODEL_BUILDERS:
        raise ValueError(f"unknown model kind {kind!r}; choose one of {', '.join(MODEL_BUILDERS)}")
    return MODEL_BUILDERS[kind](dict(hparams or {}))
