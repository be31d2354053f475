"""Fixtures of the data tests: the bundled KITTI object frames, and writable copies of them."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

import pytest
import torch

from fuseseg.data import IGNORE_INDEX
from fuseseg.data.sample import Sample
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


def _fake_sample(n: int, m: int, width: int = 16, image_hw: tuple[int, int] = (6, 10), name: str = "f") -> Sample:
    g = torch.Generator().manual_seed(n * 31 + m)
    mask = torch.rand(64, width, generator=g) > 0.3
    labels = torch.randint(0, 4, (64, width), generator=g)
    labels[~mask] = IGNORE_INDEX
    index = torch.full((64, width), -1, dtype=torch.int64)
    index[mask] = torch.arange(int(mask.sum())) % max(n, 1)
    return Sample(
        range_image=torch.randn(5, 64, width, generator=g),
        mask=mask,
        labels=labels,
        index=index,
        image=torch.rand(3, *image_hw, generator=g),
        corr_range_xy=torch.rand(m, 2, generator=g),
        corr_image_xy=torch.rand(m, 2, generator=g),
        corr_mask=torch.ones(m, dtype=torch.bool),
        corr_depth=torch.rand(m, generator=g) * 50,
        corr_range=torch.rand(m, generator=g) * 50,
        focal_px=torch.tensor(721.5),
        points=torch.randn(n, 4, generator=g),
        point_labels=torch.randint(0, 4, (n,), generator=g),
        point_pixel=torch.randint(0, 16, (n, 2), generator=g),
        calibration=torch.randn(3, 4, dtype=torch.float64, generator=g),
        name=name,
    )


@pytest.fixture
def fake_sample() -> Callable[..., Sample]:
    """``fake_sample(n, m, width=16, image_hw=(6, 10), name="f")``: a random sample of N points, M correspondences."""
    return _fake_sample
