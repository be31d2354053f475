"""Data sets from a configuration: every file source on the bundled data, and the image scaling's geometry."""

from __future__ import annotations

import pytest
import torch

from fuseseg.config import load_config
from fuseseg.engine.data import build_dataset, scale_sample_image, source_dataset
from fuseseg_geo import samples


def _reprojected(sample: dict) -> torch.Tensor:
    """Image positions (corner convention) of the correspondences' points, through the sample's calibration."""
    col_row = sample["corr_range_xy"].floor().long()
    index = sample["index"][col_row[:, 1], col_row[:, 0]]
    xyz1 = torch.cat([sample["points"][index, :3].double(), torch.ones(len(index), 1, dtype=torch.float64)], 1)
    uvw = xyz1 @ sample["calibration"].T
    return (uvw[:, :2] / uvw[:, 2:]).float() + 0.5


def test_kitti_object_source_and_scaling_keep_the_geometry() -> None:
    cfg = load_config(overrides=["data.source=kitti-object", f"data.root={samples.kitti_object_root()}",
                                 "data.train_split=all"])  # fmt: skip
    data = source_dataset(cfg.data, "train")
    assert len(data) == 2  # type: ignore[arg-type]
    sample = data[0]
    assert torch.allclose(_reprojected(sample), sample["corr_image_xy"], atol=1e-3)
    small = scale_sample_image(sample, 0.25)
    h, w = sample["image"].shape[-2:]
    assert tuple(small["image"].shape) == (3, round(h / 4), round(w / 4))
    # The scaled calibration still maps every correspondence's point to its (scaled) image position.
    assert torch.allclose(_reprojected(small), small["corr_image_xy"], atol=1e-3)
    assert float(small["corr_image_xy"][:, 0].max()) <= round(w / 4)
    assert float(small["corr_image_xy"][:, 1].max()) <= round(h / 4)


def test_kitti_object_needs_a_split_file_or_all() -> None:
    cfg = load_config(overrides=["data.source=kitti-object", f"data.root={samples.kitti_object_root()}"])
    with pytest.raises(FileNotFoundError, match="kitti-object has no built-in 'train' split"):
        source_dataset(cfg.data, "train")


def test_squeezeseg_npy_source() -> None:
    cfg = load_config(overrides=["data.source=squeezeseg-npy", f"data.root={samples.squeezeseg_npy_dir()}",
                                 "data.train_split=all", "data.image_scale=0.5"])  # fmt: skip
    data = build_dataset(cfg.data, "train", train=True)
    assert len(data) == 2  # type: ignore[arg-type]
    sample = data[0]
    assert sample["points"].shape == (0, 4)  # the point lists are dropped for training
    assert float(sample["calibration"].abs().sum()) == 0.0  # no camera stays no camera
    bad = load_config(overrides=["data.source=squeezeseg-npy", f"data.root={samples.squeezeseg_npy_dir()}",
                                 "data.range_width=128"])  # fmt: skip
    with pytest.raises(ValueError, match="64 x 512"):
        source_dataset(bad.data, "train")


def test_missing_split_file() -> None:
    cfg = load_config(overrides=["data.source=kitti-object", f"data.root={samples.kitti_object_root()}",
                                 "data.train_split=/nonexistent/frames.txt"])  # fmt: skip
    with pytest.raises(FileNotFoundError, match="split file not found"):
        source_dataset(cfg.data, "train")
