"""What a file is and what it holds, for ``pnpgap info``: a model, a database, a scan or a bag."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ._index_files import is_database_manifest
from .errors import ScanFormatError
from .index import PlaceDatabase, manifest_path_for, map_model_file
from .io import READERS, inspect_bag, is_bag, pointcloud_topics, read_scan

__all__ = ["describe_file", "file_kind"]


def file_kind(path: str | Path) -> str:
    """``"model"``, ``"database"``, ``"bag"`` or ``"scan"``, from the name and manifest.

    Raises:
        ScanFormatError: the path does not exist (no manifest either) or is of no known kind.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".onnx":
        return "model"
    if suffix == ".faiss" or (suffix == ".json" and _is_database_manifest(path)):
        return "database"
    if suffix == ".json":
        return "model"  # a model sidecar: describe the model beside it
    if is_bag(path):
        return "bag"
    if not path.exists() and _is_database_manifest(manifest_path_for(path)):
        return "database"
    if not path.exists():
        raise ScanFormatError(f"{path}: no such file")
    if suffix in READERS:
        return "scan"
    raise ScanFormatError(
        f"{path}: unknown file kind; expected a model (.onnx), a database (.faiss/.json), a bag "
        f"(.bag, .db3, .mcap, ROS2 folder) or a scan ({', '.join(sorted(READERS))})"
    )


def _is_database_manifest(path: Path) -> bool:
    # Bounded and non-blocking: a FIFO, /dev/zero or a 100k-deep JSON is simply "not one".
    return is_database_manifest(path)


def describe_file(
    path: str | Path, *, format: str | None = None, topic: str | None = None
) -> dict[str, Any]:
    """JSON-ready facts about a model, database, bag or scan file (checked as it is read).

    Raises:
        PnpgapError subclasses: the file is missing, damaged or of no known kind.
    """
    path = Path(path)
    kind = "scan" if format is not None else file_kind(path)
    if kind == "model":
        return _model_facts(path.with_suffix(".onnx"))
    if kind == "database":
        database = PlaceDatabase.load(path)
        model = map_model_file(path)
        facts = database.summary() | {
            "kind": "database",
            "path": str(manifest_path_for(path)),
            "model_file": None if model is None else str(model),
            "queries": "two-stage (descriptor top-k, then Scan Context re-rank and yaw)"
            if database.verification is not None
            else "stage 1 only (descriptors; saved without stage-2 data: rebuild to verify)",
        }
        return facts
    if kind == "bag":
        if topic is None:
            topics = pointcloud_topics(path)
            if len(topics) > 1:  # nothing to choose for the user: list every LiDAR topic
                return {
                    "kind": "bag",
                    "path": str(path),
                    "topics": topics,
                    "scans": sum(topics.values()),
                    "choose": "several PointCloud2 topics: pass --topic to build from one",
                }
        info = inspect_bag(path, topic)
        return {"kind": "bag", "path": str(path), "topic": info.topic, "scans": info.count}
    return _scan_facts(path, format)


def _model_facts(path: Path) -> dict[str, Any]:
    import onnxruntime as ort

    from .runtime import DescriptorModel

    model = DescriptorModel.from_files(path, warmup=False)  # checks sidecar, hash, contract
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])

    def ports(nodes: Any) -> list[dict[str, Any]]:
        return [{"name": n.name, "type": n.type, "shape": list(n.shape)} for n in nodes]

    return {
        "kind": "model",
        "path": str(path),
        "bytes": path.stat().st_size,
        "inputs": ports(session.get_inputs()),
        "outputs": ports(session.get_outputs()),
        "meta": model.meta.to_dict(),
    }


def _scan_facts(path: Path, format: str | None) -> dict[str, Any]:
    points = read_scan(path, format)
    finite = np.isfinite(points[:, :3]).all(axis=1)
    xyz = points[finite, :3]
    bounds = (
        {"min": np.round(xyz.min(axis=0), 3).tolist(), "max": np.round(xyz.max(axis=0), 3).tolist()}
        if len(xyz)
        else None
    )
    ranges = np.linalg.norm(xyz, axis=1)
    return {
        "kind": "scan",
        "path": str(path),
        "points": len(points),
        "columns": int(points.shape[1]),
        "non_finite_points": int((~finite).sum()),
        "bounds_m": bounds,
        "max_range_m": round(float(ranges.max()), 3) if len(ranges) else None,
    }
