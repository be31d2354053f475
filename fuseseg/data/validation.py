"""The checks a camera frame must pass before it becomes a sample: one path for the data sets and ``fuseseg infer``.

A frame whose image does not fit its calibration, or whose calibration cannot project, still yields a sample
(points simply miss the image), so without these checks it would train or predict on wrong correspondences
without a word. Both the data sets (:mod:`fuseseg.data.kitti_object`, :mod:`fuseseg.data.kitti_raw`) and
:mod:`fuseseg.engine.infer` call :func:`check_frame`, so the two cannot drift apart.

Checks:

- the rectified projection (KITTI ``P2`` / ``P_rect_02``) has positive, finite focal lengths and an invertible
  left 3 x 3 (an all-zero matrix puts every point at depth 0);
- the rectifying rotation (``R0_rect`` / ``R_rect_00``) and the rotation part of ``Tr_velo_to_cam`` are
  rotations: orthonormal to 1e-3 with determinant +1 (an all-zero matrix collapses every point onto the camera
  centre);
- the image size rule of :mod:`fuseseg.data.kitti_io` (the size the calibration states, else the principal
  point near the image centre): a half-size image or another camera's image fails it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from torch import Tensor

from fuseseg.data.kitti_io import check_image_size
from fuseseg_geo import LidarCameraCalibration

__all__ = ["ROTATION_TOLERANCE", "check_calibration", "check_frame"]

#: Largest |R R^T - I| entry accepted for a rotation (KITTI's files: below 1e-6).
ROTATION_TOLERANCE = 1e-3


# The checks run once per frame on 3 x 3 / 3 x 4 matrices: numpy, whose small-array operations cost about a tenth of
# torch's per-operation dispatch (the matrices are float64 on the host, so .numpy() is a view).
def _host(matrix: Tensor) -> np.ndarray:
    return matrix.detach().cpu().numpy()


def _rotation_problem(r: np.ndarray) -> str | None:
    error = float(np.abs(r @ r.T - np.eye(3)).max())
    det = float(np.linalg.det(r))
    if error > ROTATION_TOLERANCE or det <= 0:
        zeros = " (all zeros)" if not np.abs(r).sum() > 0 else ""
        return f"is not a rotation{zeros}: |R R^T - I| = {error:.3g}, det = {det:.3g}"
    return None


def check_calibration(calib: LidarCameraCalibration, source: str | Path) -> None:
    """Refuse a calibration that cannot project (see the module docstring).

    Args:
        calib: the frame's calibration.
        source: its file, for the message.

    Raises:
        ValueError: naming the file, the matrix and what is wrong with it.
    """
    p = _host(calib.p_rect)
    fx, fy = float(p[0, 0]), float(p[1, 1])
    if not (fx > 0 and fy > 0) or abs(float(np.linalg.det(p[:, :3]))) < 1e-12:
        zeros = " (all zeros)" if not np.abs(p).sum() > 0 else ""
        raise ValueError(
            f"{source}: the rectified projection P_rect (KITTI P2) is degenerate{zeros}: focal lengths "
            f"fx = {fx:g}, fy = {fy:g}; expected positive focal lengths and an invertible left 3 x 3"
        )
    for name, matrix in (("rectifying rotation R_rect (KITTI R0_rect)", _host(calib.r_rect)),
                         ("rotation of Tr_velo_to_cam", _host(calib.velo_to_cam)[:, :3])):  # fmt: skip
        problem = _rotation_problem(matrix)
        if problem is not None:
            raise ValueError(f"{source}: the {name} {problem}")


def check_frame(
    image: Tensor,
    calib: LidarCameraCalibration,
    image_source: str | Path,
    calib_source: str | Path,
    *,
    expected_size: tuple[int, int] | None = None,
    tolerance: float = 0.1,
) -> None:
    """Every check of the module docstring, for one frame.

    Args:
        image: ``(3, H, W)`` camera image.
        calib: its calibration.
        image_source: the image file, for the messages.
        calib_source: the calibration file, for the messages.
        expected_size: ``(H, W)`` the calibration states (default: ``calib.image_size``, KITTI raw's S_rect).
        tolerance: of the principal-point test (see :func:`fuseseg.data.kitti_io.check_image_size`).

    Raises:
        ValueError: the first failed check, naming the file.
    """
    check_calibration(calib, calib_source)
    size = expected_size if expected_size is not None else getattr(calib, "image_size", None)
    check_image_size(image, calib.p_rect, image_source, expected_size=size, tolerance=tolerance)
