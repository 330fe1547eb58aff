"""File side of the place database: durable writes, the manifest, data-file checks.

Kept apart from :mod:`pnpgap_infer.index` so the database logic reads top-down; see that
module's docstring for the layout and the crash-safety argument.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import re
import shutil
from contextlib import suppress
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from .atomic import write_bytes_atomic
from .contract import METRIC
from .errors import IndexMismatchError

__all__ = [
    "DATABASE_KIND",
    "FORMAT_VERSION",
    "MODEL_SUFFIX",
    "check_faiss_name_free",
    "copy_model_beside",
    "encode_ids",
    "encode_metadata",
    "fsync_dir",
    "generation_pattern",
    "link_current_faiss",
    "map_model_path",
    "parse_ids",
    "parse_metadata",
    "read_data_file",
    "read_manifest",
    "remove_other_generations",
    "sha256_of",
    "write_durable",
]

logger = logging.getLogger(__name__)

DATABASE_KIND = "pnpgap-place-database"
FORMAT_VERSION = 1
MODEL_SUFFIX = ".model.onnx"  # map/index.model.onnx (+ index.model.json): the map's own model


def fsync_dir(folder: Path) -> None:
    """Make renames in ``folder`` durable (POSIX); a no-op where directories cannot be opened."""
    try:
        handle = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(handle)
    finally:
        os.close(handle)


def write_durable(path: Path, data: bytes | memoryview) -> None:
    with open(path, "wb") as handle:
        handle.write(data)
        handle.flush()
        os.fsync(handle.fileno())


def sha256_of(data: bytes | memoryview) -> str:
    return hashlib.sha256(data).hexdigest()


def generation_pattern(stem: str) -> re.Pattern[str]:
    return re.compile(rf"^{re.escape(stem)}\.g(\d{{6,}})\.(?:faiss|ids|npz|sig\.npz)$")


def remove_other_generations(folder: Path, stem: str, keep: set[str]) -> None:
    """Delete older generations and leftovers of crashed saves (after the commit)."""
    pattern = generation_pattern(stem)
    for entry in folder.iterdir():
        stale = pattern.match(entry.name) and entry.name not in keep
        leftover = (entry.name.startswith(f".{stem}.json.") and entry.name.endswith(".tmp")) or (
            entry.name.startswith(f".{stem}.faiss.") and entry.name.endswith(".link")
        )
        if stale or leftover:
            with suppress(FileNotFoundError):
                entry.unlink()


def link_current_faiss(link: Path, target_name: str) -> None:
    """Point ``link`` (``map/index.faiss``) at the current generation's FAISS file atomically.

    A relative symlink where the file system allows it, else a hard link, else a copy; each
    is made under a temporary name and renamed over ``link``, so a reader never sees it half
    made or missing once it exists.
    """
    folder = link.parent
    temp = folder / f".{link.name}.{os.getpid()}.link"
    temp.unlink(missing_ok=True)
    try:
        os.symlink(target_name, temp)
    except (OSError, NotImplementedError):
        try:
            os.link(folder / target_name, temp)
        except OSError:
            shutil.copyfile(folder / target_name, temp)
    os.replace(temp, link)
    fsync_dir(folder)


def check_faiss_name_free(link: Path, manifest_path: Path) -> None:
    """Refuse to save over a FAISS file that no pnpgap database owns (it would be replaced)."""
    if link.exists() and not link.is_symlink() and not manifest_path.exists():
        raise IndexMismatchError(
            f"{link}: a FAISS file without a pnpgap manifest ({manifest_path.name}) is already "
            "there; saving would replace it. Choose another database path"
        )


def copy_model_beside(
    manifest_path: Path, model_path: str | None, model_sha256: str | None
) -> str | None:
    """Copy the model and its sidecar into the map folder; returns the copy's bare file name.

    Skipped when the copy there already has this sha256 (every later save). ``None`` when the
    database has no model path (descriptors added without a model) or that file is gone.
    """
    if model_path is None:
        return None
    source = Path(model_path)
    target = manifest_path.with_name(manifest_path.stem + MODEL_SUFFIX)
    target_sidecar = target.with_suffix(".json")
    if target_sidecar.is_file() and target.is_file():
        try:
            existing = json.loads(target_sidecar.read_bytes()).get("onnx_sha256")
        except (OSError, ValueError, AttributeError):
            existing = None
        if existing == model_sha256:
            return target.name
    if not source.is_file() or not source.with_suffix(".json").is_file():
        # A save must never fail (and lose the map) because the model moved; the map then
        # needs --model to reopen, which loading says.
        logger.warning(
            "%s: model %s or its sidecar is missing, so the map does not carry its model",
            manifest_path,
            source,
        )
        return None
    # Model first, sidecar last: a reader only trusts a pair whose sidecar hash matches.
    write_bytes_atomic(target, source.read_bytes())
    write_bytes_atomic(target_sidecar, source.with_suffix(".json").read_bytes())
    return target.name


def map_model_path(manifest_path: Path, manifest: dict[str, Any]) -> Path | None:
    """The model a saved map should load with: its own copy, else the remembered path."""
    name = manifest.get("model_file")
    if isinstance(name, str) and Path(name).name == name:
        local = manifest_path.parent / name
        if local.is_file():
            return local
    remembered = manifest.get("model_path")
    if isinstance(remembered, str) and Path(remembered).is_file():
        return Path(remembered)
    return None


_MANIFEST_KEYS = {
    "kind": str,
    "format_version": int,
    "generation": int,
    "descriptor_dim": int,
    "metric": str,
    "index_spec": dict,
    "count": int,
    "files": dict,
}


def read_manifest(manifest_path: Path) -> dict[str, Any]:
    if not manifest_path.is_file():
        beside = manifest_path.with_suffix(".faiss")
        hint = (
            f" ({beside} exists but has no manifest: raw FAISS files are not accepted)"
            if beside.exists()
            else ""
        )
        raise IndexMismatchError(
            f"{manifest_path}: place database not found (expected its manifest here){hint}"
        )
    try:
        manifest = json.loads(manifest_path.read_bytes())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise IndexMismatchError(
            f"{manifest_path}: not a pnpgap database manifest (invalid JSON: {err})"
        ) from err
    if not isinstance(manifest, dict) or manifest.get("kind") != DATABASE_KIND:
        found = manifest.get("kind") if isinstance(manifest, dict) else type(manifest).__name__
        raise IndexMismatchError(
            f"{manifest_path}: not a pnpgap database manifest (kind {found!r}, expected "
            f"{DATABASE_KIND!r}); is it a model sidecar of the same name?"
        )
    for key, kind in _MANIFEST_KEYS.items():
        if not isinstance(manifest.get(key), kind) or isinstance(manifest.get(key), bool):
            raise IndexMismatchError(
                f"{manifest_path}: manifest key {key!r} must be a {kind.__name__}, found "
                f"{manifest.get(key)!r}"
            )
    if manifest["format_version"] != FORMAT_VERSION:
        raise IndexMismatchError(
            f"{manifest_path}: database format_version {manifest['format_version']}, this "
            f"pnpgap reads {FORMAT_VERSION}"
        )
    if manifest["metric"] != METRIC:
        raise IndexMismatchError(
            f"{manifest_path}: metric {manifest['metric']!r}, expected {METRIC!r}"
        )
    return manifest


def read_data_file(manifest_path: Path, files: dict[str, Any], key: str) -> bytes:
    entry = files.get(key)
    if not isinstance(entry, dict) or not isinstance(entry.get("name"), str):
        raise IndexMismatchError(f"{manifest_path}: manifest lacks the {key!r} data file entry")
    name: str = entry["name"]
    if Path(name).name != name:
        raise IndexMismatchError(f"{manifest_path}: data file name {name!r} must be a bare name")
    data_path = manifest_path.parent / name
    try:
        data = data_path.read_bytes()
    except FileNotFoundError as err:
        raise IndexMismatchError(
            f"{data_path}: missing; the manifest {manifest_path} names it (files moved or deleted?)"
        ) from err
    if len(data) != entry.get("bytes"):
        raise IndexMismatchError(
            f"{data_path}: {len(data)} bytes, the manifest says {entry.get('bytes')} (truncated?)"
        )
    if sha256_of(data) != entry.get("sha256"):
        raise IndexMismatchError(
            f"{data_path}: content does not match the sha256 in {manifest_path} (corrupted or "
            "replaced)"
        )
    return data


def parse_metadata(
    path: Path, data: bytes, count: int
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.int32]]:
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as archive:
            arrays = {name: archive[name] for name in ("poses", "timestamps", "segments")}
    except (ValueError, OSError, KeyError, EOFError) as err:
        raise IndexMismatchError(f"{path}: not a readable metadata archive ({err})") from err
    expected = {"poses": (count, 3), "timestamps": (count,), "segments": (count,)}
    for name, shape in expected.items():
        if arrays[name].shape != shape:
            raise IndexMismatchError(
                f"{path}: {name} has shape {arrays[name].shape}, expected {shape}"
            )
    return (
        arrays["poses"].astype(np.float64),
        arrays["timestamps"].astype(np.float64),
        arrays["segments"].astype(np.int32),
    )


def encode_ids(ids: list[str]) -> bytes:
    """Place ids as UTF-8 text, one per line (ids never contain line breaks)."""
    return "".join(f"{scan_id}\n" for scan_id in ids).encode("utf-8")


def parse_ids(path: Path, data: bytes, count: int) -> list[str]:
    """Inverse of :func:`encode_ids`, checking there are ``count`` distinct ids."""
    try:
        ids = data.decode("utf-8").splitlines()
    except UnicodeDecodeError as err:
        raise IndexMismatchError(f"{path}: place ids are not UTF-8 text") from err
    if len(ids) != count or len(set(ids)) != count:
        raise IndexMismatchError(
            f"{path}: {len(ids)} place ids ({len(set(ids))} distinct), expected {count}"
        )
    return ids


def encode_metadata(
    poses: npt.NDArray[np.float64],
    timestamps: npt.NDArray[np.float64],
    segments: npt.NDArray[np.int32],
) -> bytes:
    """The per-place metadata as an uncompressed NPZ (plain arrays, readable without pickle)."""
    buffer = io.BytesIO()
    np.savez(buffer, poses=poses, timestamps=timestamps, segments=segments)
    return buffer.getvalue()
