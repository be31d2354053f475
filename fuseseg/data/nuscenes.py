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

import pickle
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fuseseg.data.boxes import Boxes3D

__all__ = [
    "NUSCENES_CLASS_MAP",
    "NuScenesInfo",
    "nuscenes_boxes",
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
    """Read an mmdetection3d nuScenes info file.

    The file is a pickle: only open info files you trust (unpickling runs code the file names).

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: it is not an mmdetection3d info (no ``metainfo.categories`` or ``data_list``, or a frame
            lacks ``lidar_points`` / ``images`` / ``instances``).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"nuScenes info file not found: {path} (expected mmdetection3d's .pkl)")
    with path.open("rb") as handle:
        try:
            content = pickle.load(handle)
        except Exception as error:  # pickle raises many types; all mean "not an info file"
            raise ValueError(f"{path}: cannot unpickle it as an mmdetection3d info file ({error})") from error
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
