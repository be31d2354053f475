"""One LiDAR sweep with a ring column and one camera with lens distortion: OpenCalib frames, or any such pair.

OpenCalib (SensorsCalibration) writes a frame as ``calib.pcd`` (PCD with ``x y z intensity ring timestamp``),
``calib.jpg`` (the raw, distorted image) and ``calib.txt`` (``K:``, ``D:``, ``T:``; or the calibration as an
``*-intrinsic.json`` / ``*-extrinsic.json`` pair, :meth:`fuseseg_geo.Camera.from_opencalib`). Any sweep that
:func:`fuseseg_geo.read_point_cloud` reads (PCD, nuScenes ``.pcd.bin``) pairs with any :class:`fuseseg_geo.Camera`
the same way.

The range image's rows are the sweep's ring column through the sensor's beam table (``sensor``, ``"fit"`` by
default: a table fitted to the sweep itself, :meth:`fuseseg_geo.SensorSpec.fit`, for a LiDAR without a preset).
The correspondences go through the camera's distortion model, so that they point at the raw image's pixels; the
image is used as it is (not undistorted). The frames carry no labels: every label is ``IGNORE_INDEX``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from fuseseg.data.kitti_io import read_image
from fuseseg.data.rig_sample import (
    build_rig_sample,
    range_projector,
    resize_image,
    scaled_size,
    sensor_from_config,
    single_camera,
)
from fuseseg.data.sample import IGNORE_INDEX
from fuseseg_geo import Camera, CameraRig, SensorSpec, read_point_cloud

if TYPE_CHECKING:
    from fuseseg.config import DataConfig

__all__ = ["OpenCalibFrame", "read_ring_sweep", "read_single_camera_sample"]


@dataclass(frozen=True)
class OpenCalibFrame:
    """The files of one frame: a sweep, an image and the calibration (``calib.txt``, or the JSON pair).

    Attributes:
        cloud: the point cloud (``.pcd``, ``.pcd.bin``, ``.bin``; it must have a ring column).
        image: the camera image (raw, with the lens distortion).
        calib: ``calib.txt`` or the ``*-intrinsic.json``.
        extrinsic: the ``*-extrinsic.json`` when ``calib`` is the intrinsic JSON; None for ``calib.txt``.
    """

    cloud: Path
    image: Path
    calib: Path
    extrinsic: Path | None = None

    @property
    def velodyne(self) -> Path:
        """The sweep (the name ``fuseseg infer`` gives every frame's point cloud)."""
        return self.cloud

    @property
    def stem(self) -> str:
        """The frame's name: its folder's name when the cloud is OpenCalib's ``calib.pcd``, else the cloud's stem."""
        return self.cloud.parent.name if self.cloud.name == "calib.pcd" else self.cloud.name.split(".")[0]

    @classmethod
    def from_folder(cls, folder: str | Path) -> OpenCalibFrame:
        """An OpenCalib frame folder (``calib.pcd``, ``calib.jpg`` or ``.png``, ``calib.txt``).

        Raises:
            FileNotFoundError: a file is missing (all missing ones are named).
        """
        folder = Path(folder)
        image = next((folder / f"calib{ext}" for ext in (".jpg", ".png") if (folder / f"calib{ext}").is_file()), None)
        missing = [str(p) for p in (folder / "calib.pcd", folder / "calib.txt") if not p.is_file()]
        if image is None:
            missing.append(str(folder / "calib.jpg"))
        if missing:
            raise FileNotFoundError(f"OpenCalib frame {folder} lacks {', '.join(missing)}")
        assert image is not None
        return cls(folder / "calib.pcd", image, folder / "calib.txt")

    def read_sample(self, data: DataConfig) -> dict[str, Any]:
        """The frame's sample with the data settings of a configuration (``data.sensor``, ``range_width``,
        ``fov_deg``, ``image_scale``, ``azimuth_origin_deg``), as ``fuseseg infer`` reads it."""
        return read_single_camera_sample(
            self,
            sensor=data.sensor,
            range_width=data.range_width,
            fov_deg=data.fov_deg,
            image_scale=data.image_scale,
            azimuth_origin_deg=data.azimuth_origin_deg or 0.0,
        )

    def camera(self, image_size: tuple[int, int] | None = None) -> Camera:
        """The frame's camera (for the image's size unless ``image_size`` is given)."""
        if self.extrinsic is not None:
            return Camera.from_opencalib(self.calib, self.extrinsic, image_size=image_size)
        return Camera.from_opencalib(self.calib, image_size=image_size)


def read_ring_sweep(path: str | Path) -> tuple[torch.Tensor, torch.Tensor]:
    """``(points (N, 4) float32 x, y, z, intensity, ring (N,) int64)`` of a point cloud with a ring column.

    Raises:
        ValueError: the file has no ring column (naming it and the fields it has).
    """
    cloud = read_point_cloud(path)
    if "ring" not in cloud:
        raise ValueError(f"{path}: no ring column (fields {sorted(cloud)}); the range image takes its rows from it")
    intensity = cloud.get("intensity", np.zeros_like(cloud["x"]))
    points = np.stack([cloud["x"], cloud["y"], cloud["z"], intensity], 1).astype(np.float32)
    return torch.from_numpy(points), torch.from_numpy(cloud["ring"].astype(np.int64))


def read_single_camera_sample(
    frame: OpenCalibFrame,
    *,
    sensor: str | Mapping[str, Any] | SensorSpec = "fit",
    range_width: int = 512,
    fov_deg: Sequence[float] = (-45.0, 45.0),
    image_scale: float = 1.0,
    azimuth_origin_deg: float = 0.0,
    camera: Camera | None = None,
) -> dict[str, Any]:
    """The one-camera sample (:class:`fuseseg.data.Sample`, unlabelled) of a sweep and a distorted camera.

    Args:
        frame: the files.
        sensor: the LiDAR: a :class:`~fuseseg_geo.SensorSpec`, or a ``data.sensor`` value (a preset name,
            ``"fit"``, a table).
        range_width: range-image columns over ``fov_deg``.
        fov_deg: azimuth field of view ``(min, max)`` in degrees.
        image_scale: resize the image by this factor (the camera follows, :meth:`Camera.resized`).
        azimuth_origin_deg: the forward direction's azimuth in the LiDAR frame (OpenCalib's LiDAR: x forward, 0).
        camera: the camera to use instead of the frame's calibration (e.g. ``frame.camera().pinhole()`` to see
            what ignoring the lens costs).

    Raises:
        FileNotFoundError: a file is missing.
        ValueError: no ring column, ring numbers outside the sensor's beams, an image of another size than its
            calibration's (each naming the file).

    Example:
        >>> from fuseseg_geo import samples
        >>> sample = read_single_camera_sample(OpenCalibFrame.from_folder(samples.opencalib_frame_dir("1")))
        >>> tuple(sample["range_image"].shape), tuple(sample["image"].shape), int(sample["corr_mask"].sum())
        ((5, 64, 512), (3, 1200, 1920), 12663)
    """
    points, ring = read_ring_sweep(frame.cloud)
    image = read_image(frame.image)
    size = (int(image.shape[1]), int(image.shape[2]))
    camera = camera or frame.camera(size)
    camera.check_image(image, name=str(frame.image))
    if image_scale != 1.0:
        scaled = scaled_size(size, image_scale)
        image = resize_image(image, scaled)
        camera = camera.resized(scaled)
    spec = sensor if isinstance(sensor, SensorSpec) else sensor_from_config(sensor, points, ring)
    labels = torch.full((points.shape[0],), IGNORE_INDEX, dtype=torch.int64)
    projector = range_projector(spec, range_width, fov_deg, azimuth_origin_deg)
    try:
        sample = build_rig_sample(points, labels, [image], CameraRig([camera]), projector=projector,
                                  name=frame.stem, beam_ids=ring)  # fmt: skip
    except ValueError as error:
        raise ValueError(f"{frame.cloud}: {error}") from error
    return single_camera(sample)
