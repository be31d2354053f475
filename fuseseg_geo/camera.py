"""A camera of any LiDAR-camera rig: intrinsics, LiDAR-to-camera extrinsic, image size, OpenCV lens distortion.

Convention:
    A LiDAR point ``X`` maps to the camera frame by the rigid ``lidar_to_camera`` ``(4, 4)`` (x right, y down,
    z forward, OpenCV's camera frame), to the normalised plane ``(x / z, y / z)``, through OpenCV's distortion
    model (``k1 k2 p1 p2 [k3 [k4 k5 k6]]``, :func:`kornia.geometry.calibration.distort_points`), then to pixels by
    the intrinsics ``(3, 3)``. :meth:`Camera.project` returns OpenCV's (and KITTI's) pixel coordinates ``(u, v)``,
    in which the centre of the top-left pixel is ``(0, 0)``, and the depth ``z``. Frame-like quantities of
    :mod:`fuseseg_geo` use the corner convention, ``image_xy = (u + 0.5, v + 0.5)``; a point is visible when
    ``depth > 0`` and ``0 <= image_xy < (W, H)``.

    The polynomial distortion model turns back beyond some radius (the distorted radius stops growing), where it
    would fold points from far outside the field of view into the image. :meth:`Camera.project` gives those points
    NaN pixels, so that they are never visible; the radius is :attr:`Camera.max_radius`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import torch
from kornia.geometry.calibration import distort_points, undistort_points
from kornia.geometry.camera import PinholeCamera
from kornia.geometry.linalg import transform_points
from torch import Tensor

from fuseseg_geo._checks import as_tensor, check_size, on_host
from fuseseg_geo.range_image import RangeImage

if TYPE_CHECKING:
    from fuseseg_geo.calibration import LidarCameraCalibration

__all__ = ["Camera", "Correspondences", "check_rigid", "range_image_correspondences"]

DISTORTION_COUNTS = (4, 5, 8)
RIGID_TOLERANCE = 1e-4


class Correspondences(NamedTuple):
    """Range-image / camera-image correspondences of one range image.

    Attributes:
        range_xy: ``(M, 2)`` float32 range-pixel centres ``(col + 0.5, row + 0.5)`` of the ``M`` valid range
            pixels, in row-major order.
        image_xy: ``(M, 2)`` float32 image positions of their points (corner convention); zero for points behind
            the camera or without an image position.
        valid: ``(M,)`` bool, true where the point is in front of the camera and inside the image.
        depth: ``(M,)`` float32 camera depth of the points (negative behind the camera).
    """

    range_xy: Tensor
    image_xy: Tensor
    valid: Tensor
    depth: Tensor


def range_image_correspondences(
    range_image: RangeImage, project: Callable[[Tensor], tuple[Tensor, Tensor]], image_size: tuple[int, int]
) -> Correspondences:
    """Correspondences of the valid pixels of ``range_image`` under any projection (the one path all cameras share).

    Args:
        range_image: a :class:`~fuseseg_geo.RangeImage` with ``(5, H, W)`` data.
        project: maps ``(M, 3)`` float64 LiDAR points to ``(uv (M, 2), depth (M,))`` in OpenCV pixel coordinates.
        image_size: ``(H, W)`` of the camera image.
    """
    height, width = check_size(image_size, "image_size")
    if range_image.data.ndim != 3:
        raise ValueError(
            f"Invalid shape for range_image.data, expected 5xHxW (one range image). Got {tuple(range_image.data.shape)}"
        )
    # The valid pixels in row-major order, as (row, col) pairs: their flat indices gather the points with one
    # index_select (a multiply-add; the division and modulo of flat indices cost twice as much). range_xy is
    # built row-major (torch.nonzero returns its pairs (1, M)-strided): it is gathered by row downstream.
    # On the CPU the index and position arithmetic runs in numpy, a third to a fifth of torch's per-pass cost
    # (the arrays are views); the points themselves are gathered and projected in torch, differentiably.
    range_width = int(range_image.mask.shape[1])
    host = on_host(range_image.mask)
    rows, cols = np.nonzero(range_image.mask.numpy()) if host else torch.nonzero(range_image.mask).unbind(1)
    pixels = rows * range_width + cols
    if host:
        range_xy = torch.from_numpy(np.stack([cols, rows], 1).astype(np.float32) + np.float32(0.5))
        pixels = torch.from_numpy(pixels)
    else:
        range_xy = torch.stack([cols, rows], 1).to(torch.float32) + 0.5
    xyz = range_image.data[:3].reshape(3, -1).index_select(1, pixels).T.to(torch.float64)
    uv, depth = project(xyz)
    if host and uv.dtype in (torch.float32, torch.float64) and not (uv.requires_grad or depth.requires_grad):
        with np.errstate(all="ignore"):  # NaN / inf compare false and a far position casts to inf silently, as in torch
            inside, image_xy = _visible_positions(uv.numpy(), depth.numpy(), width, height, np)
            inside, image_xy = torch.from_numpy(inside), torch.from_numpy(image_xy.astype(np.float32))
    else:
        inside, image_xy = _visible_positions(uv, depth, width, height, torch)
        image_xy = image_xy.to(torch.float32)
    return Correspondences(range_xy, image_xy, inside, depth.to(torch.float32))


def _visible_positions(uv: Any, depth: Any, width: int, height: int, xp: Any) -> tuple[Any, Any]:
    """``(inside (M,), image_xy (M, 2))`` of projected points ``uv (M, 2)``, ``depth (M,)``: in front and in the
    image; corner-convention positions, zero where not placed (behind the camera or not finite). Numpy arrays
    (``xp = np``) or tensors (``xp = torch``): the two spell these operations alike.

    Column by column: torch's passes over (M, 2) with a broadcast (M, 1) mask, or a reduction over its 2, cost
    several times two passes over the columns. NaN and inf positions fail the inside test by themselves.
    """
    in_front = depth > 0
    inside, placed = in_front, in_front
    positions = []
    for axis, size in enumerate((width, height)):
        position = uv[:, axis] + 0.5
        inside = inside & (position >= 0) & (position < size)
        placed = placed & xp.isfinite(position)
        positions.append(position)
    return inside, xp.stack([xp.where(placed, position, 0.0) for position in positions], 1)


def lidar_points(xyz: Tensor | np.ndarray, device: torch.device, owner: str) -> Tensor:
    """``xyz`` ``(..., N, 3)`` as a float tensor on ``device`` (that of the ``owner``, a camera or a rig), checked."""
    points = as_tensor(xyz, "xyz")
    if points.ndim < 2 or points.shape[-1] != 3:
        raise ValueError(f"Invalid shape for xyz, expected (..., N, 3). Got {tuple(points.shape)}")
    if not points.is_floating_point():
        points = points.to(torch.float64)
    if points.device != device:
        raise ValueError(f"xyz is on {points.device}, expected {device} (that of the {owner})")
    return points


def normalised_to_pixels(
    normalised: Tensor, intrinsics: Tensor, distortion: Tensor | None, max_radius: float | Tensor
) -> Tensor:
    """Normalised image coordinates ``(..., N, 2)`` (``x / z``, ``y / z``) to OpenCV pixels, through the lens.

    One camera: ``intrinsics (3, 3)``, ``distortion (n,)`` or None, ``max_radius`` a float. ``K`` cameras at once:
    ``normalised (K, N, 2)``, ``intrinsics (K, 3, 3)``, ``distortion (K, 8)``, ``max_radius (K, 1)``. Points beyond
    ``max_radius``, where the radial model folds back, become NaN rather than a wrong pixel.
    """
    dtype = normalised.dtype
    if distortion is not None:
        eye = torch.eye(3, dtype=dtype, device=normalised.device)
        distorted = distort_points(normalised, eye, distortion.to(dtype))
        if isinstance(max_radius, Tensor) or math.isfinite(max_radius):
            limit = max_radius.to(dtype) if isinstance(max_radius, Tensor) else max_radius
            folded = normalised.detach().norm(dim=-1) > limit
            distorted = torch.where(folded[..., None], torch.full_like(distorted, math.nan), distorted)
        normalised = distorted
    k = intrinsics.to(dtype)
    return normalised @ k[..., :2, :2].transpose(-1, -2) + k[..., None, :2, 2]


def check_rigid(matrix: Tensor, name: str, tolerance: float = RIGID_TOLERANCE) -> None:
    """Raise unless ``matrix`` ``(..., 4, 4)`` is rigid: orthonormal rotation (det +1) within ``tolerance``,
    bottom row ``(0, 0, 0, 1)``, finite."""
    m = matrix.detach().to(torch.float64)
    if not bool(torch.isfinite(m).all()):
        raise ValueError(f"{name} holds non-finite values")
    rotation = m[..., :3, :3]
    eye = torch.eye(3, dtype=m.dtype, device=m.device)
    error = float((rotation.transpose(-1, -2) @ rotation - eye).abs().amax()) if m.numel() else 0.0
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=m.dtype, device=m.device)
    if error > tolerance or not bool((torch.linalg.det(rotation) > 0).all()):
        raise ValueError(
            f"{name} is not rigid: its rotation is off orthonormal by {error:.3g} (tolerance {tolerance}) or is a "
            "reflection; expected a LiDAR-to-camera rotation and translation [R | t; 0 0 0 1]"
        )
    if float((m[..., 3, :] - bottom).abs().amax()) > tolerance:
        raise ValueError(f"Invalid bottom row of {name}, expected (0, 0, 0, 1). Got {m[..., 3, :].tolist()}")


def check_intrinsics(matrix: Tensor, name: str = "intrinsics") -> None:
    """Raise unless ``matrix`` ``(..., 3, 3)`` is ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` with ``fx, fy > 0``."""
    m = matrix.detach().to(torch.float64)
    if not bool(torch.isfinite(m).all()):
        raise ValueError(f"{name} holds non-finite values")
    scale = float(m.abs().amax()) if m.numel() else 1.0
    lower = torch.stack([m[..., 1, 0], m[..., 2, 0], m[..., 2, 1]], -1)
    if float(lower.abs().amax()) > 1e-9 * max(scale, 1.0) or float((m[..., 2, 2] - 1).abs().amax()) > 1e-9:
        raise ValueError(f"{name} must be upper triangular [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {m.tolist()}")
    if not bool(((m[..., 0, 0] > 0) & (m[..., 1, 1] > 0)).all()):
        raise ValueError(f"{name} must have positive focal lengths fx, fy, got {m.tolist()}")


def distortion_max_radius(distortion: np.ndarray | None) -> float:
    """Normalised radius at which the radial part of ``distortion`` stops growing (inf if it always grows).

    The distorted radius is ``f(r) = r N(r^2) / D(r^2)`` with ``N(s) = 1 + k1 s + k2 s^2 + k3 s^3`` and
    ``D(s) = 1 + k4 s + k5 s^2 + k6 s^3``. Its derivative is ``g(s) / D(s)^2`` with the polynomial
    ``g(s) = (N + 2 s N') D - 2 s N D'`` (degree 3 for 4 / 5 coefficients, 6 for 8), so ``f`` grows up to the
    first radius where ``g`` changes sign or the radial factor ``N / D`` does (a pole of the rational model, where
    ``f`` jumps from +inf to -inf). Found exactly: the real roots of ``g``, ``N`` and ``D`` (``numpy.roots``)
    split the radii into intervals of constant signs, and the first root where they turn is refined by
    bisection. Beyond it the model folds points from outside the field of view back into the image; a root where
    ``f`` only flattens and keeps growing is no turning point. The tangential terms are ignored (they are orders
    of magnitude smaller on real lenses).
    """
    if distortion is None:
        return math.inf
    k = np.zeros(8)
    k[: distortion.size] = distortion
    num = np.polynomial.Polynomial([1.0, k[0], k[1], k[4]])
    den = np.polynomial.Polynomial([1.0, k[5], k[6], k[7]])
    s = np.polynomial.Polynomial([0.0, 1.0])
    slope = (num + 2 * s * num.deriv()) * den - 2 * s * num * den.deriv()  # sign of f'(r) at s = r^2

    def folds(x: float) -> bool:  # f stops growing at s = x, or the radial factor N / D is not positive there
        return bool(slope(x) <= 0 or num(x) * den(x) <= 0)

    # The real part of every root of g, N and D: a real root may come out of numpy.roots with an imaginary part
    # (a multiple root, by ~eps^(1/multiplicity)), and a complex one only splits an interval whose signs are
    # checked anyway, so no tolerance decides which roots count as real.
    roots = np.concatenate([poly.trim().roots() for poly in (slope, num, den)])
    candidates = np.unique(roots.real[roots.real > 0])
    if candidates.size == 0:
        return math.inf
    # No root lies strictly between neighbouring candidates, so each interval has the signs of its middle; the
    # first one, from s = 0 (g = N = D = 1), never folds.
    middles = np.concatenate([[0.5 * candidates[0]], 0.5 * (candidates[:-1] + candidates[1:]), [2 * candidates[-1]]])
    for i in range(1, middles.size):
        if folds(middles[i]):
            lo, hi = float(middles[i - 1]), float(middles[i])  # folds is false at lo, true at hi: the root between
            for _ in range(200):  # bisection to float64 resolution
                mid = 0.5 * (lo + hi)
                if not lo < mid < hi:
                    break
                lo, hi = (lo, mid) if folds(mid) else (mid, hi)
            return math.sqrt(lo)
    return math.inf


class Camera:
    """One camera of a rig: intrinsics, LiDAR-to-camera extrinsic, image size and optional OpenCV distortion.

    Args:
        intrinsics: ``(3, 3)`` ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]``, ``fx, fy > 0``, OpenCV pixel coordinates.
        lidar_to_camera: ``(4, 4)`` rigid transform from the LiDAR frame to the camera frame (x right, y down,
            z forward); its rotation must be orthonormal within 1e-4.
        image_size: ``(H, W)`` of the camera's images.
        distortion: ``(4,)``, ``(5,)`` or ``(8,)`` OpenCV coefficients ``k1 k2 p1 p2 [k3 [k4 k5 k6]]``, or None
            for a pinhole camera.

    Tensors are kept as given (so a ``lidar_to_camera`` that requires grad receives gradients through
    :meth:`project`); numpy input becomes float64; float16 / bfloat16 are refused (see :meth:`to`). All tensors
    must share one device; :meth:`project` computes in the dtype of its points.

    Example:
        >>> import torch
        >>> K = torch.tensor([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
        >>> lidar_to_camera = torch.tensor([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]])
        >>> camera = Camera(K, lidar_to_camera, (480, 640))
        >>> uv, depth = camera.project(torch.tensor([[10.0, 1.0, 0.0]]))  # 10 m ahead, 1 m to the left
        >>> uv.tolist(), depth.tolist()
        ([[270.0, 240.0]], [10.0])
    """

    def __init__(
        self,
        intrinsics: Tensor | np.ndarray,
        lidar_to_camera: Tensor | np.ndarray,
        image_size: tuple[int, int],
        distortion: Tensor | np.ndarray | None = None,
    ) -> None:
        self.image_size = check_size(image_size, "image_size")
        self.intrinsics = _floating(intrinsics, "intrinsics")
        self.lidar_to_camera = _floating(lidar_to_camera, "lidar_to_camera")
        if tuple(self.intrinsics.shape) != (3, 3):
            raise ValueError(f"Invalid shape for intrinsics, expected (3, 3). Got {tuple(self.intrinsics.shape)}")
        if tuple(self.lidar_to_camera.shape) != (4, 4):
            raise ValueError(
                f"Invalid shape for lidar_to_camera, expected (4, 4). Got {tuple(self.lidar_to_camera.shape)}"
            )
        check_intrinsics(self.intrinsics)
        check_rigid(self.lidar_to_camera, "lidar_to_camera")
        self.distortion: Tensor | None = None
        if distortion is not None:
            dist = _floating(distortion, "distortion")
            if dist.ndim != 1 or dist.shape[0] not in DISTORTION_COUNTS:
                raise ValueError(
                    f"Invalid shape for distortion, expected 4, 5 or 8 OpenCV coefficients (k1 k2 p1 p2 [k3 [k4 k5 "
                    f"k6]]). Got {tuple(dist.shape)}"
                )
            if not bool(torch.isfinite(dist.detach()).all()):
                raise ValueError("distortion holds non-finite values")
            self.distortion = dist
        devices = {t.device for t in (self.intrinsics, self.lidar_to_camera, self.distortion) if t is not None}
        if len(devices) > 1:
            raise ValueError(f"intrinsics, lidar_to_camera and distortion must share one device, got {devices}")
        self.max_radius = distortion_max_radius(
            None if self.distortion is None else self.distortion.detach().cpu().double().numpy()
        )

    def __repr__(self) -> str:
        dist = None if self.distortion is None else [round(float(v), 6) for v in self.distortion]
        return (
            f"Camera(image_size={self.image_size}, fx={float(self.intrinsics[0, 0]):.2f}, "
            f"fy={float(self.intrinsics[1, 1]):.2f}, cx={float(self.intrinsics[0, 2]):.2f}, "
            f"cy={float(self.intrinsics[1, 2]):.2f}, distortion={dist})"
        )

    @property
    def device(self) -> torch.device:
        return self.lidar_to_camera.device

    @property
    def dtype(self) -> torch.dtype:
        return self.lidar_to_camera.dtype

    @property
    def focal_length(self) -> float:
        """Horizontal focal length ``fx`` in pixels."""
        return float(self.intrinsics[0, 0])

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> Camera:
        """The same camera with its tensors on ``device`` / in ``dtype``.

        Raises:
            ValueError: ``dtype`` is float16 or bfloat16: rounded to half precision, the rotation is off
                orthonormal by more than the rigidity tolerance (1e-4). Keep the camera in float32 and project
                half-precision points instead (:meth:`project` computes in the points' dtype).
        """
        move = lambda t: None if t is None else t.to(device=device, dtype=dtype)  # noqa: E731
        return Camera(move(self.intrinsics), move(self.lidar_to_camera), self.image_size, move(self.distortion))

    # ------------------------------------------------------------------------------------------ geometry
    def project(self, xyz: Tensor | np.ndarray) -> tuple[Tensor, Tensor]:
        """Project LiDAR points to pixels.

        Args:
            xyz: ``(..., N, 3)`` points in the LiDAR frame (tensor or array).

        Returns:
            ``uv`` ``(..., N, 2)`` OpenCV pixel coordinates and ``depth`` ``(..., N)``, in ``xyz``'s dtype (float64
            for integer input). Points at depth 0, and points beyond :attr:`max_radius` of a distorted camera,
            get non-finite ``uv``; points behind the camera get the pixel of their mirror image (check ``depth``).
        """
        points = lidar_points(xyz, self.device, "camera")
        camera_xyz = transform_points(self.lidar_to_camera.to(points.dtype), points)
        depth = camera_xyz[..., 2]
        normalised = camera_xyz[..., :2] / depth[..., None]
        return self._to_pixels(normalised), depth

    def _to_pixels(self, normalised: Tensor) -> Tensor:
        return normalised_to_pixels(normalised, self.intrinsics, self.distortion, self.max_radius)

    def visible(self, uv: Tensor, depth: Tensor) -> Tensor:
        """``(..., N)`` bool: in front of the camera and inside the image (``0 <= uv + 0.5 < (W, H)``)."""
        height, width = self.image_size
        x, y = uv[..., 0] + 0.5, uv[..., 1] + 0.5
        return (depth > 0) & (x >= 0) & (x < width) & (y >= 0) & (y < height)

    def undistort_points(self, uv: Tensor) -> Tensor:
        """Pixels ``(..., N, 2)`` of the distorted image -> pixels of the ideal pinhole image (same intrinsics).

        Uses :func:`kornia.geometry.calibration.undistort_points` (fixed-point iterations, as OpenCV); the identity
        for a camera without distortion.
        """
        if self.distortion is None:
            return uv
        k = self.intrinsics.to(uv.dtype)
        return undistort_points(uv, k, self.distortion.to(uv.dtype), num_iters=20)

    def pinhole(self) -> Camera:
        """The same camera without its distortion (the model that ignores the lens)."""
        return Camera(self.intrinsics, self.lidar_to_camera, self.image_size)

    def correspondences(self, range_image: RangeImage, image_size: tuple[int, int] | None = None) -> Correspondences:
        """Correspondences between the valid pixels of ``range_image`` and this camera's image.

        Args:
            range_image: a :class:`~fuseseg_geo.RangeImage` (``(5, H, W)`` data).
            image_size: must equal :attr:`image_size` when given (kept for the calibration-style call).

        Returns:
            :class:`Correspondences` with one entry per valid range pixel (row-major order).
        """
        if image_size is not None and check_size(image_size, "image_size") != self.image_size:
            raise ValueError(f"image_size {tuple(image_size)} differs from the camera's {self.image_size}")
        return range_image_correspondences(range_image.to(self.device), self.project, self.image_size)

    def check_image(self, image: Tensor | np.ndarray, name: str = "image", channels_last: bool = False) -> None:
        """Raise unless ``image`` has this camera's size.

        Args:
            image: ``(..., H, W)`` tensor / array, or ``(H, W, C)`` with ``channels_last`` (as ``cv2.imread``).
            name: the name used in the message (e.g. the file name).
            channels_last: the last axis holds the channels.
        """
        shape = tuple(image.shape)
        if len(shape) < 2 or (channels_last and len(shape) < 3):
            raise ValueError(f"Invalid shape for {name}, expected (..., H, W) or (H, W, C). Got {shape}")
        size = shape[-3:-1] if channels_last else shape[-2:]
        if tuple(size) != self.image_size:
            raise ValueError(
                f"{name} is {size[1]} x {size[0]} (W x H) but its camera expects {self.image_size[1]} x "
                f"{self.image_size[0]}; resize the image or use Camera.resized"
            )

    def resized(self, image_size: tuple[int, int]) -> Camera:
        """The camera of the same lens on an image resized to ``image_size`` ``(H, W)`` (corner convention scale)."""
        height, width = check_size(image_size, "image_size")
        sx, sy = width / self.image_size[1], height / self.image_size[0]
        # Corner coordinates scale: u' + 0.5 = s (u + 0.5).
        scale = torch.tensor(
            [[sx, 0.0, 0.5 * (sx - 1)], [0.0, sy, 0.5 * (sy - 1)], [0.0, 0.0, 1.0]],
            dtype=self.intrinsics.dtype,
            device=self.device,
        )
        return Camera(scale @ self.intrinsics, self.lidar_to_camera, (height, width), self.distortion)

    def hflip(self) -> Camera:
        """Camera of the horizontally mirrored pair: LiDAR ``y -> -y`` and image ``u -> W - 1 - u``.

        Projecting a mirrored point with the returned camera gives the mirrored pixel. The camera frame is mirrored
        too (``x -> -x``), which keeps the extrinsic rigid; OpenCV's model is mirror-symmetric once ``p2`` (the
        tangential term along x) changes sign.
        """
        mirror_camera = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0], dtype=self.dtype, device=self.device))
        mirror_lidar = torch.diag(torch.tensor([1.0, -1.0, 1.0, 1.0], dtype=self.dtype, device=self.device))
        extrinsic = mirror_camera @ self.lidar_to_camera @ mirror_lidar
        k = self.intrinsics.clone()
        k[0, 1] = -k[0, 1]
        k[0, 2] = self.image_size[1] - 1 - k[0, 2]
        dist = None
        if self.distortion is not None:
            dist = self.distortion.clone()
            dist[3] = -dist[3]
        return Camera(k, extrinsic, self.image_size, dist)

    # ------------------------------------------------------------------------------------- constructors
    @classmethod
    def from_kitti_object(cls, path: str | Path, image_size: tuple[int, int], camera: int = 2) -> Camera:
        """Camera ``camera`` of a KITTI object-benchmark ``calib/*.txt`` (see :class:`LidarCameraCalibration`).

        ``image_size`` is required: KITTI's files state none, and the object benchmark's images differ in size
        (1242 x 375, 1241 x 376, 1224 x 370, ...), so a default would be silently wrong for some frames.
        """
        from fuseseg_geo.calibration import LidarCameraCalibration

        return LidarCameraCalibration.from_kitti_object(path, camera=camera).camera(image_size)

    @classmethod
    def from_calibration(cls, calibration: LidarCameraCalibration, image_size: tuple[int, int]) -> Camera:
        """The camera of a KITTI-style ``P_rect @ R_rect @ Tr`` calibration.

        ``P_rect = K [I | t]`` (K upper triangular, ``t`` the stereo baseline), so ``intrinsics = K`` and
        ``lidar_to_camera = [I | t] @ R_rect @ Tr``; the projection equals the calibration's to float rounding.
        """
        p = calibration.p_rect
        k = p[:, :3]
        baseline = torch.linalg.solve(k, p[:, 3])
        shift = torch.eye(4, dtype=p.dtype, device=p.device)
        shift[:3, 3] = baseline
        return cls(k.clone(), shift @ calibration.lidar_to_rect, image_size)

    @classmethod
    def from_opencalib(
        cls,
        path: str | Path,
        extrinsic_json: str | Path | None = None,
        image_size: tuple[int, int] | None = None,
    ) -> Camera:
        """Read an OpenCalib (SensorsCalibration) calibration: ``calib.txt`` or an intrinsic / extrinsic JSON pair.

        Args:
            path: ``calib.txt`` (lines ``K:`` 9 numbers row-major, ``D:`` 4 or 5 (or 8) distortion coefficients,
                ``T:`` 12 numbers, the 3 x 4 LiDAR-to-camera transform row-major), or, with ``extrinsic_json``,
                the ``*-intrinsic.json`` (``param.cam_K.data`` 3 x 3, ``param.cam_dist.data``,
                ``param.img_dist_w`` / ``img_dist_h``).
            extrinsic_json: the ``*-extrinsic.json`` (``param.sensor_calib.data`` 4 x 4 LiDAR-to-camera).
            image_size: ``(H, W)``. The JSON pair states it; for ``calib.txt`` it defaults to the size of the image
                with the same stem beside it (``calib.jpg`` / ``.png``).

        Raises:
            FileNotFoundError: a file is missing (or, for ``calib.txt`` without ``image_size``, its image).
            ValueError: a missing or malformed entry, naming the file.
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"calibration file not found: {path}")
        if extrinsic_json is None:
            return cls._from_opencalib_txt(path, image_size)
        return cls._from_opencalib_json(path, Path(extrinsic_json), image_size)

    @classmethod
    def _from_opencalib_txt(cls, path: Path, image_size: tuple[int, int] | None) -> Camera:
        from fuseseg_geo.calibration import read_calibration_file

        entries = read_calibration_file(path)
        for key, sizes in (("K", (9,)), ("D", DISTORTION_COUNTS), ("T", (12,))):
            if key not in entries:
                raise ValueError(f"{path}: missing entry {key!r} (found {sorted(entries)})")
            if entries[key].size not in sizes:
                raise ValueError(f"{path}: entry {key!r} must hold {' or '.join(map(str, sizes))} numbers, got "
                                 f"{entries[key].size}")  # fmt: skip
        if image_size is None:
            image_size = _image_size_beside(path)
        extrinsic = np.eye(4)
        extrinsic[:3] = entries["T"].reshape(3, 4)
        try:
            return cls(entries["K"].reshape(3, 3), extrinsic, image_size, entries["D"])
        except ValueError as error:
            raise ValueError(f"{path}: {error}") from None

    @classmethod
    def _from_opencalib_json(cls, intrinsic: Path, extrinsic: Path, image_size: tuple[int, int] | None) -> Camera:
        if not extrinsic.is_file():
            raise FileNotFoundError(f"calibration file not found: {extrinsic}")
        intrinsic_param = _opencalib_param(intrinsic)
        extrinsic_param = _opencalib_param(extrinsic)
        k = _opencalib_matrix(intrinsic_param, "cam_K", intrinsic, (3, 3))
        dist = _opencalib_matrix(intrinsic_param, "cam_dist", intrinsic, None).reshape(-1)
        transform = _opencalib_matrix(extrinsic_param, "sensor_calib", extrinsic, (4, 4))
        if image_size is None:
            try:
                image_size = (int(intrinsic_param["img_dist_h"]), int(intrinsic_param["img_dist_w"]))
            except (KeyError, TypeError, ValueError):
                raise ValueError(f"{intrinsic}: missing or malformed param.img_dist_w / img_dist_h") from None
        try:
            return cls(k, transform, image_size, dist if dist.size else None)
        except ValueError as error:
            raise ValueError(f"{intrinsic} / {extrinsic}: {error}") from None

    # ---------------------------------------------------------------------------------------- kornia
    def to_kornia(self) -> PinholeCamera:
        """This camera as a :class:`kornia.geometry.camera.PinholeCamera` (batch 1; the distortion is dropped:
        kornia's pinhole has none)."""
        k = torch.eye(4, dtype=self.dtype, device=self.device)
        k[:3, :3] = self.intrinsics.to(self.dtype)
        height, width = self.image_size
        return PinholeCamera(
            k[None],
            self.lidar_to_camera[None],
            torch.tensor([float(height)], dtype=self.dtype, device=self.device),
            torch.tensor([float(width)], dtype=self.dtype, device=self.device),
        )

    @classmethod
    def from_kornia(cls, pinhole: PinholeCamera, distortion: Tensor | np.ndarray | None = None) -> Camera:
        """The camera of a batch-1 :class:`kornia.geometry.camera.PinholeCamera` (extrinsics = LiDAR-to-camera)."""
        if pinhole.batch_size != 1:
            raise ValueError(f"pinhole must hold one camera, got batch size {pinhole.batch_size}")
        height, width = float(pinhole.height[0]), float(pinhole.width[0])
        if height != int(height) or width != int(width):
            raise ValueError(f"pinhole height / width must be whole pixels, got {height} x {width}")
        return cls(pinhole.intrinsics[0, :3, :3], pinhole.extrinsics[0], (int(height), int(width)), distortion)


def _floating(value: Tensor | np.ndarray, name: str) -> Tensor:
    tensor = as_tensor(value, name)
    if tensor.dtype in (torch.float16, torch.bfloat16):
        # Refused rather than silently promoted: a camera's dtype is the one it was asked for.
        raise ValueError(
            f"{name} is {tensor.dtype}: half-precision cameras are not supported, since rounding to it (eps "
            f"{torch.finfo(tensor.dtype).eps:.1e}) puts a rotation off orthonormal by more than the rigidity "
            f"tolerance {RIGID_TOLERANCE}; keep the camera in float32 or float64 (project computes in the points' "
            "dtype, so half-precision points still project in half precision)"
        )
    return tensor if tensor.is_floating_point() else tensor.to(torch.float64)


def _image_size_beside(path: Path) -> tuple[int, int]:
    for suffix in (".jpg", ".jpeg", ".png"):
        image_path = path.with_suffix(suffix)
        if image_path.is_file():
            import cv2

            image = cv2.imread(str(image_path), cv2.IMREAD_UNCHANGED)
            if image is None:
                raise ValueError(f"{image_path}: not a readable image (needed for the size of {path.name})")
            return int(image.shape[0]), int(image.shape[1])
    raise FileNotFoundError(f"{path}: states no image size and no image with its stem lies beside it; pass image_size")


def _opencalib_param(path: Path) -> dict:
    try:
        document = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"{path}: not a JSON calibration file ({error})") from None
    if isinstance(document, dict) and "param" in document:
        return document["param"]
    if isinstance(document, dict):
        entries = [v for v in document.values() if isinstance(v, dict) and "param" in v]
        if len(entries) == 1 and isinstance(entries[0]["param"], dict):
            return entries[0]["param"]
    raise ValueError(f"{path}: expected one calibration entry with a 'param' object (OpenCalib JSON)")


def _opencalib_matrix(param: dict, key: str, path: Path, shape: tuple[int, int] | None) -> np.ndarray:
    try:
        entry = param[key]
        data = np.asarray(entry["data"] if isinstance(entry, dict) else entry, dtype=np.float64)
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"{path}: missing or malformed param.{key}.data") from None
    if shape is not None:
        if data.size != shape[0] * shape[1]:
            raise ValueError(f"{path}: param.{key}.data must hold {shape[0]} x {shape[1]} numbers, got {data.size}")
        data = data.reshape(shape)
    return data
