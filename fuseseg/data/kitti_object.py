"""The KITTI 3D object benchmark as a segmentation data set (point labels from the ``label_2`` boxes).

Layout (``root`` is the folder that holds ``training/``)::

    root/training/velodyne/000000.bin   float32 x, y, z, reflectance rows, in scan order
    root/training/image_2/000000.png    left colour camera (about 1242 x 375)
    root/training/calib/000000.txt      P0..P3, R0_rect, Tr_velo_to_cam, Tr_imu_to_velo
    root/training/label_2/000000.txt    one object per line (type, ..., h w l, x y z, rotation_y)

Point labels come from the 3D boxes, moved into the LiDAR frame with the frame's calibration
(:mod:`fuseseg.data.boxes` gives the class mapping and the rules for overlapping boxes). ``testing/`` has no
``label_2``: load it with ``split="testing"``, and every label is ``IGNORE_INDEX``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from torch.utils.data import Dataset

from fuseseg.data.boxes import KITTI_CLASS_MAP, Boxes3D, label_points, read_kitti_labels
from fuseseg.data.kitti_io import read_image, read_velodyne
from fuseseg.data.sample import IGNORE_INDEX, Sample, Transform, build_sample
from fuseseg.data.validation import check_frame
from fuseseg_geo import LidarCameraCalibration, RangeProjector

__all__ = ["KittiObjectDataset"]


class KittiObjectDataset(Dataset[Sample]):
    """Frames of the KITTI object benchmark as :class:`~fuseseg.data.sample.Sample` dicts.

    Args:
        root: folder holding ``training/`` (or ``testing/``).
        frames: frame names (``"000123"``) or numbers to load, in this order; all frames of ``velodyne/`` when
            None.
        split: ``"training"`` (labelled) or ``"testing"`` (no ``label_2``; labels are ``IGNORE_INDEX``).
        class_map: KITTI type -> class id (:data:`~fuseseg.data.boxes.KITTI_CLASS_MAP` by default).
        projector: range projector; FuseSeg's 64 x 512 beam image over azimuth -45..45 deg by default.
        transform: applied to every sample (e.g. :class:`~fuseseg.data.transforms.PairedAugmentation`).
        image_size_tolerance: see the image size rule in :mod:`fuseseg.data.kitti_io`.

    Raises:
        FileNotFoundError: ``root/<split>`` or a file of a requested frame is missing (checked up front, so a
            long training run does not stop at frame 5000).
        ValueError: ``frames`` is empty or holds a malformed name.

    Example:
        >>> from fuseseg_geo import samples
        >>> data = KittiObjectDataset(samples.kitti_object_root())
        >>> data[0]["range_image"].shape
        torch.Size([5, 64, 512])
    """

    def __init__(
        self,
        root: str | Path,
        frames: Sequence[str | int] | None = None,
        *,
        split: str = "training",
        class_map: Mapping[str, int] | None = None,
        projector: RangeProjector | None = None,
        transform: Transform | None = None,
        image_size_tolerance: float = 0.1,
    ) -> None:
        if split not in ("training", "testing"):
            raise ValueError(f"split must be 'training' or 'testing', got {split!r}")
        self.root = Path(root)
        self.base = self.root / split
        if not self.base.is_dir():
            raise FileNotFoundError(
                f"KITTI object folder not found: {self.base} (expected {split}/velodyne, image_2, calib"
                + (", label_2)" if split == "training" else ")")
            )
        self.with_labels = split == "training"
        self._folders = {folder: self.base / folder for folder in ("velodyne", "image_2", "calib", "label_2")}
        self.class_map = dict(KITTI_CLASS_MAP if class_map is None else class_map)
        self.projector = projector or RangeProjector(64, 512, (-45.0, 45.0), mode="beam")
        self.transform = transform
        self.image_size_tolerance = image_size_tolerance
        if frames is None:
            self.frames = sorted(p.stem for p in (self.base / "velodyne").glob("*.bin"))
            if not self.frames:
                raise FileNotFoundError(f"no sweeps found: {self.base / 'velodyne'} holds no *.bin files")
        else:
            self.frames = [_frame_name(f) for f in frames]
            if not self.frames:
                raise ValueError("frames is empty; pass None for every frame of the folder")
        self._check_files()

    def __len__(self) -> int:
        return len(self.frames)

    def _paths(self, frame: str) -> dict[str, Path]:
        # One join per file onto the folders (a sample asks three times; pathlib's joins cost ~10 us each)
        folders = self._folders
        paths = {
            "velodyne": folders["velodyne"] / f"{frame}.bin",
            "image_2": folders["image_2"] / f"{frame}.png",
            "calib": folders["calib"] / f"{frame}.txt",
        }
        if self.with_labels:
            paths["label_2"] = folders["label_2"] / f"{frame}.txt"
        return paths

    def _check_files(self) -> None:
        missing = [str(p) for f in self.frames for p in self._paths(f).values() if not p.is_file()]
        if missing:
            shown = ", ".join(missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
            raise FileNotFoundError(f"{len(missing)} KITTI object file(s) missing: {shown}")

    def calibration(self, index: int) -> LidarCameraCalibration:
        """The calibration of frame ``index``."""
        return LidarCameraCalibration.from_kitti_object(self._paths(self.frames[index])["calib"])

    def boxes(self, index: int, calibration: LidarCameraCalibration | None = None) -> Boxes3D:
        """The 3D boxes of frame ``index`` in the LiDAR frame (DontCare regions dropped)."""
        if not self.with_labels:
            return Boxes3D.empty()
        calibration = calibration or self.calibration(index)
        labels = read_kitti_labels(self._paths(self.frames[index])["label_2"])
        return Boxes3D.from_camera_labels(labels, calibration.lidar_to_rect)

    def __getitem__(self, index: int) -> Sample:
        if not -len(self) <= index < len(self):
            raise IndexError(f"frame index {index} out of range for {len(self)} frames")
        frame = self.frames[index]
        paths = self._paths(frame)
        calibration = self.calibration(index)
        points = read_velodyne(paths["velodyne"])
        image = read_image(paths["image_2"])
        check_frame(image, calibration, paths["image_2"], paths["calib"], tolerance=self.image_size_tolerance)
        if self.with_labels:
            boxes = self.boxes(index, calibration)
            point_labels = label_points(points, boxes, self.class_map, source=str(paths["label_2"]))
        else:
            point_labels = torch.full((points.shape[0],), IGNORE_INDEX, dtype=torch.int64)
        try:
            sample = build_sample(points, point_labels, image, calibration, projector=self.projector, name=frame)
        except ValueError as error:  # e.g. a sweep not in scan order: say which file
            raise ValueError(f"{paths['velodyne']}: {error}") from error
        return self.transform(sample) if self.transform is not None else sample


def _frame_name(frame: str | int) -> str:
    """``7`` or ``"000007"`` -> ``"000007"``."""
    if isinstance(frame, int) and frame >= 0:
        return f"{frame:06d}"
    if isinstance(frame, str) and frame.isdigit():
        return frame.zfill(6)
    raise ValueError(f"KITTI object frame names are non-negative numbers such as '000123', got {frame!r}")
