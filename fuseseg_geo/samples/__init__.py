"""Real sample data shipped with the package (see ``README.md`` in this folder for attribution and licences).

- two KITTI object frames (``kitti_object/training/{velodyne,image_2,calib,label_2}/00000{0,1}.*``),
- two SqueezeSeg preprocessed frames (``squeezeseg_npy/*.npy``, 64 x 512 x 6).
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["KITTI_OBJECT_FRAMES", "kitti_object_root", "squeezeseg_npy_dir", "squeezeseg_npy_files"]

_HERE = Path(__file__).resolve().parent

KITTI_OBJECT_FRAMES = ("000000", "000001")


def kitti_object_root() -> Path:
    """Folder that holds ``training/`` of the two bundled KITTI object frames."""
    return _HERE / "kitti_object"


def squeezeseg_npy_dir() -> Path:
    """Folder of the two bundled SqueezeSeg ``.npy`` frames."""
    return _HERE / "squeezeseg_npy"


def squeezeseg_npy_files() -> list[Path]:
    return sorted(squeezeseg_npy_dir().glob("*.npy"))
