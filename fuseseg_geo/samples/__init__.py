"""Real sample data shipped with the package (see ``README.md`` in this folder for attribution and licences).

- two KITTI object frames (``kitti_object/training/{velodyne,image_2,calib,label_2}/00000{0,1}.*``),
- two SqueezeSeg preprocessed frames (``squeezeseg_npy/*.npy``, 64 x 512 x 6),
- one nuScenes frame (``nuscenes_demo/``: the LIDAR_TOP sweep, six camera images, an mmdetection3d info ``.pkl``),
- two OpenCalib frames of a 64-ring LiDAR and one distorted camera (``opencalib_rig/{1,2}/calib.{pcd,jpg,txt}``).
"""

from __future__ import annotations

from pathlib import Path

__all__ = [
    "KITTI_OBJECT_FRAMES",
    "NUSCENES_CAMERAS",
    "OPENCALIB_FRAMES",
    "kitti_object_root",
    "nuscenes_demo_dir",
    "nuscenes_image_path",
    "nuscenes_info_path",
    "nuscenes_lidar_path",
    "opencalib_frame_dir",
    "squeezeseg_npy_dir",
    "squeezeseg_npy_files",
]

_HERE = Path(__file__).resolve().parent

KITTI_OBJECT_FRAMES = ("000000", "000001")
OPENCALIB_FRAMES = ("1", "2")
# The order of the cameras in the bundled nuScenes info (mmdetection3d writes them in this order).
NUSCENES_CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")


def kitti_object_root() -> Path:
    """Folder that holds ``training/`` of the two bundled KITTI object frames."""
    return _HERE / "kitti_object"


def squeezeseg_npy_dir() -> Path:
    """Folder of the two bundled SqueezeSeg ``.npy`` frames."""
    return _HERE / "squeezeseg_npy"


def squeezeseg_npy_files() -> list[Path]:
    return sorted(squeezeseg_npy_dir().glob("*.npy"))


def nuscenes_demo_dir() -> Path:
    """Folder of the bundled nuScenes frame (info ``.pkl``, ``LIDAR_TOP`` ``.pcd.bin``, six ``CAM_*`` ``.jpg``)."""
    return _HERE / "nuscenes_demo"


def nuscenes_info_path() -> Path:
    """The mmdetection3d-format info ``.pkl`` of the bundled nuScenes frame."""
    return nuscenes_demo_dir() / "n015-2018-07-24-11-22-45+0800.pkl"


def nuscenes_lidar_path() -> Path:
    """The bundled ``LIDAR_TOP`` sweep: float32 rows (x, y, z, intensity, ring), x right, y forward, z up."""
    (path,) = nuscenes_demo_dir().glob("*__LIDAR_TOP__*.pcd.bin")
    return path


def nuscenes_image_path(camera: str) -> Path:
    """The bundled image of ``camera`` (one of :data:`NUSCENES_CAMERAS`), 1600 x 900 JPEG."""
    if camera not in NUSCENES_CAMERAS:
        raise ValueError(f"camera must be one of {NUSCENES_CAMERAS}, got {camera!r}")
    (path,) = nuscenes_demo_dir().glob(f"*__{camera}__*.jpg")
    return path


def opencalib_frame_dir(frame: str = "1") -> Path:
    """Folder of one bundled OpenCalib frame (``calib.pcd``, ``calib.jpg``, ``calib.txt``); ``frame`` "1" or "2"."""
    if frame not in OPENCALIB_FRAMES:
        raise ValueError(f"frame must be one of {OPENCALIB_FRAMES}, got {frame!r}")
    return _HERE / "opencalib_rig" / frame
