"""LiDAR-camera calibration: KITTI calibration files, the projection x = P X and range/image correspondences.

Convention:
    ``projection = P_rect @ R_rect @ T_velo_to_cam`` (R_rect and T padded to 4 x 4) maps a homogeneous LiDAR
    point to homogeneous pixel coordinates. :meth:`LidarCameraCalibration.project` returns KITTI's own pixel
    coordinates ``(u, v)``, in which the centre of the top-left pixel is ``(0, 0)``, and the depth ``w`` (the third
    homogeneous coordinate, the distance along the optical axis). Everything frame-like in :mod:`fuseseg_geo`
    (range images, correspondences, warps) uses the *corner* convention instead: a frame of size ``(H, W)`` spans
    ``[0, W] x [0, H]`` and pixel ``(r, c)`` has its centre at ``(c + 0.5, r + 0.5)``; so
    ``image_xy = (u + 0.5, v + 0.5)`` and ``floor(image_xy)`` is the pixel a point falls in.
    A point is visible when ``depth > 0`` and ``0 <= image_xy < (W, H)``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from fuseseg_geo._checks import as_tensor, check_size, on_host
from fuseseg_geo.camera import Camera, Correspondences, range_image_correspondences
from fuseseg_geo.range_image import RangeImage

__all__ = ["Correspondences", "LidarCameraCalibration", "read_calibration_file"]


def read_calibration_file(path: str | Path) -> dict[str, np.ndarray]:
    """Read a KITTI calibration text file (``key: v1 v2 ...`` lines) into float64 arrays.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: the file is not text (e.g. an image passed by mistake), a line is not ``key: numbers``, or a
            key appears on two lines (which one holds the calibration is ambiguous).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"calibration file not found: {path}")
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text calibration file (binary content, e.g. an image)") from None
    if "\x00" in text:
        raise ValueError(f"{path}: not a text calibration file (binary content, e.g. an image)")
    entries: dict[str, np.ndarray] = {}
    lines: dict[str, int] = {}  # the line each key came from
    for number, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        if not sep:
            raise ValueError(f"{path}:{number}: expected 'key: values', got {line[:60]!r}")
        key = key.strip()
        try:
            values = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError:
            if key == "calib_time":  # raw calibration files carry a timestamp line
                continue
            raise ValueError(f"{path}:{number}: values of {key!r} are not numbers: {rest[:60]!r}") from None
        if key in lines:
            raise ValueError(f"{path}:{number}: key {key!r} appears again (first on line {lines[key]})")
        entries[key], lines[key] = values, number
    return entries


def _entry(entries: dict[str, np.ndarray], key: str, size: int, path: Path) -> np.ndarray:
    if key not in entries:
        raise ValueError(f"{path}: missing entry {key!r} (found {sorted(entries)})")
    values = entries[key]
    if values.size != size:
        raise ValueError(f"{path}: entry {key!r} must hold {size} numbers, got {values.size}")
    if not np.isfinite(values).all():
        raise ValueError(f"{path}: entry {key!r} holds non-finite values ({values.tolist()})")
    return values


def _homogeneous(matrix: Tensor) -> Tensor:
    out = torch.eye(4, dtype=matrix.dtype, device=matrix.device)
    out[: matrix.shape[0], : matrix.shape[1]] = matrix
    return out


class LidarCameraCalibration:
    """Calibration of one camera against the LiDAR (KITTI's P_rect, R_rect, Tr_velo_to_cam).

    One way to make a :class:`~fuseseg_geo.Camera` (:meth:`camera`), for KITTI's files and rectified images.

    Args:
        p_rect: ``(3, 4)`` rectified camera projection (KITTI ``P2``).
        r_rect: ``(3, 3)`` rectifying rotation (KITTI ``R0_rect``).
        velo_to_cam: ``(3, 4)`` rigid LiDAR-to-camera transform (KITTI ``Tr_velo_to_cam``).
        image_size: ``(H, W)`` of the rectified image where the files say it (KITTI raw ``S_rect_0c``), else None.

    All matrices are kept as float64 tensors; :meth:`project` computes in the dtype of its input.
    """

    def __init__(
        self,
        p_rect: Tensor | np.ndarray,
        r_rect: Tensor | np.ndarray,
        velo_to_cam: Tensor | np.ndarray,
        image_size: tuple[int, int] | None = None,
    ):
        self.image_size = None if image_size is None else check_size(image_size, "image_size")
        self.p_rect = as_tensor(p_rect, "p_rect", torch.float64)
        self.r_rect = as_tensor(r_rect, "r_rect", torch.float64)
        self.velo_to_cam = as_tensor(velo_to_cam, "velo_to_cam", torch.float64)
        for name, matrix, shape in (
            ("p_rect", self.p_rect, (3, 4)),
            ("r_rect", self.r_rect, (3, 3)),
            ("velo_to_cam", self.velo_to_cam, (3, 4)),
        ):
            if tuple(matrix.shape) != shape:
                raise ValueError(f"Invalid shape for {name}, expected {shape}. Got {tuple(matrix.shape)}")
            # numpy on the host (a view): a dozen numbers, where a torch reduction costs its dispatch many times over
            finite = np.isfinite(matrix.detach().numpy()).all() if on_host(matrix) else torch.isfinite(matrix).all()
            if not bool(finite):
                raise ValueError(f"{name} holds non-finite values")

    def __repr__(self) -> str:
        return f"LidarCameraCalibration(projection=\n{self.projection.numpy()})"

    # ------------------------------------------------------------------------------------------- loading
    @classmethod
    def from_kitti_object(cls, path: str | Path, camera: int = 2) -> LidarCameraCalibration:
        """Read a KITTI object-benchmark ``calib/*.txt`` (P0..P3, R0_rect, Tr_velo_to_cam)."""
        path = Path(path)
        entries = read_calibration_file(path)
        return cls(
            _entry(entries, f"P{camera}", 12, path).reshape(3, 4),
            _entry(entries, "R0_rect", 9, path).reshape(3, 3),
            _entry(entries, "Tr_velo_to_cam", 12, path).reshape(3, 4),
        )

    @classmethod
    def from_kitti_raw(
        cls, cam_to_cam_path: str | Path, velo_to_cam_path: str | Path, camera: int = 2
    ) -> LidarCameraCalibration:
        """Read KITTI raw ``calib_cam_to_cam.txt`` (``P_rect_0c``, ``R_rect_00``) and ``calib_velo_to_cam.txt``."""
        cam_path, velo_path = Path(cam_to_cam_path), Path(velo_to_cam_path)
        cam = read_calibration_file(cam_path)
        velo = read_calibration_file(velo_path)
        rotation = _entry(velo, "R", 9, velo_path).reshape(3, 3)
        translation = _entry(velo, "T", 3, velo_path).reshape(3, 1)
        size = cam.get(f"S_rect_{camera:02d}")
        if size is not None and size.size != 2:
            raise ValueError(f"{cam_path}: entry 'S_rect_{camera:02d}' must hold 2 numbers (W H), got {size.size}")
        return cls(
            _entry(cam, f"P_rect_{camera:02d}", 12, cam_path).reshape(3, 4),
            _entry(cam, "R_rect_00", 9, cam_path).reshape(3, 3),
            np.concatenate([rotation, translation], 1),
            image_size=None if size is None else (int(size[1]), int(size[0])),
        )

    # ------------------------------------------------------------------------------------------ geometry
    @property
    def projection(self) -> Tensor:
        """``(3, 4)`` float64 LiDAR-to-pixel matrix ``P_rect @ R_rect @ T_velo_to_cam``."""
        return self.p_rect @ _homogeneous(self.r_rect) @ _homogeneous(self.velo_to_cam)

    @property
    def lidar_to_rect(self) -> Tensor:
        """``(4, 4)`` float64 rigid transform from the LiDAR to the rectified camera frame."""
        return _homogeneous(self.r_rect) @ _homogeneous(self.velo_to_cam)

    def project(self, xyz: Tensor | np.ndarray) -> tuple[Tensor, Tensor]:
        """Project LiDAR points to pixels.

        Args:
            xyz: ``(..., N, 3)`` points in the LiDAR frame (tensor or array).

        Returns:
            ``uv`` ``(..., N, 2)`` KITTI pixel coordinates and ``depth`` ``(..., N)``, in ``xyz``'s dtype
            (float64 for integer input). Points at depth 0 get non-finite ``uv``.
        """
        points = as_tensor(xyz, "xyz")
        if points.ndim < 2 or points.shape[-1] != 3:
            raise ValueError(f"Invalid shape for xyz, expected (..., N, 3). Got {tuple(points.shape)}")
        if not points.is_floating_point():
            points = points.to(torch.float64)
        proj = self.projection.to(device=points.device, dtype=points.dtype)
        # (3, 3) @ (..., 3, N): the long axis as BLAS's wide one; an (N, 3) @ (3, 3) product with its inner size
        # of 3 is several times slower on CPU.
        homo = proj[:, :3] @ points.transpose(-1, -2) + proj[:, 3:]  # (..., 3, N)
        depth = homo[..., 2, :]
        # uv is returned row-major, (..., N, 2) with (u, v) adjacent: callers gather and mask it by point, and
        # torch's row gathers from the (2, N)-strided transpose are an order of magnitude slower (as is its
        # transposed copy; stacking the two divided rows costs a third less).
        uv = torch.stack((homo[..., 0, :] / depth, homo[..., 1, :] / depth), -1)
        return uv, depth

    def correspondences(self, range_image: RangeImage, image_size: tuple[int, int]) -> Correspondences:
        """Correspondences between the valid pixels of ``range_image`` and the camera image.

        Args:
            range_image: a :class:`~fuseseg_geo.RangeImage`.
            image_size: ``(H, W)`` of the camera image, e.g. ``(375, 1242)``.

        Returns:
            :class:`Correspondences` with one entry per valid range pixel (row-major order).
        """
        return range_image_correspondences(range_image, self.project, image_size)

    def camera(self, image_size: tuple[int, int] | None = None) -> Camera:
        """This calibration as a :class:`~fuseseg_geo.Camera` of ``image_size`` ``(H, W)`` (default: the size the
        files state); its projection equals :meth:`project` to float rounding."""
        size = self.image_size if image_size is None else image_size
        if size is None:
            raise ValueError("image_size is needed: this calibration's files state no image size")
        return Camera.from_calibration(self, size)

    def hflip(self, image_width: int) -> LidarCameraCalibration:
        """Calibration of the horizontally mirrored pair: LiDAR ``y -> -y`` and image ``u -> W - 1 - u``.

        Projecting a mirrored point with the returned calibration gives the mirrored pixel, exactly, so the
        correspondences of a flipped range image / image pair equal the mirrored correspondences. (Re-projecting
        the mirrored *sweep* agrees too, except for points exactly on a column edge: columns are half-open
        intervals, so such a point lands one column over after mirroring.)
        """
        flip_lidar = torch.diag(torch.tensor([1.0, -1.0, 1.0], dtype=torch.float64))
        flip_image = torch.tensor(
            [[-1.0, 0.0, image_width - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64
        )
        # u' = W - 1 - u in KITTI's pixel convention, i.e. x' = W - x in the corner convention.
        p_rect = flip_image @ self.p_rect
        # The y-mirror on the LiDAR side undoes the mirrored input, so the flipped pair sees the same camera point.
        velo_to_cam = self.velo_to_cam.clone()
        velo_to_cam[:, :3] = velo_to_cam[:, :3] @ flip_lidar
        return LidarCameraCalibration(p_rect, self.r_rect, velo_to_cam, self.image_size)
