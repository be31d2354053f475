"""Reading KITTI's sweep and image files, shared by the object and raw loaders; the image-size rule.

This is the numpy edge of the package: files are decoded with numpy / OpenCV and leave as tensors.

Image size rule:
    The camera image's own size is what the correspondences are computed against (KITTI object images vary
    between 1224 x 370 and 1242 x 376). It is checked against what the calibration implies:

    - when the calibration states the rectified image size (KITTI raw ``S_rect_02``), the image must have
      exactly that size;
    - otherwise (KITTI object calibrations state no size) the principal point must lie near the image
      centre: ``|2 c_x - W| <= tol * W`` and ``|2 c_y - H| <= tol * H`` with ``tol = 0.1`` by default (KITTI:
      2.7 % and 3.7 %). A resized image, a crop or another camera's image fails this test.

    A mismatch raises ``ValueError`` naming the image file, its size and the expected size.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor

from fuseseg_geo.pointcloud import read_float32_rows

__all__ = ["check_image_size", "read_image", "read_velodyne"]

_FIELDS = ("x", "y", "z", "reflectance")  # float32 each, 16 bytes a point


def read_velodyne(path: str | Path) -> Tensor:
    """Read a KITTI Velodyne sweep (``.bin`` of float32 rows x, y, z, reflectance), keeping the scan order.

    An empty file is an empty sweep (0, 4); NaN rows are returned as they are (the sample builder excludes
    them from the projection and labels them ``IGNORE_INDEX``).

    Args:
        path: the ``.bin`` file.

    Returns:
        (N, 4) float32 points.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: its length is not a multiple of 16 bytes (a truncated or foreign file).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Velodyne sweep not found: {path} (expected float32 x, y, z, reflectance)")
    return torch.from_numpy(read_float32_rows(path, _FIELDS))  # a fresh, writable array: no copy needed


def read_image(path: str | Path) -> Tensor:
    """Read a colour image as (3, H, W) float32 RGB in [0, 1].

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: OpenCV cannot decode it, or it is not a 3-channel 8-bit image.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"camera image not found: {path} (expected an 8-bit colour PNG)")
    bgr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if bgr is None:
        raise ValueError(f"{path}: cannot be decoded as an image (expected an 8-bit colour PNG)")
    if bgr.dtype != np.uint8 or bgr.ndim != 3 or bgr.shape[2] != 3:
        shape = f"{bgr.shape} {bgr.dtype}"
        raise ValueError(f"{path}: expected an 8-bit 3-channel colour image, got an array of {shape}")
    # OpenCV decodes BGR, H x W x 3. cv2.split de-interleaves the planes in one fast pass; each plane is then
    # divided straight into its place of the (3, H, W) float32 result (torch's promoting division takes 3x as long).
    rgb = np.empty((3, *bgr.shape[:2]), dtype=np.float32)
    for plane, channel in zip(rgb, reversed(cv2.split(bgr))):
        np.divide(channel, np.float32(255.0), out=plane, dtype=np.float32)
    return torch.from_numpy(rgb)


def check_image_size(
    image: Tensor,
    p_rect: Tensor,
    source: str | Path,
    expected_size: tuple[int, int] | None = None,
    tolerance: float = 0.1,
) -> None:
    """Apply the module's image size rule.

    Args:
        image: (3, H, W) image.
        p_rect: (3, 4) rectified projection matrix of the camera.
        source: the image file, for the error message.
        expected_size: (H, W) stated by the calibration, if it states one.
        tolerance: relative deviation of ``2 * principal point`` from the size allowed without a stated size.

    Raises:
        ValueError: the image does not fit the calibration.
    """
    height, width = int(image.shape[-2]), int(image.shape[-1])
    if expected_size is not None:
        if (height, width) != tuple(expected_size):
            raise ValueError(
                f"{source}: image is {height} x {width} (H x W) but the calibration states "
                f"{expected_size[0]} x {expected_size[1]}"
            )
        return
    cx, cy = float(p_rect[0, 2]), float(p_rect[1, 2])
    if abs(2 * cx - width) > tolerance * width or abs(2 * cy - height) > tolerance * height:
        raise ValueError(
            f"{source}: image is {height} x {width} (H x W) but the calibration's principal point "
            f"({cx:.1f}, {cy:.1f}) implies about {2 * cy:.0f} x {2 * cx:.0f} (tolerance {tolerance:.0%}); "
            "was the image resized or taken by another camera?"
        )
