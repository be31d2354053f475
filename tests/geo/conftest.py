"""Real bundled KITTI frames, loaded once per session, for the geometry tests."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
import torch

from fuseseg_geo import (
    Camera,
    CameraRig,
    Correspondences,
    LidarCameraCalibration,
    RangeImage,
    RangeProjector,
    read_mmdet3d_info,
    read_point_cloud,
    samples,
)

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


@dataclass
class NuScenesFrame:
    """The bundled nuScenes frame: LIDAR_TOP sweep (x right, y forward, z up; ring 0 lowest) and its six cameras."""

    points: np.ndarray  # (N, 4) float32 x, y, z, intensity
    ring: np.ndarray  # (N,) int64 0..31
    rig: CameraRig
    info: dict  # data_list[0] of the info


@dataclass
class OpenCalibFrame:
    """A bundled OpenCalib frame: a 64-ring LiDAR and one distorted 1920 x 1200 camera."""

    name: str
    cloud: dict[str, np.ndarray]
    camera: Camera

    @property
    def xyz(self) -> np.ndarray:  # (N, 3) float64
        return np.stack([self.cloud["x"], self.cloud["y"], self.cloud["z"]], 1).astype(np.float64)


@pytest.fixture(scope="session")
def nuscenes() -> NuScenesFrame:
    cloud = read_point_cloud(samples.nuscenes_lidar_path())
    points = np.stack([cloud["x"], cloud["y"], cloud["z"], cloud["intensity"]], 1)
    info = read_mmdet3d_info(samples.nuscenes_info_path())["data_list"][0]
    return NuScenesFrame(points, cloud["ring"], CameraRig.from_nuscenes_info(samples.nuscenes_info_path()), info)


@pytest.fixture(scope="session")
def opencalib_frames() -> dict[str, OpenCalibFrame]:
    out = {}
    for name in samples.OPENCALIB_FRAMES:
        folder = samples.opencalib_frame_dir(name)
        out[name] = OpenCalibFrame(
            name, read_point_cloud(folder / "calib.pcd"), Camera.from_opencalib(folder / "calib.txt")
        )
    return out


@pytest.fixture(scope="session", params=samples.OPENCALIB_FRAMES)
def opencalib(request: pytest.FixtureRequest, opencalib_frames: dict[str, OpenCalibFrame]) -> OpenCalibFrame:
    return opencalib_frames[request.param]
