"""Real bundled KITTI frames, loaded once per session, for the geometry tests."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
import torch

from fuseseg_geo import Correspondences, LidarCameraCalibration, RangeImage, RangeProjector, samples

IMAGE_SIZE = (375, 1242)


@dataclass
class Frame:
    name: str
    points: np.ndarray  # (N, 4) float32
    calibration: LidarCameraCalibration
    range_image: RangeImage
    correspondences: Correspondences

    @property
    def target_xy(self) -> torch.Tensor:  # (1, M, 2) range-pixel centres of the in-image correspondences
        return self.correspondences.range_xy[self.correspondences.valid][None]

    @property
    def source_xy(self) -> torch.Tensor:  # (1, M, 2) their image positions
        return self.correspondences.image_xy[self.correspondences.valid][None]


def load_frame(name: str) -> Frame:
    root = samples.kitti_object_root() / "training"
    points = np.fromfile(root / "velodyne" / f"{name}.bin", dtype=np.float32).reshape(-1, 4)
    calibration = LidarCameraCalibration.from_kitti_object(root / "calib" / f"{name}.txt")
    range_image = RangeProjector()(points)
    return Frame(name, points, calibration, range_image, calibration.correspondences(range_image, IMAGE_SIZE))


@pytest.fixture(scope="session")
def frames() -> dict[str, Frame]:
    return {name: load_frame(name) for name in samples.KITTI_OBJECT_FRAMES}


@pytest.fixture(scope="session", params=samples.KITTI_OBJECT_FRAMES)
def frame(request: pytest.FixtureRequest, frames: dict[str, Frame]) -> Frame:
    return frames[request.param]
