"""nuScenes through mmdetection3d's info files: the LIDAR_TOP sweep, the six cameras, labels from the 3D boxes.

An info file (``*.pkl``, mmdetection3d's format, version 1.1) holds ``metainfo`` (``categories``: name -> id) and
``data_list``, one entry per key frame: ``lidar_points.lidar_path`` (a ``.pcd.bin`` of float32 x, y, z,
intensity, ring), ``images[<camera>]`` (``img_path``, ``cam2img`` 3 x 3, ``lidar2cam`` 4 x 4), ``instances`` (the
3D boxes) and ``cam_instances[<camera>]`` (the same boxes as seen by each camera, with nuScenes' attribute).
Files are looked up in ``data_root`` by their file name (mmdetection3d's demo layout keeps them side by side); an
absolute or root-relative path in the info is tried first.

Boxes (checked against the annotation's own ``num_lidar_pts`` on the bundled frame, see the tests):
    ``bbox_3d = (x, y, z, dx, dy, dz, yaw)`` in the LiDAR frame, ``(x, y, z)`` the box's *gravity centre*
    (mmdetection3d reads these boxes with ``origin=(0.5, 0.5, 0.5)``), ``(dx, dy, dz)`` length, width, height,
    ``yaw`` about z from the x axis. Taking z as the bottom instead finds 484 of the 1009 annotated points of the
    bundled frame; the centre finds 994, and 61 of its 69 boxes hold exactly their annotated count.

Class mapping (:data:`NUSCENES_CLASS_MAP`, configurable with ``class_map=``), chosen so that a label means what
it means on KITTI (:data:`fuseseg.data.boxes.KITTI_CLASS_MAP`, SqueezeSeg's classes):

- ``car`` -> car (1). nuScenes' ``car`` holds sedans, vans, SUVs and jeeps, KITTI's Car and Van.
- ``truck``, ``bus``, ``trailer``, ``construction_vehicle`` -> background (0), as KITTI's Truck and Tram.
  nuScenes files pick-ups under ``truck``: those become background, where KITTI would mostly say Car.
- ``pedestrian`` -> pedestrian (2).
- ``bicycle``, ``motorcycle`` with a rider -> cyclist (3); without a rider (attribute ``cycle.without_rider``,
  type ``bicycle.without_rider`` / ``motorcycle.without_rider``) -> background, as KITTI labels only ridden
  bicycles. nuScenes annotates the rider inside the cycle's box (no separate pedestrian). The attribute is not in
  ``instances``; it comes from ``cam_instances`` (``attr_label`` 0 with a rider, 1 without, mmdetection3d's
  ``nus_attributes``), matched to the LiDAR box by class and centre. A cycle that no camera sees has no attribute
  and is taken to carry a rider (cyclist): on a sweep's rear half, parked bicycles may be labelled cyclist.
- ``traffic_cone``, ``barrier`` and boxes of a class outside ``metainfo`` (``bbox_label_3d = -1``, type
  ``other``) -> background.

As on KITTI, a point inside several boxes takes the class of the smallest; every other point is background.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch.utils.data import Dataset

from fuseseg.data.boxes import Boxes3D, label_points
from fuseseg.data.kitti_io import read_image
from fuseseg.data.opencalib import read_ring_sweep
from fuseseg.data.rig_sample import build_rig_sample, range_projector, resize_image, scaled_size, sensor_from_config
from fuseseg.data.sample import Transform
from fuseseg_geo import Camera, CameraRig, SensorSpec, read_mmdet3d_info

if TYPE_CHECKING:
    from fuseseg.config import DataConfig

__all__ = [
    "NUSCENES_AZIMUTH_ORIGIN_DEG",
    "NUSCENES_CLASS_MAP",
    "NuScenesFrame",
    "NuScenesInfo",
    "NuScenesInfoDataset",
    "find_file",
    "info_file",
    "nuscenes_boxes",
    "nuscenes_frames",
    "read_nuscenes_info",
]

NUSCENES_CLASS_MAP: Mapping[str, int] = {
    "car": 1,
    "truck": 0,
    "trailer": 0,
    "bus": 0,
    "construction_vehicle": 0,
    "bicycle": 3,
    "motorcycle": 3,
    "bicycle.without_rider": 0,
    "motorcycle.without_rider": 0,
    "pedestrian": 2,
    "traffic_cone": 0,
    "barrier": 0,
    "other": 0,
}
"""nuScenes box types -> class ids of :data:`fuseseg.data.CLASS_NAMES` (see the module docstring)."""

#: nuScenes' LiDAR frame is x right, y forward, z up: its forward direction lies at azimuth 90 deg.
NUSCENES_AZIMUTH_ORIGIN_DEG = 90.0
#: ``attr_label`` of mmdetection3d's nuScenes infos (its ``nus_attributes`` order) for the two cycle attributes.
_WITH_RIDER, _WITHOUT_RIDER = 0, 1
_CYCLES = ("bicycle", "motorcycle")
#: Largest distance (metres) between a camera record's box centre and its LiDAR box: both are the same
#: annotation moved by a rigid transform, so they agree to float32 rounding.
_MATCH_TOLERANCE_M = 0.01


@dataclass(frozen=True)
class NuScenesInfo:
    """An mmdetection3d info file: its class names and its frames.

    Attributes:
        path: the ``.pkl`` file.
        categories: class name -> ``bbox_label_3d`` id (``metainfo['categories']``).
        frames: the ``data_list`` entries (plain dicts, as mmdetection3d writes them).
    """

    path: Path
    categories: Mapping[str, int]
    frames: Sequence[Mapping[str, Any]]

    def __len__(self) -> int:
        return len(self.frames)

    def frame(self, index: int) -> Mapping[str, Any]:
        """The ``data_list`` entry ``index`` (IndexError naming the file otherwise)."""
        if not -len(self) <= index < len(self):
            raise IndexError(f"frame index {index} out of range for the {len(self)} frames of {self.path}")
        return self.frames[index]

    def camera_names(self, index: int = 0) -> list[str]:
        """The cameras of frame ``index`` in the info's order."""
        return list(self.frame(index)["images"])


def read_nuscenes_info(path: str | Path) -> NuScenesInfo:
    """Read an mmdetection3d nuScenes info file (:func:`fuseseg_geo.read_mmdet3d_info`: numpy data only, no code).

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: it is not an mmdetection3d info (not a data-only pickle, no ``metainfo.categories`` or
            ``data_list``, or a frame lacks ``lidar_points`` / ``images`` / ``instances``).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"nuScenes info file not found: {path} (expected mmdetection3d's .pkl)")
    content = read_mmdet3d_info(path)
    if not isinstance(content, Mapping) or "data_list" not in content or "metainfo" not in content:
        keys = sorted(content) if isinstance(content, Mapping) else type(content).__name__
        raise ValueError(f"{path}: expected an mmdetection3d info (metainfo, data_list), got {keys}")
    categories = content["metainfo"].get("categories")
    if not isinstance(categories, Mapping):
        raise ValueError(f"{path}: metainfo has no 'categories' mapping (class name -> id)")
    frames = list(content["data_list"])
    for number, frame in enumerate(frames):
        missing = [k for k in ("lidar_points", "images", "instances") if k not in frame]
        if missing:
            raise ValueError(f"{path}: data_list[{number}] lacks {missing}")
    return NuScenesInfo(path, {str(k): int(v) for k, v in categories.items()}, frames)


def _rider_flags(frame: Mapping[str, Any], centres: np.ndarray, labels: np.ndarray) -> list[bool | None]:
    """Per LiDAR box: True / False when a camera record says with / without rider, None without a record."""
    flags: list[bool | None] = [None] * len(labels)
    for camera, records in frame.get("cam_instances", {}).items():
        lidar2cam = np.asarray(frame["images"][camera]["lidar2cam"], dtype=np.float64)
        cam2lidar = np.linalg.inv(lidar2cam)
        for record in records:
            attr = int(record.get("attr_label", -1))
            if attr not in (_WITH_RIDER, _WITHOUT_RIDER):
                continue
            centre = cam2lidar[:3, :3] @ np.asarray(record["bbox_3d"][:3], dtype=np.float64) + cam2lidar[:3, 3]
            same = np.nonzero(labels == int(record["bbox_label_3d"]))[0]
            if same.size == 0:
                continue
            distance = np.linalg.norm(centres[same] - centre, axis=1)
            if distance.min() <= _MATCH_TOLERANCE_M:
                flags[int(same[distance.argmin()])] = attr == _WITH_RIDER
    return flags


def nuscenes_boxes(frame: Mapping[str, Any], categories: Mapping[str, int]) -> Boxes3D:
    """The 3D boxes of an info frame in the LiDAR frame, typed for :data:`NUSCENES_CLASS_MAP`.

    Args:
        frame: a ``data_list`` entry.
        categories: ``metainfo['categories']`` (name -> ``bbox_label_3d``).

    Returns:
        K boxes; types are the category names, ``"<cycle>.without_rider"`` for a bicycle or motorcycle whose
        camera record says it has no rider, and ``"other"`` for ``bbox_label_3d = -1``.

    Raises:
        ValueError: a box of another size than 7 values, or a label id that ``categories`` does not name.

    Example:
        >>> from fuseseg_geo import samples
        >>> info = read_nuscenes_info(samples.nuscenes_info_path())
        >>> boxes = nuscenes_boxes(info.frame(0), info.categories)
        >>> len(boxes), boxes.types[:3]
        (69, ('pedestrian', 'pedestrian', 'car'))
    """
    instances = frame["instances"]
    if not instances:
        return Boxes3D.empty()
    names = {int(v): k for k, v in categories.items()}
    boxes = np.asarray([inst["bbox_3d"] for inst in instances], dtype=np.float64)
    if boxes.ndim != 2 or boxes.shape[1] < 7:
        raise ValueError(f"Invalid shape for instances' bbox_3d, expected (K, 7). Got {boxes.shape}")
    labels = np.asarray([int(inst["bbox_label_3d"]) for inst in instances])
    unknown = sorted({int(v) for v in labels if v != -1 and int(v) not in names})
    if unknown:
        raise ValueError(f"bbox_label_3d {unknown} are not in metainfo['categories'] ({dict(categories)})")
    riders = _rider_flags(frame, boxes[:, :3], labels)
    types = []
    for label, rider in zip(labels.tolist(), riders):
        name = "other" if label == -1 else names[label]
        types.append(f"{name}.without_rider" if name in _CYCLES and rider is False else name)
    size = torch.from_numpy(boxes[:, 3:6].copy())
    bottom = torch.from_numpy(boxes[:, :3].copy())
    bottom[:, 2] -= size[:, 2] / 2  # gravity centre -> bottom centre (Boxes3D's convention)
    return Boxes3D.from_yaw(bottom, size, torch.from_numpy(boxes[:, 6].copy()), types)


class NuScenesInfoDataset(Dataset[dict[str, Any]]):
    """Frames of an mmdetection3d nuScenes info file as rig samples (:mod:`fuseseg.data.rig_sample`).

    Each sample holds the LIDAR_TOP sweep (x, y, z, intensity; labels from the boxes), its range image with one
    row per beam (rows from the sweep's ring column through ``sensor``'s table, row 0 the top beam) and every
    camera of the frame (``cameras`` picks and orders them by name), with the correspondences of each.

    Args:
        info_path: the info ``.pkl``.
        data_root: where its files are found (see the module docstring); the info file's folder when None.
        frames: indices into ``data_list`` to load, in this order; every frame when None.
        sensor: the LiDAR's beam table; nuScenes' 32-beam LIDAR_TOP (:meth:`fuseseg_geo.SensorSpec.nuscenes`) when
            None.
        range_width: range-image columns over ``fov_deg``.
        fov_deg: azimuth field of view ``(min, max)`` in degrees around the sensor's forward axis; a full turn by
            default (six cameras look all around).
        cameras: camera names to use, in this order; every camera of the frame, in the info's order, when None.
        image_scale: resize every camera image by this factor (the cameras follow, :meth:`Camera.resized`).
        azimuth_origin_deg: the forward direction's azimuth in the LiDAR frame: 90, nuScenes' y axis, puts the
            front camera in the middle of a symmetric field of view.
        class_map: box type -> class id (:data:`NUSCENES_CLASS_MAP` by default).
        transform: applied to every sample.

    Raises:
        FileNotFoundError: the info file or a file of a requested frame is missing (checked up front).
        ValueError: an unknown camera name, a frame index out of range.
    """

    def __init__(
        self,
        info_path: str | Path | NuScenesInfo,
        data_root: str | Path | None = None,
        *,
        frames: Sequence[int] | None = None,
        sensor: SensorSpec | None = None,
        range_width: int = 1024,
        fov_deg: tuple[float, float] = (-180.0, 180.0),
        cameras: Sequence[str] | None = None,
        image_scale: float = 1.0,
        azimuth_origin_deg: float = NUSCENES_AZIMUTH_ORIGIN_DEG,
        class_map: Mapping[str, int] | None = None,
        transform: Transform | None = None,
    ) -> None:
        self.info = info_path if isinstance(info_path, NuScenesInfo) else read_nuscenes_info(info_path)
        self.root = Path(data_root) if data_root is not None else self.info.path.parent
        if not self.root.is_dir():
            raise FileNotFoundError(f"nuScenes data root not found: {self.root}")
        self.indices = list(range(len(self.info))) if frames is None else [int(i) for i in frames]
        for i in self.indices:
            self.info.frame(i)  # IndexError naming the file for a frame out of range
        if not self.indices:
            raise ValueError(f"no frames to load from {self.info.path}")
        self.sensor = sensor or SensorSpec.nuscenes()
        self.projector = range_projector(self.sensor, range_width, fov_deg, azimuth_origin_deg)
        self.cameras = None if cameras is None else list(cameras)
        if image_scale <= 0:
            raise ValueError(f"image_scale must be > 0, got {image_scale}")
        self.image_scale = float(image_scale)
        self.class_map = dict(NUSCENES_CLASS_MAP if class_map is None else class_map)
        self.transform = transform
        missing = [str(p) for i in self.indices for p in self._paths(i).values() if not p.is_file()]
        if missing:
            shown = ", ".join(missing[:4]) + (f" and {len(missing) - 4} more" if len(missing) > 4 else "")
            raise FileNotFoundError(f"{len(missing)} nuScenes file(s) of {self.info.path} missing: {shown}")

    def __len__(self) -> int:
        return len(self.indices)

    def camera_names(self, index: int = 0) -> list[str]:
        """The cameras of sample ``index`` in the order of the sample's camera axis."""
        available = self.info.camera_names(self.indices[index])
        if self.cameras is None:
            return available
        unknown = [c for c in self.cameras if c not in available]
        if unknown:
            raise ValueError(f"cameras {unknown} are not in frame {self.indices[index]} of {self.info.path} "
                             f"(it has {available})")  # fmt: skip
        return self.cameras

    def _paths(self, index: int) -> dict[str, Path]:
        frame = self.info.frame(self.indices[index])
        paths = {"lidar": find_file(self.root, frame["lidar_points"]["lidar_path"], "LIDAR_TOP")}
        for camera in self.camera_names(index):
            paths[camera] = find_file(self.root, frame["images"][camera]["img_path"], camera)
        return paths

    def frame_files(self, index: int) -> list[Path]:
        """The files sample ``index`` is made of (the info file, the sweep, the images), for caches."""
        return [self.info.path, *self._paths(index).values()]

    def rig(self, index: int, image_sizes: Sequence[tuple[int, int]] | None = None) -> CameraRig:
        """The cameras of sample ``index`` at the dataset's image scale.

        Args:
            index: the sample.
            image_sizes: ``(H, W)`` of each camera's full-size image; read from the image files when None (the
                info does not state them).
        """
        frame = self.info.frame(self.indices[index])
        names = self.camera_names(index)
        if image_sizes is None:
            paths = self._paths(index)
            image_sizes = [tuple(read_image(paths[name]).shape[1:]) for name in names]  # type: ignore[misc]
        cameras = []
        for name, size in zip(names, image_sizes):
            entry = frame["images"][name]
            camera = Camera(
                np.asarray(entry["cam2img"], dtype=np.float64)[:3, :3],
                np.asarray(entry["lidar2cam"], dtype=np.float64),
                (int(size[0]), int(size[1])),
            )
            cameras.append(
                camera if self.image_scale == 1.0 else camera.resized(scaled_size(camera.image_size, self.image_scale))
            )
        return CameraRig(cameras, names=names)

    def boxes(self, index: int) -> Boxes3D:
        """The 3D boxes of sample ``index`` in the LiDAR frame."""
        return nuscenes_boxes(self.info.frame(self.indices[index]), self.info.categories)

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not -len(self) <= index < len(self):
            raise IndexError(f"sample index {index} out of range for {len(self)} frames")
        return self._sample(index % len(self))

    def _sample(self, index: int, sweep: tuple[torch.Tensor, torch.Tensor] | None = None) -> dict[str, Any]:
        """Sample ``index``; ``sweep`` is its ``(points, ring)`` when the caller has read it already."""
        paths = self._paths(index)
        points, ring = read_ring_sweep(paths["lidar"]) if sweep is None else sweep
        point_labels = label_points(points, self.boxes(index), self.class_map, source=str(self.info.path))
        full = [read_image(paths[name]) for name in self.camera_names(index)]
        rig = self.rig(index, [tuple(image.shape[1:]) for image in full])  # type: ignore[misc]
        images = [resize_image(image, camera.image_size) for image, camera in zip(full, rig)]
        name = paths["lidar"].name.removesuffix(".pcd.bin")
        try:
            sample = build_rig_sample(points, point_labels, images, rig, projector=self.projector, name=name,
                                      beam_ids=ring)  # fmt: skip
        except ValueError as error:  # e.g. ring numbers outside the sensor's beams: say which file
            raise ValueError(f"{paths['lidar']}: {error}") from error
        return self.transform(sample) if self.transform is not None else sample


def find_file(root: Path, name: str, folder: str) -> Path:
    """A file an info names: as given, under ``root``, under nuScenes' ``samples/<folder>/``, or by its name in
    ``root`` (the path returned when none exists, for the error message)."""
    given = Path(name)
    for candidate in (given, root / given, root / "samples" / folder / given.name, root / given.name):
        if candidate.is_file():
            return candidate
    return root / given.name


def info_file(root: str | Path | None, split: str) -> Path:
    """The info file of ``data.train_split`` / ``val_split``: ``root/nuscenes_infos_<split>.pkl`` for ``"train"`` /
    ``"val"`` (mmdetection3d's names), else the path given (a relative one under ``root`` when it is set).

    Raises:
        FileNotFoundError: ``"train"`` / ``"val"`` without a root.
    """
    if split in ("train", "val"):
        if root is None:
            raise FileNotFoundError(
                f"data.root is not set: nuscenes_info looks for nuscenes_infos_{split}.pkl there (or set "
                f"data.{split}_split to an info .pkl)"
            )
        return Path(root).expanduser() / f"nuscenes_infos_{split}.pkl"
    path = Path(split).expanduser()
    return path if path.is_absolute() or root is None else Path(root).expanduser() / path


@dataclass(frozen=True)
class NuScenesFrame:
    """One frame of an info file, as ``fuseseg infer`` reads it (every camera, labels per point from the boxes).

    Attributes:
        info: the info ``.pkl``.
        index: the frame in its ``data_list``.
        velodyne: the frame's sweep (``.pcd.bin``).
        data_root: where the info's files are (None: the info file's folder).
        parsed: the info file as read already (:func:`nuscenes_frames` shares one among its frames); read on
            demand when None.
    """

    info: Path
    index: int
    velodyne: Path
    data_root: Path | None = None
    parsed: NuScenesInfo | None = field(default=None, compare=False, repr=False)

    @property
    def stem(self) -> str:
        return self.velodyne.name.removesuffix(".pcd.bin")

    def read_sample(self, data: DataConfig) -> dict[str, Any]:
        """The frame's rig sample with the data settings of a configuration (``data.sensor``, ``range_width``,
        ``fov_deg``, ``image_scale``, ``cameras``, ``azimuth_origin_deg``)."""
        sweep = None
        if data.sensor == "fit":  # the sweep read for the fit is the one projected
            sweep = read_ring_sweep(self.velodyne)
            sensor = SensorSpec.fit(*sweep, name="fitted to the sweep")
        else:
            sensor = sensor_from_config(data.sensor)
        dataset = NuScenesInfoDataset(
            self.info if self.parsed is None else self.parsed,
            self.data_root,
            frames=[self.index],
            sensor=sensor,
            range_width=data.range_width,
            fov_deg=(data.fov_deg[0], data.fov_deg[1]),
            cameras=data.cameras or None,
            image_scale=data.image_scale,
            azimuth_origin_deg=(
                NUSCENES_AZIMUTH_ORIGIN_DEG if data.azimuth_origin_deg is None else data.azimuth_origin_deg
            ),
        )
        return dataset._sample(0, sweep)


def nuscenes_frames(
    info: str | Path, data_root: str | Path | None = None, index: int | None = None
) -> list[NuScenesFrame]:
    """The frames of an info file (only frame ``index`` when given), for ``fuseseg infer``.

    Raises:
        FileNotFoundError: the info file is missing. IndexError: ``index`` is out of range.
    """
    parsed = read_nuscenes_info(info)
    root = Path(data_root) if data_root is not None else parsed.path.parent
    indices = range(len(parsed)) if index is None else [index]
    frames = []
    for i in indices:
        path = find_file(root, parsed.frame(i)["lidar_points"]["lidar_path"], "LIDAR_TOP")
        frames.append(NuScenesFrame(parsed.path, i % len(parsed), path, None if data_root is None else root, parsed))
    return frames
