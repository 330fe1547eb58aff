"""The place database's split into modules keeps every import path callers use."""

from __future__ import annotations

import importlib

import pytest

# Names code imports from pnpgap_infer.index (the package, the fleet backends, the CLI, tests).
INDEX_NAMES = (
    "DATABASE_KIND",
    "FORMAT_VERSION",
    "INDEX_TYPES",
    "UNIT_NORM_TOLERANCE",
    "IndexSpec",
    "Match",
    "PlaceDatabase",
    "manifest_path_for",
    "map_model_file",
    "read_manifest",
    "ConcurrentWriteError",
    "IndexMismatchError",
    "ModelContractError",
    "NO_SEGMENT",
)


@pytest.mark.parametrize("name", INDEX_NAMES)
def test_index_keeps_its_names(name: str) -> None:
    index = importlib.import_module("pnpgap_infer.index")
    assert hasattr(index, name), f"pnpgap_infer.index.{name} is gone"


def test_public_names_are_listed() -> None:
    index = importlib.import_module("pnpgap_infer.index")
    assert set(index.__all__) <= set(INDEX_NAMES)
    assert "UNIT_NORM_TOLERANCE" in index.__all__


@pytest.mark.parametrize(
    ("module", "name"),
    [
        ("pnpgap_infer._index_metadata", "pose_columns"),
        ("pnpgap_infer._index_save", "write_durable"),  # patched by the crash tests
        ("pnpgap_infer._index_load", "read_data_files"),  # patched by the reader-retry test
    ],
)
def test_helpers_live_where_callers_patch_them(module: str, name: str) -> None:
    assert hasattr(importlib.import_module(module), name)


def test_errors_are_the_library_ones() -> None:
    from pnpgap_infer import errors, index

    assert index.ConcurrentWriteError is errors.ConcurrentWriteError
    assert index.IndexMismatchError is errors.IndexMismatchError
    assert index.ModelContractError is errors.ModelContractError
