"""The place database's save path: refusing stale bases, writing a generation, committing it.

A save must never leave a mix of two generations on disk nor drop another writer's places
(see :mod:`pnpgap_infer.index`, *Crash safety* and *Processes*); every step of that lives here,
under the writer lock that :meth:`PlaceDatabase.save <pnpgap_infer.index.PlaceDatabase.save>`
holds: the stale-base check, the generation number, the durable data files, the manifest
switch by one ``os.replace`` and the clean-up after it.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Callable
from contextlib import suppress
from pathlib import Path
from typing import Any

from ._index_faiss import faiss_module
from ._index_files import (
    copy_model_beside,
    encode_ids,
    fsync_dir,
    generation_pattern,
    link_current_faiss,
    read_manifest,
    remove_other_generations,
    sha256_of,
    write_durable,
)
from ._index_metadata import MetadataColumns, encode_metadata
from .errors import ConcurrentWriteError
from .verify.store import SignatureStore

__all__ = [
    "EXTENSIONS",
    "check_base",
    "encode_payloads",
    "next_generation",
    "same_file",
    "write_generation",
]

logger = logging.getLogger(__name__)

EXTENSIONS = {"faiss": "faiss", "ids": "ids", "metadata": "npz", "signatures": "sig.npz"}


def same_file(first: Path, second: Path) -> bool:
    """Whether two manifest paths name the same database (spelt differently or not)."""
    return first == second or first.resolve() == second.resolve()


def check_base(
    manifest_path: Path, replace: bool, derived_from: Path | None, generation: int
) -> int:
    """The generation on disk (0: none), refusing to overwrite one this copy does not
    derive from: another writer's newer commit, or an unrelated database.

    Args:
        manifest_path: where the save goes.
        replace: overwrite whatever is there.
        derived_from: the manifest this copy was loaded from or last saved to (``None``: never).
        generation: the generation this copy was loaded or last saved as.

    Raises:
        ConcurrentWriteError: names the manifest, both generations and what to do.
    """
    if not manifest_path.exists():
        return 0
    facts = read_manifest(manifest_path)
    current = int(facts["generation"])
    derived = derived_from is not None and same_file(derived_from, manifest_path)
    if replace or (derived and current == generation):
        return current
    if derived:
        raise ConcurrentWriteError(
            f"{manifest_path}: generation {current} was saved by another writer after this "
            f"copy was loaded or saved (generation {generation}); saving would drop "
            "its places. Nothing was written: load the database again, add to it, then save"
        )
    raise ConcurrentWriteError(
        f"{manifest_path}: already holds a database ({facts['count']} places, generation "
        f"{current}) that this one was not loaded from; saving would replace it. Nothing "
        "was written: load it to add to it, save elsewhere, or pass replace=True"
    )


def next_generation(manifest_path: Path, ours: int, on_disk: int) -> int:
    """One past every generation seen: ours, the manifest's and stray files of crashed saves."""
    highest = max(ours, on_disk)
    pattern = generation_pattern(manifest_path.stem)
    for entry in manifest_path.parent.iterdir():
        found = pattern.match(entry.name)
        if found:
            highest = max(highest, int(found.group(1)))
    return highest + 1


def encode_payloads(
    index: Any, ids: list[str], columns: MetadataColumns, signatures: SignatureStore | None
) -> dict[str, bytes]:
    """The bytes of each data file, keyed as in :data:`EXTENSIONS` (the caller holds the
    database's read lock, so they are one consistent state)."""
    payloads = {
        "faiss": faiss_module().serialize_index(index).tobytes(),
        "ids": encode_ids(ids),
        "metadata": encode_metadata(columns),
    }
    if signatures is not None:
        payloads["signatures"] = signatures.encode()
    return payloads


def write_generation(
    manifest_path: Path,
    payloads: dict[str, bytes],
    summary: dict[str, Any],
    generation: int,
    model_path: str | None,
    model_onnx_sha256: str | None,
    on_commit: Callable[[], None],
) -> None:
    """Write and commit ``generation``, then re-point ``index.faiss`` and delete older files.

    ``on_commit`` runs once the manifest names the new files, also when an interrupt arrives
    right after the commit (the files are the database then), so the caller's generation
    follows the disk.

    Raises:
        OSError: a failed write; this save's files are removed first and one that names no
            file gets a message naming the manifest and what to free.
    """
    folder, stem = manifest_path.parent, manifest_path.stem
    names = {key: f"{stem}.g{generation:06d}.{EXTENSIONS[key]}" for key in payloads}
    written: list[Path] = []
    temp = folder / f".{manifest_path.name}.{os.getpid()}.tmp"
    manifest_written = False
    try:
        files: dict[str, dict[str, Any]] = {}
        for key, data in payloads.items():
            written.append(folder / names[key])
            write_durable(folder / names[key], data)
            files[key] = {"name": names[key], "bytes": len(data), "sha256": sha256_of(data)}
        model_file = copy_model_beside(manifest_path, model_path, model_onnx_sha256)
        summary.pop("stage2")
        if summary["verification"] is None:
            summary.pop("verification")
        else:
            summary["verification"].pop("bytes_per_place")
        manifest = summary | {
            "generation": generation,
            "files": files,
            "model_file": model_file,
        }
        written.append(temp)
        write_durable(temp, json.dumps(manifest, indent=2).encode() + b"\n")
        manifest_written = True
        os.replace(temp, manifest_path)  # the commit point
    except BaseException as err:
        if manifest_written and not os.path.lexists(temp):
            # Committed just before an interrupt (Ctrl-C) arrived: the files are the
            # database now.
            on_commit()
            raise
        # Nothing names these files yet: removing them keeps a full disk from filling up
        # with every retry, and the previous generation stays as it was.
        for leftover in written:
            with suppress(OSError):
                os.remove(leftover)
        if isinstance(err, OSError) and err.filename is None:
            # A failed write (disk full, file-size limit) names no file on its own.
            raise OSError(
                err.errno,
                f"{manifest_path}: the database could not be saved ({err.strerror}); "
                "expected room for its next generation (free disk space or raise the "
                "file-size limit); this save's files were removed and the database on "
                "disk, if any, is as it was",
            ) from err
        raise
    on_commit()
    try:
        fsync_dir(folder)
        link_current_faiss(manifest_path.with_suffix(".faiss"), names["faiss"])
    except OSError as err:
        # Committed; only the convenience link (and with it the clean-up, which would
        # leave it dangling) waits for the next save.
        logger.warning("%s: saved, but index.faiss was not re-pointed: %s", manifest_path, err)
        return
    remove_other_generations(folder, stem, keep=set(names.values()))
    logger.debug(
        "saved %d places to %s (generation %d)", summary["count"], manifest_path, generation
    )
