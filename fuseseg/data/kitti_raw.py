"""KITTI raw drives addressed by SqueezeSeg's frame names, with point labels from the drives' tracklets.

This is the data FuseSeg trains on (SqueezeSeg's split, :mod:`fuseseg.data.splits`). Layout (``root`` is the
folder that holds the date folders)::

    root/2011_09_26/calib_cam_to_cam.txt                         P_rect_02, R_rect_00, S_rect_02, ...
    root/2011_09_26/calib_velo_to_cam.txt                        R, T
    root/2011_09_26/2011_09_26_drive_0001_sync/
        velodyne_points/data/0000000010.bin                      float32 x, y, z, reflectance rows
        image_02/data/0000000010.png                             left colour camera, rectified
        tracklet_labels.xml                                      object tracks in the Velodyne frame

The frame ``2011_09_26_0001_0000000010`` is drive 0001 of 2011-09-26, file ``0000000010``; its labels are the
boxes of every tracklet that covers frame 10 (:func:`fuseseg.data.tracklets.boxes_at_frame`), with the class
mapping of :mod:`fuseseg.data.boxes`. The image must have the calibration's ``S_rect_02`` size when the file
states one (see the image size rule in :mod:`fuseseg.data.kitti_io`).

Missing frames: every file of every requested frame is checked when the data set is built. By default a
missing file raises ``FileNotFoundError`` listing what is missing; ``skip_missing=True`` drops those frames
with a warning instead (for a partial download), and raises only when nothing is left.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path

from torch.utils.data import Dataset

from fuseseg.data.boxes import KITTI_CLASS_MAP, Boxes3D, label_points
from fuseseg.data.kitti_io import read_image, read_velodyne
from fuseseg.data.sample import Sample, Transform, build_sample
from fuseseg.data.splits import RawFrameId, parse_frame_name, read_split_file, split_names
from fuseseg.data.tracklets import Tracklet, boxes_at_frame, read_tracklets
from fuseseg.data.validation import check_frame
from fuseseg_geo import LidarCameraCalibration, RangeProjector, read_calibration_file

__all__ = ["KittiRawDataset", "raw_frame_paths"]


def raw_frame_paths(root: str | Path, frame: RawFrameId, camera: int = 2) -> dict[str, Path]:
    """The files of one raw frame: ``velodyne``, ``image``, ``tracklets``, ``cam_to_cam``, ``velo_to_cam``."""
    date_dir = Path(root) / frame.date
    drive_dir = date_dir / frame.drive_folder
    return {
        "velodyne": drive_dir / "velodyne_points" / "data" / f"{frame.frame}.bin",
        "image": drive_dir / f"image_{camera:02d}" / "data" / f"{frame.frame}.png",
        "tracklets": drive_dir / "tracklet_labels.xml",
        "cam_to_cam": date_dir / "calib_cam_to_cam.txt",
        "velo_to_cam": date_dir / "calib_velo_to_cam.txt",
    }


class KittiRawDataset(Dataset[Sample]):
    """Frames of KITTI raw drives as :class:`~fuseseg.data.sample.Sample` dicts.

    Args:
        root: folder holding the date folders (``2011_09_26/...``).
        names: frame names such as ``2011_09_26_0001_0000000010``; give either ``names`` or ``split``.
        split: ``"train"``, ``"val"`` or ``"all"`` (SqueezeSeg's split, bundled) or the path of a split file.
        camera: the colour camera, 2 (left, as FuseSeg) or 3.
        class_map: KITTI type -> class id (:data:`~fuseseg.data.boxes.KITTI_CLASS_MAP` by default).
        projector: range projector; FuseSeg's 64 x 512 beam image over azimuth -45..45 deg by default.
        transform: applied to every sample.
        skip_missing: drop frames with missing files (with a warning) instead of raising.

    Raises:
        ValueError: neither or both of ``names`` and ``split``, or a malformed name.
        FileNotFoundError: files of requested frames are missing (unless ``skip_missing``).
    """

    def __init__(
        self,
        root: str | Path,
        names: Sequence[str] | None = None,
        *,
        split: str | Path | None = None,
        camera: int = 2,
        class_map: Mapping[str, int] | None = None,
        projector: RangeProjector | None = None,
        transform: Transform | None = None,
        skip_missing: bool = False,
    ) -> None:
        if (names is None) == (split is None):
            raise ValueError("give exactly one of names (frame names) or split ('train', 'val', 'all' or a file)")
        if camera not in (2, 3):
            raise ValueError(f"camera must be 2 or 3 (the colour cameras), got {camera!r}")
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"KITTI raw root not found: {self.root} (expected <date>/<date>_drive_*_sync)")
        if names is None:
            assert split is not None
            names = split_names(split) if str(split) in ("train", "val", "all") else read_split_file(split)
        frames = [parse_frame_name(n) for n in names]
        if not frames:
            raise ValueError("no frame names given")
        self.camera = camera
        self.class_map = dict(KITTI_CLASS_MAP if class_map is None else class_map)
        self.projector = projector or RangeProjector(64, 512, (-45.0, 45.0), mode="beam")
        self.transform = transform
        self.frames = self._existing(frames, skip_missing)
        self._tracklets: dict[Path, list[Tracklet]] = {}
        self._calibrations: dict[Path, tuple[LidarCameraCalibration, tuple[int, int] | None]] = {}

    @property
    def names(self) -> list[str]:
        """The frame names, in data-set order."""
        return [f.name for f in self.frames]

    def _existing(self, frames: list[RawFrameId], skip_missing: bool) -> list[RawFrameId]:
        kept, missing = [], []
        for frame in frames:
            absent = [p for p in raw_frame_paths(self.root, frame, self.camera).values() if not p.is_file()]
            if absent:
                missing.append((frame.name, absent))
            else:
                kept.append(frame)
        if not missing:
            return kept
        shown = "; ".join(f"{name}: {', '.join(map(str, paths))}" for name, paths in missing[:3])
        more = f" (and {len(missing) - 3} more frames)" if len(missing) > 3 else ""
        message = f"{len(missing)} of {len(frames)} KITTI raw frames lack files: {shown}{more}"
        if not skip_missing:
            raise FileNotFoundError(message + ". Pass skip_missing=True to drop them.")
        if not kept:
            raise FileNotFoundError(message + ". No frame is left.")
        warnings.warn(message + ". These frames are skipped.", stacklevel=3)
        return kept

    def __len__(self) -> int:
        return len(self.frames)

    def calibration(self, index: int) -> LidarCameraCalibration:
        """The calibration of frame ``index`` (cached per date)."""
        return self._calibration(raw_frame_paths(self.root, self.frames[index], self.camera))[0]

    def _calibration(self, paths: dict[str, Path]) -> tuple[LidarCameraCalibration, tuple[int, int] | None]:
        key = paths["cam_to_cam"]
        if key not in self._calibrations:
            calib = LidarCameraCalibration.from_kitti_raw(paths["cam_to_cam"], paths["velo_to_cam"], self.camera)
            # S_rect_0c is the rectified image size (W, H); old calibration files may lack it.
            stated = read_calibration_file(paths["cam_to_cam"]).get(f"S_rect_{self.camera:02d}")
            size = (int(stated[1]), int(stated[0])) if stated is not None and stated.size == 2 else None
            self._calibrations[key] = (calib, size)
        return self._calibrations[key]

    def boxes(self, index: int) -> Boxes3D:
        """The tracklet boxes of frame ``index`` in the Velodyne frame."""
        frame = self.frames[index]
        path = raw_frame_paths(self.root, frame, self.camera)["tracklets"]
        if path not in self._tracklets:
            self._tracklets[path] = read_tracklets(path)
        return boxes_at_frame(self._tracklets[path], int(frame.frame))

    def __getitem__(self, index: int) -> Sample:
        if not -len(self) <= index < len(self):
            raise IndexError(f"frame index {index} out of range for {len(self)} frames")
        frame = self.frames[index]
        paths = raw_frame_paths(self.root, frame, self.camera)
        calibration, stated_size = self._calibration(paths)
        points = read_velodyne(paths["velodyne"])
        image = read_image(paths["image"])
        check_frame(image, calibration, paths["image"], paths["cam_to_cam"], expected_size=stated_size)
        point_labels = label_points(points, self.boxes(index), self.class_map, source=str(paths["tracklets"]))
        try:
            sample = build_sample(points, point_labels, image, calibration, projector=self.projector, name=frame.name)
        except ValueError as error:  # e.g. a sweep not in scan order: say which file
            raise ValueError(f"{paths['velodyne']}: {error}") from error
        return self.transform(sample) if self.transform is not None else sample
