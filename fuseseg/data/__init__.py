"""fuseseg data: KITTI object / raw loaders, SqueezeSeg ``.npy`` frames, synthetic scenes, one sample type.

Every dataset returns a :class:`~fuseseg.data.sample.Sample` (a dict of tensors, documented key by key in
:mod:`fuseseg.data.sample`); :func:`collate` batches them for ``torch.utils.data.DataLoader``.
"""

from __future__ import annotations

import importlib
from typing import Any

from fuseseg.data.sample import (
    CLASS_NAMES,
    IGNORE_INDEX,
    MODEL_INPUT_KEYS,
    NUM_CLASSES,
    Batch,
    Sample,
    build_sample,
    collate,
    validate_sample,
)

__all__ = [
    "CLASS_NAMES",
    "IGNORE_INDEX",
    "KITTI_CLASS_MAP",
    "MODEL_INPUT_KEYS",
    "NUM_CLASSES",
    "NUSCENES_CLASS_MAP",
    "Batch",
    "Boxes3D",
    "ColorJitter",
    "KittiObjectDataset",
    "KittiRawDataset",
    "NuScenesInfoDataset",
    "OpenCalibFrame",
    "PairedAugmentation",
    "RandomHorizontalFlip",
    "Sample",
    "SqueezeSegNpyDataset",
    "SyntheticScenes",
    "build_sample",
    "collate",
    "collate_rig",
    "hflip_sample",
    "read_single_camera_sample",
    "split_names",
    "validate_sample",
]

# The datasets import the geometry library and OpenCV; resolving them on first use keeps
# ``import fuseseg.data`` light and lets the synthetic package land independently.
_LAZY = {
    "KITTI_CLASS_MAP": "fuseseg.data.boxes",
    "Boxes3D": "fuseseg.data.boxes",
    "ColorJitter": "fuseseg.data.transforms",
    "PairedAugmentation": "fuseseg.data.transforms",
    "RandomHorizontalFlip": "fuseseg.data.transforms",
    "hflip_sample": "fuseseg.data.transforms",
    "split_names": "fuseseg.data.splits",
    "KittiObjectDataset": "fuseseg.data.kitti_object",
    "KittiRawDataset": "fuseseg.data.kitti_raw",
    "SqueezeSegNpyDataset": "fuseseg.data.squeezeseg_npy",
    "SyntheticScenes": "fuseseg.data.synthetic",
    "NUSCENES_CLASS_MAP": "fuseseg.data.nuscenes",
    "NuScenesInfoDataset": "fuseseg.data.nuscenes",
    "OpenCalibFrame": "fuseseg.data.opencalib",
    "read_single_camera_sample": "fuseseg.data.opencalib",
    "collate_rig": "fuseseg.data.rig_sample",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'fuseseg.data' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
