"""PlaceRecognizer on the tiny ONNX model: describe, add, query, loop-closure use, bad inputs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from pnpgap_infer import Match, PlaceRecognizer
from pnpgap_infer.assets import default_model_path
from pnpgap_infer.errors import (
    EmptyScanError,
    IndexMismatchError,
    ModelContractError,
    ModelFileError,
    ScanFormatError,
)
from pnpgap_infer.index import IndexSpec, PlaceDatabase
from pnpgap_infer.io import read_scan


def scans(count: int, seed: int = 0) -> list[npt.NDArray[np.float32]]:
    """Distinct small clouds (different offsets and spreads) so descriptors differ."""
    rng = np.random.default_rng(seed)
    return [
        (rng.standard_normal((800, 3)) * rng.uniform(0.5, 5.0, 3) + rng.uniform(-5, 5, 3)).astype(
            np.float32
        )
        for _ in range(count)
    ]


@pytest.fixture
def recognizer(tiny_onnx_model: Path) -> PlaceRecognizer:
    return PlaceRecognizer.from_files(tiny_onnx_model)


def test_describe_is_unit_deterministic_and_batch_equals_singles(
    recognizer: PlaceRecognizer,
) -> None:
    clouds = scans(4)
    single = np.stack([recognizer.describe(cloud) for cloud in clouds])
    assert single.shape == (4, recognizer.descriptor_dim) and single.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(single, axis=1), 1.0, atol=1e-5)
    np.testing.assert_array_equal(recognizer.describe(clouds[0]), single[0])
    np.testing.assert_allclose(recognizer.describe_batch(clouds), single, atol=1e-6)
    same_size = np.stack([cloud[:700] for cloud in clouds])  # one (B, N, 3) array
    np.testing.assert_allclose(
        recognizer.describe_batch(same_size),
        np.stack([recognizer.describe(cloud) for cloud in same_size]),
        atol=1e-6,
    )


def test_a_scan_in_the_database_finds_itself_first(
    recognizer: PlaceRecognizer, tmp_path: Path
) -> None:
    clouds = scans(12)
    rows = recognizer.add_batch(clouds, scan_ids=[f"s{i}" for i in range(12)])
    assert rows == list(range(12)) and len(recognizer) == 12
    for i in (0, 5, 11):
        matches = recognizer.query(clouds[i], k=3)
        assert isinstance(matches[0], Match)
        assert (matches[0].row, matches[0].scan_id) == (i, f"s{i}")
        assert matches[0].similarity == pytest.approx(1.0, abs=1e-5)
    manifest = recognizer.save(tmp_path / "index.faiss")
    reopened = PlaceRecognizer.from_database(tmp_path / "index.faiss")  # remembers its model
    assert len(reopened) == 12 and reopened.query(clouds[7], k=1)[0].scan_id == "s7"
    assert manifest.name == "index.json"


def test_loop_closure_excludes_recent_frames_and_seconds(recognizer: PlaceRecognizer) -> None:
    clouds = scans(10)
    for i, cloud in enumerate(clouds):
        recognizer.add(cloud, timestamp=float(i), pose=(float(i), 0.0, 0.0))
    revisit = clouds[9]
    assert recognizer.query(revisit, k=1)[0].row == 9
    assert all(m.row < 7 for m in recognizer.query(revisit, k=10, exclude_recent=3))
    assert all(m.row <= 5 for m in recognizer.query(revisit, k=10, exclude_recent_s=3.5))
    near = recognizer.query(revisit, k=10, pose=(2.0, 0.0, 0.0), max_distance_m=1.0)
    assert sorted(m.row for m in near) == [1, 2, 3]
    assert recognizer.query(revisit, k=10, min_similarity=0.999999)[0].row == 9


def test_descriptors_can_be_added_and_queried_directly(recognizer: PlaceRecognizer) -> None:
    clouds = scans(3)
    descriptors = recognizer.describe_batch(clouds)
    assert recognizer.add_batch(descriptors) == [0, 1, 2]
    assert recognizer.add(clouds[0], scan_id="again", segment=4) == 3
    best = recognizer.query(descriptors[1], k=1)[0]
    assert best.row == 1 and best.scan_id == "1"
    top_two = {m.row: m for m in recognizer.query(descriptors[0], k=2)}
    assert set(top_two) == {0, 3}  # the same cloud, added twice
    assert (top_two[3].segment, top_two[3].scan_id, top_two[0].segment) == (4, "again", None)
    with pytest.raises(ModelContractError, match=r"\(M, 256\)"):
        recognizer.query(np.ones(128, np.float32) / np.sqrt(128))
    with pytest.raises(ModelContractError, match="unit L2 norm"):
        recognizer.add(np.full(256, 0.5, np.float32))


def test_nan_only_and_tiny_scans_are_empty_scan_errors(
    recognizer: PlaceRecognizer, tmp_path: Path
) -> None:
    path = tmp_path / "nan.npy"
    np.save(path, np.full((500, 4), np.nan, np.float32))
    with pytest.raises(EmptyScanError, match="0 valid points") as caught:
        recognizer.describe(read_scan(path), source=str(path))
    assert str(path) in str(caught.value)
    with pytest.raises(EmptyScanError, match="scan7"):
        recognizer.add(np.zeros((3, 3), np.float32), scan_id="scan7")
    with pytest.raises(ScanFormatError, match="shape"):
        recognizer.describe(np.zeros((10, 2), np.float32))


def test_model_index_mismatch(make_tiny_onnx: object, tmp_path: Path) -> None:
    first = PlaceRecognizer.from_files(make_tiny_onnx(name="first", seed=0))  # type: ignore[operator]
    first.add_batch(scans(2))
    first.save(tmp_path / "db" / "index.faiss")
    other_model = make_tiny_onnx(name="second", seed=1)  # type: ignore[operator]
    with pytest.raises(IndexMismatchError, match="sha256") as caught:
        PlaceRecognizer.from_files(other_model, tmp_path / "db" / "index.faiss")
    assert str(tmp_path / "db" / "index.json") in str(caught.value)
    second = PlaceRecognizer.from_files(other_model)
    with pytest.raises(IndexMismatchError, match="sha256"):
        second.load(tmp_path / "db" / "index.faiss")
    with pytest.raises(IndexMismatchError, match="sha256"):
        PlaceRecognizer(other_model, first.database)


def test_missing_files(tiny_onnx_model: Path, tmp_path: Path) -> None:
    missing_model = tmp_path / "absent.onnx"
    with pytest.raises(ModelFileError) as caught:
        PlaceRecognizer.from_files(missing_model)
    assert "absent" in str(caught.value)
    with pytest.raises(IndexMismatchError, match="not found") as caught:
        PlaceRecognizer.from_files(tiny_onnx_model, tmp_path / "nothing.faiss")
    assert str(tmp_path / "nothing.json") in str(caught.value)
    with pytest.raises(IndexMismatchError, match="not found"):
        PlaceRecognizer.from_database(tmp_path / "nothing.faiss")


def test_database_remembering_a_moved_model(tiny_onnx_model: Path, tmp_path: Path) -> None:
    recognizer = PlaceRecognizer.from_files(tiny_onnx_model, threads=1)
    recognizer.add(scans(1)[0])
    recognizer.save(tmp_path / "map.faiss")
    moved = tmp_path / "moved.onnx"
    tiny_onnx_model.rename(moved)
    tiny_onnx_model.with_suffix(".json").rename(moved.with_suffix(".json"))
    with pytest.raises(ModelFileError, match="--model") as caught:
        PlaceRecognizer.from_database(tmp_path / "map.faiss")
    assert str(tmp_path / "map.json") in str(caught.value)
    assert len(PlaceRecognizer.from_database(tmp_path / "map.faiss", moved)) == 1


def test_index_spec_for_new_databases(tiny_onnx_model: Path) -> None:
    recognizer = PlaceRecognizer(tiny_onnx_model, index_spec=IndexSpec(index_type="hnsw"))
    recognizer.add_batch(scans(5))
    assert recognizer.database.storage == "hnsw"
    assert recognizer.query(scans(5)[2], k=1)[0].row == 2
    with pytest.raises(ValueError, match="new database"):
        PlaceRecognizer(tiny_onnx_model, PlaceDatabase(256), index_spec=IndexSpec())


def test_default_model_is_explained_when_absent() -> None:
    try:
        path = default_model_path()
    except ModelFileError as err:
        assert "default.onnx" in str(err) and "--model" in str(err)
    else:
        assert path.is_file() and path.with_suffix(".json").is_file()
