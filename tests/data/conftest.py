"""Fixtures of the data tests: the bundled KITTI object frames, and writable copies of them."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from fuseseg_geo import samples


@pytest.fixture(scope="session")
def kitti_root() -> Path:
    """The bundled KITTI object root (holds ``training/``); read-only."""
    return samples.kitti_object_root()


@pytest.fixture
def kitti_copy(tmp_path: Path, kitti_root: Path) -> Path:
    """A writable copy of the bundled KITTI object root, for tests that break its files."""
    shutil.copytree(kitti_root / "training", tmp_path / "kitti" / "training")
    return tmp_path / "kitti"
