"""A camera rig: an ordered set of :class:`~fuseseg_geo.Camera` s projected and matched in one batched call.

Convention:
    Camera ``k`` of a rig is the ``k``-th of the list it was made from (the info's order for
    :meth:`CameraRig.from_nuscenes_info`). Batched outputs put the camera dimension ``K`` right after the batch
    dimension: ``(B, K, ...)``. A range pixel may be seen by no camera, one, or several (neighbouring cameras
    overlap); :meth:`CameraRig.correspondences` lists it once for every camera that sees it.
"""

from __future__ import annotations

import pickle
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from kornia.geometry.linalg import transform_points
from torch import Tensor

from fuseseg_geo._checks import check_size
from fuseseg_geo.camera import Camera, check_intrinsics, check_rigid, lidar_points, normalised_to_pixels
from fuseseg_geo.range_image import RangeImage

__all__ = ["CameraRig", "RigCorrespondences", "read_mmdet3d_info"]

NUSCENES_IMAGE_SIZE = (900, 1600)


class RigCorrespondences(NamedTuple):
    """Correspondences of ``B`` range images with the ``K`` cameras of a rig, padded to ``M`` per (sample, camera).

    Attributes:
        target_xy: ``(B, K, M, 2)`` float32 range-pixel centres ``(col + 0.5, row + 0.5)`` of the range pixels
            camera ``k`` sees, in row-major order; zero in the padding.
        source_xy: ``(B, K, M, 2)`` float32 their positions in camera ``k``'s image (corner convention); zero in
            the padding.
        mask: ``(B, K, M)`` bool, true for real correspondences, false for padding.
        depth: ``(B, K, M)`` float32 camera depth (positive); zero in the padding.
        counts: ``(B, K)`` int64 correspondences per (sample, camera) (``mask.sum(-1)``); ``M = counts.max()``
            (0 when no camera sees any pixel).
        visible: ``(B, K, H, W)`` bool, true where camera ``k`` sees the point of range pixel ``(row, col)``.
    """

    target_xy: Tensor
    source_xy: Tensor
    mask: Tensor
    depth: Tensor
    counts: Tensor
    visible: Tensor


class CameraRig:
    """An ordered set of cameras sharing one LiDAR.

    Args:
        cameras: the cameras, at least one; all on one device and in one dtype.
        names: one name per camera (default ``"cam0"``, ``"cam1"``, ...); unique.

    Example:
        >>> import torch
        >>> K = torch.tensor([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
        >>> front = torch.tensor([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]])
        >>> back = torch.tensor([[0.0, 1, 0, 0], [0, 0, -1, 0], [-1, 0, 0, 0], [0, 0, 0, 1]])
        >>> rig = CameraRig([Camera(K, front, (480, 640)), Camera(K, back, (480, 640))], names=["front", "back"])
        >>> uv, depth = rig.project(torch.tensor([[10.0, 1.0, 0.0]]))
        >>> len(rig), rig.names, uv.shape, depth.tolist()
        (2, ['front', 'back'], torch.Size([2, 1, 2]), [[10.0], [-10.0]])
    """

    def __init__(self, cameras: Sequence[Camera], names: Sequence[str] | None = None) -> None:
        cameras = list(cameras)
        if not cameras:
            raise ValueError("cameras must hold at least one Camera, got none")
        for i, camera in enumerate(cameras):
            if not isinstance(camera, Camera):
                raise TypeError(f"cameras[{i}] must be a fuseseg_geo.Camera, got {type(camera).__name__}")
        names = [f"cam{i}" for i in range(len(cameras))] if names is None else [str(n) for n in names]
        if len(names) != len(cameras):
            raise ValueError(f"names must have one entry per camera ({len(cameras)}), got {len(names)}")
        if len(set(names)) != len(names):
            raise ValueError(f"names must be unique, got {names}")
        devices = {(n, str(c.device)) for n, c in zip(names, cameras)}
        if len({d for _, d in devices}) > 1:
            raise ValueError(f"the rig's cameras must share one device, got {sorted(devices)}")
        dtypes = {n: c.dtype for n, c in zip(names, cameras)}
        if len(set(dtypes.values())) > 1:
            raise ValueError(f"the rig's cameras must share one dtype (lidar_to_camera), got {dtypes}")
        self._cameras = cameras
        self._names = names
        dtype, device = cameras[0].dtype, cameras[0].device
        self.intrinsics = torch.stack([c.intrinsics.to(dtype) for c in cameras])  # (K, 3, 3)
        self.lidar_to_camera = torch.stack([c.lidar_to_camera for c in cameras])  # (K, 4, 4)
        dist = [
            torch.zeros(8, dtype=dtype, device=device)
            if c.distortion is None
            else torch.nn.functional.pad(c.distortion.to(dtype), (0, 8 - c.distortion.shape[0]))
            for c in cameras
        ]
        # Zero coefficients are the identity in OpenCV's model, exactly: a pinhole camera can share the batch.
        self.distortion = torch.stack(dist)  # (K, 8)
        self.has_distortion = any(c.distortion is not None for c in cameras)
        self.image_sizes = [c.image_size for c in cameras]
        self.max_radius = torch.tensor([c.max_radius for c in cameras], dtype=torch.float64, device=device)  # (K,)

    # ------------------------------------------------------------------------------------ container
    def __len__(self) -> int:
        return len(self._cameras)

    def __iter__(self) -> Iterator[Camera]:
        return iter(self._cameras)

    def __getitem__(self, key: int | str) -> Camera:
        if isinstance(key, str):
            if key not in self._names:
                raise KeyError(f"no camera named {key!r} in the rig (names: {self._names})")
            return self._cameras[self._names.index(key)]
        return self._cameras[key]

    def __repr__(self) -> str:
        return f"CameraRig({len(self)} cameras: {', '.join(self._names)})"

    @property
    def names(self) -> list[str]:
        return list(self._names)

    @property
    def device(self) -> torch.device:
        return self.lidar_to_camera.device

    @property
    def dtype(self) -> torch.dtype:
        return self.lidar_to_camera.dtype

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> CameraRig:
        return CameraRig([c.to(device, dtype) for c in self._cameras], self._names)

    # ------------------------------------------------------------------------------------- geometry
    def project(self, xyz: Tensor | np.ndarray) -> tuple[Tensor, Tensor]:
        """Project LiDAR points into every camera at once.

        Args:
            xyz: ``(..., N, 3)`` points in the LiDAR frame.

        Returns:
            ``uv`` ``(..., K, N, 2)`` OpenCV pixel coordinates and ``depth`` ``(..., K, N)``, in ``xyz``'s dtype
            (float64 for integer input); camera ``k`` gives what ``rig[k].project(xyz)`` gives.
        """
        points = lidar_points(xyz, self.device, "rig")
        lead, num = points.shape[:-2], points.shape[-2]
        cameras = len(self)
        flat = points.reshape(1, -1, 3).expand(cameras, -1, -1)  # (K, P * N, 3)
        camera_xyz = transform_points(self.lidar_to_camera.to(points.dtype), flat)
        depth = camera_xyz[..., 2]
        normalised = camera_xyz[..., :2] / depth[..., None]
        distortion = self.distortion if self.has_distortion else None
        uv = normalised_to_pixels(normalised, self.intrinsics, distortion, self.max_radius[:, None])
        uv = uv.reshape(cameras, *lead, num, 2).movedim(0, -3)
        depth = depth.reshape(cameras, *lead, num).movedim(0, -2)
        return uv, depth

    def visible(self, uv: Tensor, depth: Tensor) -> Tensor:
        """``(..., K, N)`` bool: in front of camera ``k`` and inside its image, for :meth:`project`'s output."""
        size = torch.tensor(self.image_sizes, dtype=uv.dtype, device=uv.device)  # (K, 2) = (H, W)
        x, y = uv[..., 0] + 0.5, uv[..., 1] + 0.5
        width, height = size[:, 1, None], size[:, 0, None]
        return (depth > 0) & (x >= 0) & (x < width) & (y >= 0) & (y < height)

    def correspondences(self, range_images: RangeImage | Sequence[RangeImage]) -> RigCorrespondences:
        """Correspondences of range images with every camera of the rig, in one batched projection.

        Args:
            range_images: one :class:`~fuseseg_geo.RangeImage` (``(5, H, W)`` data, B = 1), a batched one
                (``(B, 5, H, W)`` data, ``(B, H, W)`` mask), or a list of ``B`` range images of one size.

        Returns:
            :class:`RigCorrespondences`; for each (sample, camera) the visible range pixels in row-major order,
            exactly those of ``rig[k].correspondences(range_image)`` with ``valid`` true.
        """
        data, mask = _stack_range_images(range_images)
        data, mask = data.to(self.device), mask.to(self.device)
        batch, _, height, width = data.shape
        cameras = len(self)
        sample, rows, cols = torch.nonzero(mask, as_tuple=True)  # (P,) row-major within each sample
        xyz = data[sample, :3, rows, cols].to(torch.float64)  # (P, 3)
        uv, depth = self.project(xyz)  # (K, P, 2), (K, P)
        seen = self.visible(uv, depth)  # (K, P)
        # Position of each seen pixel among those of its (sample, camera): a running count restarted per sample.
        running = seen.to(torch.int64).cumsum(1)  # (K, P)
        first = torch.searchsorted(sample, torch.arange(batch, device=sample.device))  # first pixel of each sample
        before = torch.cat([torch.zeros(cameras, 1, dtype=torch.int64, device=seen.device), running], 1)
        start = before[:, first]  # (K, B) seen pixels of earlier samples
        position = running - 1 - start[:, sample]
        counts = torch.zeros(batch, cameras, dtype=torch.int64, device=seen.device)
        if sample.numel():
            counts = (before[:, torch.cat([first[1:], first.new_tensor([sample.numel()])])] - start).T
        size = int(counts.max()) if counts.numel() else 0
        camera_id, pixel = torch.nonzero(seen, as_tuple=True)
        b, slot = sample[pixel], position[camera_id, pixel]
        target_xy = torch.zeros(batch, cameras, size, 2, dtype=torch.float32, device=seen.device)
        source_xy = torch.zeros_like(target_xy)
        out_depth = torch.zeros(batch, cameras, size, dtype=torch.float32, device=seen.device)
        out_mask = torch.zeros(batch, cameras, size, dtype=torch.bool, device=seen.device)
        range_xy = torch.stack([cols, rows], 1).to(torch.float32) + 0.5
        target_xy[b, camera_id, slot] = range_xy[pixel]
        source_xy[b, camera_id, slot] = (uv[camera_id, pixel] + 0.5).to(torch.float32)
        out_depth[b, camera_id, slot] = depth[camera_id, pixel].to(torch.float32)
        out_mask[b, camera_id, slot] = True
        visible = torch.zeros(batch, cameras, height, width, dtype=torch.bool, device=seen.device)
        visible[b, camera_id, rows[pixel], cols[pixel]] = True
        return RigCorrespondences(target_xy, source_xy, out_mask, out_depth, counts, visible)

    # ---------------------------------------------------------------------------------- constructors
    @classmethod
    def from_nuscenes_info(
        cls, pkl_path: str | Path, index: int = 0, image_size: tuple[int, int] = NUSCENES_IMAGE_SIZE
    ) -> CameraRig:
        """The cameras of sample ``index`` of an mmdetection3d-format info ``.pkl`` (nuScenes), in the info's order.

        Args:
            pkl_path: the info file (``data_list[index]["images"][name]`` with ``cam2img`` 3 x 3 and ``lidar2cam``
                4 x 4, LiDAR frame to camera frame).
            index: the sample in ``data_list``.
            image_size: ``(H, W)`` of the cameras' images (the info does not state it; nuScenes' are 900 x 1600).

        Raises:
            ValueError: no such sample, a camera without ``cam2img`` / ``lidar2cam``, or a matrix that fails
                :class:`Camera`'s checks; the message names the file and the camera.
        """
        path = Path(pkl_path)
        info = read_mmdet3d_info(path)
        size = check_size(image_size, "image_size")
        samples = info.get("data_list") if isinstance(info, dict) else None
        if not isinstance(samples, list):
            raise ValueError(f"{path}: expected an mmdetection3d info dict with a 'data_list' list")
        if not (-len(samples) <= index < len(samples)):
            raise ValueError(f"{path}: index {index} is out of range for {len(samples)} samples")
        images = samples[index].get("images")
        if not isinstance(images, dict) or not images:
            raise ValueError(f"{path}: sample {index} has no 'images'")
        cameras, names = [], []
        for name, entry in images.items():
            try:
                intrinsics = np.asarray(entry["cam2img"], dtype=np.float64)
                extrinsic = np.asarray(entry["lidar2cam"], dtype=np.float64)
            except (KeyError, TypeError, ValueError):
                raise ValueError(f"{path}: camera {name!r} of sample {index} lacks cam2img / lidar2cam") from None
            if intrinsics.shape == (4, 4):  # some converters pad cam2img to 4 x 4
                intrinsics = intrinsics[:3, :3]
            where = f"{path}: camera {name!r} of sample {index}"
            # Checked here under the info's own keys: Camera's errors name its arguments, which the info lacks.
            for key, matrix, shape in (("cam2img", intrinsics, (3, 3)), ("lidar2cam", extrinsic, (4, 4))):
                if matrix.shape != shape:
                    padded = " (or 4 x 4, padded)" if key == "cam2img" else ""
                    raise ValueError(f"{where}: invalid shape for {key}, expected {shape}{padded}. Got {matrix.shape}")
            try:
                check_intrinsics(torch.from_numpy(intrinsics), "cam2img")
                check_rigid(torch.from_numpy(extrinsic), "lidar2cam")
                cameras.append(Camera(intrinsics, extrinsic, size))
            except ValueError as error:
                raise ValueError(f"{where}: {error}") from None
            names.append(str(name))
        return cls(cameras, names)


_NUMPY_GLOBALS = {
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"),
    ("numpy._core.numeric", "_frombuffer"),
    ("_codecs", "encode"),  # protocol-2 pickles store array bytes as latin-1 text
}


class _InfoUnpickler(pickle.Unpickler):
    # An info file is data: numpy arrays and scalars in dicts and lists. Refusing every other global keeps a
    # malicious pickle from running code on load.
    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _NUMPY_GLOBALS or (module == "builtins" and name in ("set", "frozenset", "slice")):
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refusing to load {module}.{name}: an info file holds only numpy data")


def read_mmdet3d_info(path: str | Path) -> Any:
    """Load an mmdetection3d info ``.pkl`` with pickle and numpy only, refusing any other class (no code runs).

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: not a pickle, or one that needs classes beyond numpy arrays and scalars (names the file).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"info file not found: {path}")
    with path.open("rb") as handle:
        try:
            return _InfoUnpickler(handle).load()
        except (pickle.UnpicklingError, EOFError, AttributeError, ImportError, IndexError, TypeError) as error:
            raise ValueError(f"{path}: not a readable mmdetection3d info pickle ({error})") from None


def _stack_range_images(range_images: RangeImage | Sequence[RangeImage]) -> tuple[Tensor, Tensor]:
    if isinstance(range_images, RangeImage):
        data, mask = range_images.data, range_images.mask
        if data.ndim == 3:
            return data[None], mask[None]
        if data.ndim == 4 and mask.ndim == 3:
            return data, mask
        raise ValueError(f"Invalid shape for range_images.data, expected 5xHxW or Bx5xHxW. Got {tuple(data.shape)}")
    images = list(range_images)
    if not images:
        raise ValueError("range_images must hold at least one RangeImage, got none")
    for i, image in enumerate(images):
        if not isinstance(image, RangeImage) or image.data.ndim != 3:
            raise ValueError(f"range_images[{i}] must be a single RangeImage with 5xHxW data")
    shapes = {tuple(image.data.shape) for image in images}
    if len(shapes) > 1:
        raise ValueError(f"range_images must share one size, got {sorted(shapes)}")
    return torch.stack([image.data for image in images]), torch.stack([image.mask for image in images])
