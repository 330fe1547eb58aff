"""The place database's load path: one consistent generation, read while writers commit.

A reader takes no lock (see :mod:`pnpgap_infer.index`, *Processes*), so a writer may commit a
newer generation and delete the one whose manifest the reader has just read. This module
reads the manifest, checks its settings against the querying model, opens the data files and,
when one vanished that way, starts again from the new manifest a bounded number of times.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ._index_faiss import faiss_module
from ._index_files import DataFileVanished, read_data_files, read_manifest, verification_of
from ._index_restore import RestoredGeneration, restore_generation
from ._index_spec import IndexSpec
from .errors import IndexMismatchError
from .verify.store import VerificationSpec

__all__ = ["LOAD_ATTEMPTS", "DatabaseSettings", "LoadedGeneration", "read_generation"]

LOAD_ATTEMPTS = 20  # a load retries when a commit deleted a file between manifest and open


@dataclass(frozen=True)
class DatabaseSettings:
    """What a manifest says about the database as a whole (the constructor's arguments)."""

    descriptor_dim: int
    spec: IndexSpec
    model_onnx_sha256: str | None
    model_path: str | None
    verification: VerificationSpec | None


@dataclass(frozen=True)
class LoadedGeneration:
    """One generation read from disk: its settings, its number and its decoded parts."""

    settings: DatabaseSettings
    generation: int
    restored: RestoredGeneration


def read_generation(
    manifest_path: Path, expected_model_sha256: str | None, expected_dim: int | None
) -> LoadedGeneration:
    """Read the generation ``manifest_path`` names now, checked against the querying model.

    Raises:
        IndexMismatchError: no database there, a foreign/truncated/inconsistent file (the
            message names it), a data file missing for good, or a different model hash or
            dimension.
    """
    for attempt in range(LOAD_ATTEMPTS):
        manifest = read_manifest(manifest_path)
        settings = settings_of(manifest_path, manifest, expected_model_sha256)
        if expected_dim is not None and settings.descriptor_dim != expected_dim:
            raise IndexMismatchError(
                f"{manifest_path}: database holds {settings.descriptor_dim}-d descriptors, "
                f"the model makes {expected_dim}-d ones"
            )
        keys = ("faiss", "ids", "metadata") + (("signatures",) if settings.verification else ())
        try:
            payloads = read_data_files(manifest_path, manifest["files"], keys)
        except DataFileVanished as vanished:
            # A writer may have committed a newer generation and deleted this one
            # between our reading the manifest and opening its files: read it again.
            if attempt + 1 < LOAD_ATTEMPTS and _generation_moved(manifest_path, manifest):
                time.sleep(0.001 * attempt)
                continue
            raise IndexMismatchError(
                f"{vanished.path}: missing; the manifest {manifest_path} names it (files "
                "moved or deleted?)"
            ) from vanished
        restored = restore_generation(
            faiss_module(),
            manifest_path,
            manifest,
            payloads,
            settings.descriptor_dim,
            settings.verification,
        )
        return LoadedGeneration(settings, int(manifest["generation"]), restored)
    raise AssertionError("unreachable: the last attempt returns or raises")


def settings_of(
    manifest_path: Path, manifest: dict[str, Any], expected_model_sha256: str | None
) -> DatabaseSettings:
    """The manifest's settings, each checked first.

    Raises:
        IndexMismatchError: a setting of the wrong type, an invalid index spec or stage-2
            settings, or a model hash other than ``expected_model_sha256``.
    """
    dim = int(manifest["descriptor_dim"])
    for key in ("model_onnx_sha256", "model_path"):
        if manifest.get(key) is not None and not isinstance(manifest[key], str):
            raise IndexMismatchError(
                f"{manifest_path}: manifest key {key!r} must be text, found "
                f"{type(manifest[key]).__name__}"
            )
    stored_hash = manifest.get("model_onnx_sha256")
    if expected_model_sha256 is not None and stored_hash != expected_model_sha256:
        raise IndexMismatchError(
            f"{manifest_path}: database was built with model sha256 {stored_hash}, but the "
            f"model given has sha256 {expected_model_sha256}; rebuild the database with "
            "this model (pnpgap index build) or use the model it was built with "
            f"({manifest.get('model_path')})"
        )
    try:
        spec = IndexSpec.from_dict(dict(manifest["index_spec"]))
    except (TypeError, ValueError) as err:
        raise IndexMismatchError(f"{manifest_path}: invalid index_spec ({err})") from err
    verification = verification_of(manifest_path, manifest.get("verification"))
    return DatabaseSettings(
        descriptor_dim=dim,
        spec=spec,
        model_onnx_sha256=stored_hash,
        model_path=manifest.get("model_path"),
        verification=verification,
    )


def _generation_moved(manifest_path: Path, manifest: dict[str, Any]) -> bool:
    """Whether the manifest on disk now names another generation than ``manifest``."""
    try:
        return bool(read_manifest(manifest_path)["generation"] != manifest["generation"])
    except IndexMismatchError:
        return False
