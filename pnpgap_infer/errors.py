"""The one error family of pnpgap, so host software can catch ``PnpgapError`` and log one line."""

from __future__ import annotations

__all__ = [
    "ConcurrentWriteError",
    "DatasetError",
    "EmptyScanError",
    "IndexMismatchError",
    "ModelContractError",
    "ModelFileError",
    "PnpgapError",
    "PoseError",
    "ProviderError",
    "ScanFormatError",
]


class PnpgapError(Exception):
    """Base of every error raised on purpose by pnpgap; the message names the file or argument."""


class ModelFileError(PnpgapError):
    """A model or checkpoint file is missing, truncated, foreign or has an unreadable sidecar."""


class ModelContractError(PnpgapError):
    """A model's inputs/outputs, sidecar or descriptor dimension disagree with the contract."""


class ScanFormatError(PnpgapError):
    """A scan file or array cannot be read as ``(N, 3+)`` points (size, header, dtype, NaN...)."""


class EmptyScanError(ScanFormatError):
    """A scan has fewer valid points than the contract's ``min_points`` after cleaning."""


class IndexMismatchError(PnpgapError):
    """A database does not belong to the model, has the wrong dimension or inconsistent files."""


class ConcurrentWriteError(PnpgapError):
    """Another writer holds a database's lock, or a save would overwrite a generation that
    the saving copy does not derive from (another writer's newer commit, another database)."""


class PoseError(PnpgapError, ValueError):
    """A pose is not a position, a 4x4 / 3x4 rigid transform or a position + quaternion."""


class ProviderError(PnpgapError):
    """A requested onnxruntime execution provider is not available on this machine."""


class DatasetError(PnpgapError):
    """A dataset folder misses files (poses, labels) or its files disagree with each other."""
