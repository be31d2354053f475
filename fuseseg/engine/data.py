"""Data sets from a :class:`~fuseseg.config.DataConfig`: source, split, image scaling, caching, augmentation.

The pipeline of one sample is ``source -> prepare (image scaling, point lists dropped) -> [cache] -> augment``.
Everything before the augmentation is deterministic, so it may be cached in memory or on disk; the augmentation
(:class:`fuseseg.data.PairedAugmentation`, seeded by seed, epoch and frame name) runs afresh every epoch.

The disk cache is keyed on everything a prepared sample depends on: its file name holds a hash of the data
settings that shape a sample and of the code that makes samples (an updated loader or generator never serves
stale frames), and the file records, per frame, each input file's path, size, modification time and sha256.
On load every input file is checked: one whose size or modification time changed is hashed again, and a frame
whose files' content changed (or that gained or lost a file) is prepared afresh from its files, which then also
meet the loader's checks (a now-corrupt ``.bin`` is an error naming it, never a stale sample). A file edited
without changing its size and modification time is the one change the cache cannot see. The cache is a
:mod:`fuseseg.engine.tensorfile` (safe to load, checksummed); a damaged one is rebuilt, and a cache that cannot
be written (full disk) is skipped with a note.

Training and evaluation count range-image pixels (SqueezeSeg's definition), so the per-point lists (``points``,
``point_labels``, ``point_pixel``: the whole 360-degree sweep, up to 130k points) are replaced by empty ones after
projection: collating them would cost more than the network on a small range image. ``fuseseg infer`` works on
the full sweep through its own path.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import Dataset

from fuseseg.config import DataConfig
from fuseseg.data import Sample
from fuseseg_geo import LidarCameraCalibration

__all__ = [
    "Augmented",
    "PreparedDataset",
    "build_dataset",
    "frame_files",
    "scale_calibration",
    "scale_sample_image",
]

KITTI_IMAGE_SIZE = (375, 1242)
_POINT_KEYS = ("points", "point_labels", "point_pixel")
_EXTRA_KEYS = ("point_camera_visible",)


def scale_matrix(scale: float) -> torch.Tensor:
    """``(3, 3)`` pixel transform of an image resized by ``scale`` (KITTI/OpenCV pixel centres at integers).

    A corner-convention position ``x`` becomes ``scale * x``; the raw pixel coordinate ``u = x - 0.5`` therefore
    maps to ``scale * u + 0.5 * scale - 0.5`` (OpenCV's resize convention).
    """
    off = 0.5 * scale - 0.5
    return torch.tensor([[scale, 0.0, off], [0.0, scale, off], [0.0, 0.0, 1.0]], dtype=torch.float64)


def scale_calibration(calib: LidarCameraCalibration, scale: float) -> LidarCameraCalibration:
    """The calibration of the image resized by ``scale``."""
    return LidarCameraCalibration(scale_matrix(scale) @ calib.p_rect, calib.r_rect, calib.velo_to_cam)


def scale_sample_image(sample: Sample, scale: float) -> Sample:
    """Resize a sample's image by ``scale``; the correspondences and the projection follow exactly.

    The image is resized with area averaging when shrinking (no aliasing of thin structures) and bilinearly when
    growing; ``corr_image_xy`` (corner convention) is multiplied by the exact size ratio per axis, so every
    correspondence stays inside the image, and ``calibration`` is premultiplied by the matching pixel transform.
    """
    if scale == 1.0:
        return sample
    from fuseseg.data.rig_sample import resize_image, scaled_size  # OpenCV's resize; keeps the import light

    image = sample["image"]
    h, w = int(image.shape[-2]), int(image.shape[-1])
    nh, nw = scaled_size((h, w), scale)
    out = dict(sample)
    out["image"] = resize_image(image, (nh, nw))
    ratio = torch.tensor([nw / w, nh / h], dtype=sample["corr_image_xy"].dtype)
    out["corr_image_xy"] = sample["corr_image_xy"] * ratio
    sx, sy = nw / w, nh / h
    pixel = torch.tensor(
        [[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]], dtype=sample["calibration"].dtype
    )
    if bool(sample["calibration"].abs().sum() > 0):  # an all-zero calibration (no camera) stays zero
        out["calibration"] = pixel @ sample["calibration"]
    out["focal_px"] = sample["focal_px"] * sx
    return out  # type: ignore[return-value]


def drop_points(sample: Sample) -> Sample:
    """Replace the per-point lists by empty ones (see the module docstring) and drop source-specific extras."""
    out = {k: v for k, v in sample.items() if k not in _EXTRA_KEYS}
    out["points"] = sample["points"].new_zeros((0, 4))
    out["point_labels"] = sample["point_labels"].new_zeros((0,))
    out["point_pixel"] = sample["point_pixel"].new_zeros((0, 2))
    return out  # type: ignore[return-value]


class PreparedDataset(Dataset):
    """A source data set with the deterministic preparation applied, optionally cached in memory or on disk.

    Args:
        base: the source data set.
        prepare: deterministic per-sample function (image scaling, point dropping).
        memory_cache: keep prepared samples after their first load.
        cache_file: load every prepared sample from this file if it exists, else prepare them all once and
            write it (atomically); implies an in-memory copy.
        describe: a name for progress messages.
    """

    def __init__(
        self,
        base: Dataset,
        prepare: Callable[[Sample], Sample],
        *,
        memory_cache: bool = False,
        cache_file: Path | None = None,
        describe: str = "data",
    ) -> None:
        self.base = base
        self.prepare = prepare
        self.memory_cache = memory_cache or cache_file is not None
        self._cache: dict[int, Sample] = {}
        self.describe = describe
        if cache_file is not None:
            self._load_or_build(cache_file)

    def __len__(self) -> int:
        return len(self.base)  # type: ignore[arg-type]

    def __getitem__(self, index: int) -> Sample:
        if index in self._cache:
            return self._cache[index]
        sample = self.prepare(self.base[index])
        if self.memory_cache:
            self._cache[index] = sample
        return sample

    def _load_or_build(self, path: Path) -> None:
        from fuseseg.engine.atomic import OutputError, clean_stale_temporaries
        from fuseseg.engine.tensorfile import TensorFileError, load_tensor_file, save_tensor_file

        frames: list[dict[str, Any]] | None = None
        if path.is_file():
            try:
                stored = load_tensor_file(path, CACHE_KIND)
                if len(stored["frames"]) == len(self):
                    frames = stored["frames"]
                else:
                    _note(f"cache {path} holds {len(stored['frames'])} frames, the data set {len(self)}: rebuilt")
            except (TensorFileError, KeyError, TypeError) as error:  # a damaged or old cache is rebuilt, never trusted
                _note(f"cache {path} is not usable ({error}); rebuilt")
        from tqdm import tqdm

        changed, touched = [], False
        manifests: dict[int, list[list[Any]]] = {}  # of the changed frames: each file is hashed once
        if frames is None:
            frames = [{} for _ in range(len(self))]
            changed = list(range(len(self)))
        else:
            for i, frame in enumerate(frames):
                manifest, fresh = _manifest(frame_files(self.base, i), frame.get("files", []))
                if fresh:
                    touched |= manifest != frame.get("files")
                    frame["files"] = manifest  # same content (perhaps a new modification time): keep the sample
                else:
                    changed.append(i)
                    manifests[i] = manifest
            if changed:
                first = _first_difference(manifests[changed[0]], frames[changed[0]].get("files", []))
                _note(f"cache {path}: {len(changed)} of {len(self)} frames changed on disk ({first}); prepared afresh")
        for i in tqdm(changed, desc=f"preparing {self.describe}", leave=False, disable=not changed):
            manifest = manifests[i] if i in manifests else _manifest(frame_files(self.base, i), [])[0]
            frames[i] = {"files": manifest, "sample": self.prepare(self.base[i])}
        self._cache = {i: frame["sample"] for i, frame in enumerate(frames)}
        if not changed and not touched and path.is_file():
            return
        clean_stale_temporaries(path.parent)
        try:
            save_tensor_file(path, {"frames": frames}, CACHE_KIND)
        except OutputError as error:  # the cache only saves time: train on without it
            _note(f"{error}; continuing without the disk cache")


#: Kind tag of the disk cache's tensor files.
CACHE_KIND = "fuseseg-sample-cache-v2"


def _note(message: str) -> None:
    print(f"fuseseg: {message}", file=sys.stderr)


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _manifest(files: list[Path], stored: list[list[Any]]) -> tuple[list[list[Any]], bool]:
    """``[[path, size, mtime_ns, sha256], ...]`` of ``files`` and whether their content equals ``stored``'s.

    A file whose size and modification time equal the stored ones keeps its stored hash (not read again).
    """
    known = {entry[0]: entry for entry in stored}
    manifest, same = [], len(stored) == len(files)
    for file in files:
        try:
            st = os.stat(file)
        except OSError:
            manifest.append([str(file), -1, -1, ""])
            same = False
            continue
        entry = known.get(str(file))
        if entry is not None and entry[1] == st.st_size and entry[2] == st.st_mtime_ns:
            manifest.append(entry)
            continue
        digest = _sha256(file)
        manifest.append([str(file), st.st_size, st.st_mtime_ns, digest])
        same = same and entry is not None and entry[3] == digest
    return manifest, same


def _first_difference(manifest: list[list[Any]], stored: list[list[Any]]) -> str:
    """What differs first between a frame's current ``manifest`` (of :func:`_manifest`) and the ``stored`` one."""
    known = {entry[0]: entry for entry in stored}
    for name, size, _, digest in manifest:
        if name not in known:
            return f"new file {name}"
        if size < 0:
            return f"{name} is gone"
        if digest != known[name][3]:
            return f"{name} changed"
    gone = set(known) - {entry[0] for entry in manifest}
    return f"{sorted(gone)[0]} is no longer read" if gone else "files changed"


def frame_files(dataset: Dataset, index: int) -> list[Path]:
    """The files a source data set reads for frame ``index`` (empty for generated data).

    A data set may say so itself (a ``frame_files(index)`` method); the bundled file sources are known here.
    """
    if hasattr(dataset, "frame_files"):
        return [Path(p) for p in dataset.frame_files(index)]
    from fuseseg.data import KittiObjectDataset, KittiRawDataset, SqueezeSegNpyDataset

    if isinstance(dataset, KittiObjectDataset):
        return list(dataset._paths(dataset.frames[index]).values())
    if isinstance(dataset, KittiRawDataset):
        from fuseseg.data.kitti_raw import raw_frame_paths

        return list(raw_frame_paths(dataset.root, dataset.frames[index], dataset.camera).values())
    if isinstance(dataset, SqueezeSegNpyDataset):
        return [Path(dataset.files[index])]
    return []


class Augmented(Dataset):
    """Applies a (seeded) augmentation on top of a data set; :meth:`set_epoch` forwards to the augmentation."""

    def __init__(self, base: Dataset, augment: Callable[[Sample], Sample] | None) -> None:
        self.base = base
        self.augment = augment

    def __len__(self) -> int:
        return len(self.base)  # type: ignore[arg-type]

    def set_epoch(self, epoch: int) -> None:
        if self.augment is not None and hasattr(self.augment, "set_epoch"):
            self.augment.set_epoch(epoch)

    def __getitem__(self, index: int) -> Sample:
        sample = self.base[index]
        return self.augment(sample) if self.augment is not None else sample


def _split_frames(cfg: DataConfig, split: str) -> list[str] | None:
    """Frame names of a split of a file-based source; None means every frame of the folder."""
    from fuseseg.data import split_names

    if split == "all" and cfg.source in ("kitti-object", "squeezeseg-npy"):
        return None
    if split in ("train", "val", "all"):
        if cfg.source == "kitti-object":
            raise FileNotFoundError(
                f"kitti-object has no built-in {split!r} split: set data.{'train' if split == 'train' else 'val'}"
                "_split to 'all' or to a file with one frame name (000123) per line"
            )
        return split_names(split)
    path = Path(split)
    if not path.is_file():
        raise FileNotFoundError(f"split file not found: {path} (expected one frame name per line)")
    names = [line.strip() for line in path.read_text().splitlines() if line.strip() and not line.startswith("#")]
    if not names:
        raise ValueError(f"split file {path} lists no frames")
    return names


def _require_root(cfg: DataConfig) -> Path:
    if cfg.root is None:
        raise FileNotFoundError(f"data.root is not set: the {cfg.source} source needs the folder of the data set")
    root = Path(cfg.root).expanduser()
    if not root.exists():
        raise FileNotFoundError(f"data.root not found: {root} (data.source {cfg.source})")
    return root


def source_dataset(cfg: DataConfig, split: str) -> Dataset:
    """The raw data set of ``split`` ("train" or "val": the config's train_split / val_split) before preparation."""
    from fuseseg.data.rig_sample import range_projector, sensor_from_config

    which = cfg.train_split if split == "train" else cfg.val_split
    if cfg.source == "nuscenes_info":
        from fuseseg.data.nuscenes import NuScenesInfoDataset, info_file

        return NuScenesInfoDataset(
            info_file(cfg.root, which),
            cfg.root,
            sensor=None if cfg.sensor == "nuscenes" else sensor_from_config(cfg.sensor),
            range_width=cfg.range_width,
            fov_deg=(cfg.fov_deg[0], cfg.fov_deg[1]),
            cameras=cfg.cameras or None,
            image_scale=cfg.image_scale,
            **({} if cfg.azimuth_origin_deg is None else {"azimuth_origin_deg": cfg.azimuth_origin_deg}),
        )
    if cfg.source in ("synthetic", "squeezeseg-npy") and cfg.sensor != "hdl64e":
        raise ValueError(f"data.source={cfg.source} holds KITTI's HDL-64E sweeps: data.sensor must be hdl64e")
    if cfg.sensor == "fit":
        raise ValueError(f"data.sensor='fit' needs a ring column, which {cfg.source} sweeps do not have")
    projector = range_projector(sensor_from_config(cfg.sensor), cfg.range_width, cfg.fov_deg,
                                cfg.azimuth_origin_deg or 0.0)  # fmt: skip
    if cfg.source == "synthetic":
        from fuseseg.data import SyntheticScenes
        from fuseseg.data.synthetic import kitti_calibration

        options: dict[str, Any] = dict(cfg.synthetic_options)
        options = {k: tuple(v) if isinstance(v, list) else v for k, v in options.items()}
        if cfg.image_scale != 1.0:
            # Render directly at the scaled size (cheaper than rendering large and resizing); keep the default
            # supersampling of the generator (render at half the full KITTI resolution) where it still applies.
            options.setdefault("render_scale", min(1.0, 0.5 / cfg.image_scale))
            options["calibration"] = scale_calibration(kitti_calibration(), cfg.image_scale)
            from fuseseg.data.rig_sample import scaled_size

            options["image_size"] = scaled_size(KITTI_IMAGE_SIZE, cfg.image_scale)
        count = cfg.synthetic_train_samples if split == "train" else cfg.synthetic_val_samples
        seed = cfg.synthetic_seed + (0 if split == "train" else 1)
        options.setdefault("range_width", cfg.range_width)
        options.setdefault("fov_deg", tuple(cfg.fov_deg))
        return SyntheticScenes(count, seed=seed, **options)
    root = _require_root(cfg)
    frames = _split_frames(cfg, which)
    if cfg.source == "kitti-object":
        from fuseseg.data import KittiObjectDataset

        return KittiObjectDataset(root, frames, projector=projector)
    if cfg.source == "kitti-raw":
        from fuseseg.data import KittiRawDataset

        return KittiRawDataset(root, names=frames if frames is not None else None, projector=projector)
    if cfg.source == "squeezeseg-npy":
        from fuseseg.data import SqueezeSegNpyDataset

        if cfg.range_width != 512 or list(cfg.fov_deg) != [-45.0, 45.0]:
            raise ValueError("squeezeseg-npy frames are 64 x 512 over -45..45 degrees: keep data.range_width=512")
        return SqueezeSegNpyDataset(root, names=frames)
    raise ValueError(f"unknown data source {cfg.source!r}")


def _code_fingerprint() -> str:
    """Hash of the code that makes a sample (loaders, generator, geometry, preparation): new code misses the cache."""
    import fuseseg.data
    import fuseseg_geo

    digest = hashlib.sha1()
    for package in (fuseseg.data, fuseseg_geo):
        root = Path(package.__file__).parent
        for path in sorted(root.rglob("*.py")):
            digest.update(str(path.relative_to(root)).encode())
            digest.update(path.read_bytes())
    digest.update(Path(__file__).read_bytes())  # the preparation (image scaling, point dropping) is defined here
    return digest.hexdigest()


def _cache_key(cfg: DataConfig, split: str) -> str:
    relevant = {
        k: v
        for k, v in vars(cfg).items()
        if k not in ("augment", "flip_p", "color_jitter", "num_workers", "cache", "cache_dir")
    }
    text = json.dumps({"split": split, "cfg": relevant, "code": _code_fingerprint()}, sort_keys=True, default=str)
    return hashlib.sha1(text.encode()).hexdigest()[:12]


def build_dataset(cfg: DataConfig, split: str, *, train: bool, seed: int = 0) -> Dataset:
    """The prepared (and, for training, augmented) data set of ``split``.

    Args:
        cfg: the data configuration.
        split: ``"train"`` or ``"val"``.
        train: apply the training augmentation (when ``cfg.augment``).
        seed: seed of the augmentation draws.

    Raises:
        FileNotFoundError: the data folder, a split file or a frame is missing (named in the message).
    """
    base = source_dataset(cfg, split)
    # synthetic renders at the scaled size; nuscenes_info scales each camera's image as it reads it
    scale = cfg.image_scale if cfg.source not in ("synthetic", "nuscenes_info") else 1.0

    def prepare(sample: Sample) -> Sample:
        return drop_points(scale_sample_image(sample, scale))

    cache_file = None
    if cfg.cache_dir is not None:
        cache_file = Path(cfg.cache_dir).expanduser() / f"{cfg.source}-{split}-{_cache_key(cfg, split)}.pt"
    prepared = PreparedDataset(base, prepare, memory_cache=cfg.cache, cache_file=cache_file, describe=split)
    augment = None
    if train and cfg.augment and cfg.source == "nuscenes_info":
        # The paired flip mirrors one front camera about the LiDAR's x-z plane; a surround rig has no such pair.
        raise ValueError("data.augment is not available for nuscenes_info (a rig of cameras): set data.augment=false")
    if train and cfg.augment:
        from fuseseg.data import PairedAugmentation

        j = cfg.color_jitter
        augment = PairedAugmentation(cfg.flip_p, j, j, j, seed=seed)
    return Augmented(prepared, augment)
