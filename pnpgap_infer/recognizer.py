"""PlaceRecognizer: scan -> descriptor -> place database, the one object robot software uses.

A typical SLAM loop adds every scan and asks for loop-closure candidates among the places seen
before the last few seconds, so the robot does not match the scan it has just taken::

    recognizer = PlaceRecognizer.from_files("model.onnx")
    for stamp_s, points, pose in scans:
        descriptor = recognizer.describe(points)
        for match in recognizer.query(descriptor, k=3, exclude_recent_s=20.0, timestamp=stamp_s):
            ...  # verify match.row geometrically, then add a loop-closure edge
        recognizer.add(descriptor, pose=pose, timestamp=stamp_s)
    recognizer.save("map/index.faiss")

``describe``/``add``/``query`` never draw progress bars and log at DEBUG level at most.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from ._index_files import read_manifest
from .assets import default_model_path
from .errors import IndexMismatchError, ModelFileError
from .index import IndexSpec, Match, PlaceDatabase, manifest_path_for
from .preprocess import preprocess_scan
from .runtime import DescriptorModel

__all__ = ["Match", "PlaceRecognizer"]

logger = logging.getLogger(__name__)

PointsOrDescriptor = npt.ArrayLike


class PlaceRecognizer:
    """A descriptor model and the place database it fills and queries.

    The database always belongs to the model: it records the model's ONNX sha256, and loading
    a database made by another model raises :class:`IndexMismatchError`.

    Thread safety: ``describe*`` and ``query`` may run in several threads while one thread
    calls ``add`` (see :mod:`pnpgap_infer.index`).
    """

    def __init__(
        self,
        model: str | Path | DescriptorModel | None = None,
        index: str | Path | PlaceDatabase | None = None,
        *,
        providers: Sequence[str] | None = None,
        threads: int | None = None,
        session: Any | None = None,
        index_spec: IndexSpec | None = None,
    ) -> None:
        """Load a model and, optionally, a saved database; same as :meth:`from_files`.

        Args:
            model: ``model.onnx`` (with ``model.json`` beside it), a loaded
                :class:`DescriptorModel`, or ``None`` for the default model shipped in
                ``pnpgap_infer/assets``.
            index: a saved database (``index.faiss``), a :class:`PlaceDatabase`, or ``None``
                for a new empty one.
            providers: onnxruntime execution providers (default CPU).
            threads: onnxruntime intra-op threads.
            session: a prebuilt ``onnxruntime.InferenceSession`` of the model file.
            index_spec: the FAISS index of a *new* database (default exact flat).

        Raises:
            ModelFileError: model or sidecar missing/invalid (or no default model installed).
            ModelContractError: the model breaks the descriptor contract.
            ProviderError: an unavailable provider was requested.
            IndexMismatchError: the database is missing, damaged, or from another model.
        """
        if isinstance(model, DescriptorModel):
            if providers is not None or threads is not None or session is not None:
                raise ValueError(
                    "providers/threads/session apply to a model path, not a loaded model"
                )
            self._model = model
        else:
            path = default_model_path() if model is None else Path(model)
            self._model = DescriptorModel.from_files(
                path, providers=providers, threads=threads, session=session
            )
        if index is not None and index_spec is not None:
            raise ValueError("index_spec only applies to a new database (index=None)")
        if index is None:
            self._database = PlaceDatabase(
                self._model.descriptor_dim,
                spec=index_spec,
                model_onnx_sha256=self._model.onnx_sha256,
                model_path=str(self._model.model_path.resolve()),
            )
        elif isinstance(index, PlaceDatabase):
            self._database = self._checked(index, index.path or Path("<PlaceDatabase>"))
        else:
            self._database = self._load_database(index)

    @classmethod
    def from_files(
        cls,
        model: str | Path | None = None,
        index: str | Path | None = None,
        *,
        providers: Sequence[str] | None = None,
        threads: int | None = None,
        session: Any | None = None,
    ) -> PlaceRecognizer:
        """Load ``model.onnx`` (default: the shipped model) and optionally ``index.faiss``."""
        return cls(model, index, providers=providers, threads=threads, session=session)

    @classmethod
    def from_database(
        cls,
        index: str | Path,
        model: str | Path | None = None,
        *,
        providers: Sequence[str] | None = None,
        threads: int | None = None,
    ) -> PlaceRecognizer:
        """Open a saved database with the model it remembers (or ``model`` if given).

        Raises:
            ModelFileError: the remembered model file is gone and no ``model`` was given.
            IndexMismatchError: the database is missing/damaged or ``model`` is another model.
        """
        if model is None:
            manifest_path = manifest_path_for(index)
            remembered = read_manifest(manifest_path).get("model_path")
            if not isinstance(remembered, str) or not Path(remembered).is_file():
                raise ModelFileError(
                    f"{manifest_path}: the database was built with model {remembered!r}, which "
                    "is not there any more; pass the model explicitly (--model model.onnx)"
                )
            model = remembered
        return cls(model, index, providers=providers, threads=threads)

    # ------------------------------------------------------------------ properties
    @property
    def model(self) -> DescriptorModel:
        """The descriptor model (onnxruntime session + sidecar)."""
        return self._model

    @property
    def database(self) -> PlaceDatabase:
        """The place database being filled and queried."""
        return self._database

    @property
    def descriptor_dim(self) -> int:
        """D, the descriptor length."""
        return self._model.descriptor_dim

    def __len__(self) -> int:
        return len(self._database)

    # ------------------------------------------------------------------ descriptors
    def describe(self, points: npt.ArrayLike, *, source: str = "scan") -> npt.NDArray[np.float32]:
        """Descriptor of one raw scan.

        Args:
            points: (N, 3+) scan in the sensor frame (extra columns are ignored).
            source: name for error messages (a file path, a stamp).

        Returns:
            (D,) float32 of unit norm.

        Raises:
            ScanFormatError: malformed points. EmptyScanError: too few valid points.
        """
        batch = preprocess_scan(points, self._model.preprocess, source=source)[np.newaxis]
        descriptor: npt.NDArray[np.float32] = self._model.embed(batch)[0]
        return descriptor

    def describe_batch(
        self,
        scans: Sequence[npt.ArrayLike] | npt.NDArray[Any],
        *,
        sources: Sequence[str] | None = None,
    ) -> npt.NDArray[np.float32]:
        """Descriptors of several raw scans (a list of (N_i, 3+) arrays or one (B, N, 3+)).

        Returns:
            (B, D) float32, row i equal to ``describe(scans[i])``.
        """
        count = len(scans)
        if sources is not None and len(sources) != count:
            raise ValueError(f"got {count} scans but {len(sources)} source names")
        config = self._model.preprocess
        batch = np.empty((count, config.num_points, 3), dtype=np.float32)
        for i in range(count):
            name = sources[i] if sources is not None else f"scan[{i}]"
            batch[i] = preprocess_scan(scans[i], config, source=name)
        return self._model.embed(batch)

    def _as_descriptor(self, item: PointsOrDescriptor, source: str) -> npt.NDArray[np.float32]:
        """A 1-D input is a descriptor (checked); anything else is a scan to describe."""
        array = np.asarray(item)
        if array.ndim == 1:
            descriptor: npt.NDArray[np.float32] = self._database.check_descriptors(array)[0]
            return descriptor
        return self.describe(array, source=source)

    # ------------------------------------------------------------------ database
    def add(
        self,
        points_or_descriptor: PointsOrDescriptor,
        *,
        pose: npt.ArrayLike | None = None,
        timestamp: float | None = None,
        scan_id: str | None = None,
        segment: int | None = None,
    ) -> int:
        """Add one place from a raw scan (N, 3+) or its descriptor (D,); returns its row.

        Raises:
            ScanFormatError, EmptyScanError: bad scan. ModelContractError: bad descriptor.
            ValueError: duplicate ``scan_id`` or malformed pose.
        """
        descriptor = self._as_descriptor(points_or_descriptor, scan_id or "scan")
        return self._database.add(
            descriptor,
            poses=None if pose is None else np.asarray(pose, dtype=np.float64).reshape(1, -1),
            timestamps=None if timestamp is None else [timestamp],
            scan_ids=None if scan_id is None else [scan_id],
            segments=None if segment is None else [segment],
        )[0]

    def add_batch(
        self,
        items: Sequence[PointsOrDescriptor] | npt.NDArray[Any],
        *,
        poses: npt.ArrayLike | None = None,
        timestamps: npt.ArrayLike | None = None,
        scan_ids: Sequence[str | None] | None = None,
        segments: npt.ArrayLike | None = None,
    ) -> list[int]:
        """Add several places; returns their rows.

        Args:
            items: a (B, D) descriptor matrix, a (B, N, 3+) scan batch, or a list whose
                entries are each a scan (N_i, 3+) or a descriptor (D,).
            poses, timestamps, scan_ids, segments: per-item metadata, as in :meth:`add`.
        """
        if isinstance(items, np.ndarray) and items.ndim == 2:
            descriptors = self._database.check_descriptors(items)
        elif isinstance(items, np.ndarray) and items.ndim == 3:
            descriptors = self.describe_batch(items, sources=_names(scan_ids, len(items)))
        else:
            names = _names(scan_ids, len(items))
            descriptors = np.empty((len(items), self.descriptor_dim), dtype=np.float32)
            scans: list[int] = []
            for i, item in enumerate(items):
                if np.asarray(item).ndim == 1:
                    descriptors[i] = self._as_descriptor(item, names[i])
                else:
                    scans.append(i)
            if scans:
                descriptors[scans] = self.describe_batch(
                    [items[i] for i in scans], sources=[names[i] for i in scans]
                )
        return self._database.add(
            descriptors, poses=poses, timestamps=timestamps, scan_ids=scan_ids, segments=segments
        )

    def query(
        self,
        points_or_descriptor: PointsOrDescriptor,
        k: int = 5,
        *,
        exclude_recent: int = 0,
        exclude_recent_s: float | None = None,
        timestamp: float | None = None,
        pose: npt.ArrayLike | None = None,
        max_distance_m: float | None = None,
        min_similarity: float | None = None,
    ) -> list[Match]:
        """The ``k`` most similar stored places, best first.

        Args:
            points_or_descriptor: a raw scan (N, 3+) or its descriptor (D,).
            k: at most this many matches.
            exclude_recent: skip the last N added places (frames).
            exclude_recent_s: skip places newer than ``timestamp - exclude_recent_s`` seconds
                (``timestamp`` defaults to the newest stored one); needs stored timestamps.
            timestamp: the query's time in seconds.
            pose: the query's (x, y, z); with ``max_distance_m`` only places this close count.
            max_distance_m: search radius around ``pose`` in metres (needs stored poses).
            min_similarity: acceptance threshold on the inner product (e.g. 0.8).

        Returns:
            Matches sorted by decreasing similarity (possibly fewer than ``k``, or none).
        """
        descriptor = self._as_descriptor(points_or_descriptor, "query")
        return self._database.search(
            descriptor,
            k,
            exclude_recent=exclude_recent,
            exclude_recent_s=exclude_recent_s,
            timestamp=timestamp,
            pose=pose,
            max_distance_m=max_distance_m,
            min_similarity=min_similarity,
        )

    def save(self, path: str | Path | None = None) -> Path:
        """Save the database atomically (default: where it was last loaded/saved) -> manifest."""
        target = path if path is not None else self._database.path
        if target is None:
            raise ValueError("this database was never saved or loaded: give save() a path")
        return self._database.save(target)

    def load(self, path: str | Path) -> None:
        """Replace the database with a saved one (checked against this model)."""
        self._database = self._load_database(path)

    def _load_database(self, path: str | Path) -> PlaceDatabase:
        database = PlaceDatabase.load(
            path,
            expected_model_sha256=self._model.onnx_sha256,
            expected_dim=self._model.descriptor_dim,
        )
        logger.debug("loaded %d places from %s", len(database), path)
        return database

    def _checked(self, database: PlaceDatabase, where: Path) -> PlaceDatabase:
        if database.descriptor_dim != self._model.descriptor_dim:
            raise IndexMismatchError(
                f"{where}: database holds {database.descriptor_dim}-d descriptors, the model "
                f"makes {self._model.descriptor_dim}-d ones"
            )
        if database.model_onnx_sha256 != self._model.onnx_sha256:
            raise IndexMismatchError(
                f"{where}: database was built with model sha256 {database.model_onnx_sha256}, "
                f"the model has {self._model.onnx_sha256}"
            )
        return database


def _names(scan_ids: Sequence[str | None] | None, count: int) -> list[str]:
    if scan_ids is None:
        return [f"scan[{i}]" for i in range(count)]
    return [scan_id or f"scan[{i}]" for i, scan_id in enumerate(scan_ids)]
