"""``fuseseg infer``: per-point labels for KITTI sweeps (+ image + calibration), and pictures of the prediction.

For each frame it writes ``<stem>.label.npy``: ``(N,)`` int64, one class per point of the ``.bin`` file, in the
file's order (0 unknown/background, 1 car, 2 pedestrian, 3 cyclist). A point takes the prediction of the
range-image pixel it falls in (also when another point won that pixel); points outside the range image's field of
view (FuseSeg: the front 90 degrees) and non-finite points get 0. Alongside: ``<stem>.range.png`` (range image,
prediction) and ``<stem>.image.png`` (the predicted classes of the points drawn on the camera image).

Inputs: one frame (``--velodyne``, ``--image``, ``--calib``) or a folder in the KITTI object layout
(``velodyne/``, ``image_2/``, ``calib/``, possibly under ``training/`` or ``testing/``). A KITTI raw calibration is
accepted too: ``--calib .../calib_cam_to_cam.txt`` with ``calib_velo_to_cam.txt`` beside it.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from fuseseg.config import Config, config_from_dict
from fuseseg.engine.checkpoint import load_checkpoint
from fuseseg.engine.data import drop_points, scale_sample_image
from fuseseg.engine.modeling import build_from_config, model_inputs, seed_everything

__all__ = ["Frame", "find_frames", "infer_frame", "load_model", "read_frame"]


@dataclass(frozen=True)
class Frame:
    """The three files of one frame."""

    velodyne: Path
    image: Path
    calib: Path

    @property
    def stem(self) -> str:
        return self.velodyne.stem


def find_frames(folder: Path) -> list[Frame]:
    """Frames of a KITTI-object-style folder (``velodyne/``, ``image_2/``, ``calib/``; or ``training/`` above).

    Raises:
        FileNotFoundError: no ``velodyne/*.bin`` found, or a frame lacks its image or calibration.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"input folder not found: {folder}")
    for base in (folder, folder / "training", folder / "testing"):
        if (base / "velodyne").is_dir():
            break
    else:
        raise FileNotFoundError(f"{folder} holds no velodyne/ folder (expected the KITTI object layout)")
    frames, missing = [], []
    for bin_path in sorted((base / "velodyne").glob("*.bin")):
        image, calib = base / "image_2" / f"{bin_path.stem}.png", base / "calib" / f"{bin_path.stem}.txt"
        absent = [str(p) for p in (image, calib) if not p.is_file()]
        if absent:
            missing.append(f"{bin_path.stem}: {', '.join(absent)}")
        else:
            frames.append(Frame(bin_path, image, calib))
    if missing:
        raise FileNotFoundError(f"{len(missing)} frames lack files: " + "; ".join(missing[:3]))
    if not frames:
        raise FileNotFoundError(f"no .bin sweeps in {base / 'velodyne'}")
    return frames


def read_calibration(path: Path) -> Any:
    """A KITTI object calibration, or a raw one (``calib_cam_to_cam.txt`` + ``calib_velo_to_cam.txt`` beside)."""
    from fuseseg_geo import LidarCameraCalibration

    if not path.is_file():
        raise FileNotFoundError(f"calibration not found: {path}")
    if path.name == "calib_cam_to_cam.txt":
        velo = path.with_name("calib_velo_to_cam.txt")
        if not velo.is_file():
            raise FileNotFoundError(f"{path} is a KITTI raw calibration but {velo} is missing")
        return LidarCameraCalibration.from_kitti_raw(path, velo, camera=2)
    return LidarCameraCalibration.from_kitti_object(path)


def read_frame(frame: Frame, cfg: Config) -> dict[str, Any]:
    """The sample of a frame (unlabelled), projected as the model's configuration says."""
    from fuseseg.data import IGNORE_INDEX, build_sample
    from fuseseg.data.kitti_io import read_image, read_velodyne
    from fuseseg_geo import RangeProjector

    for p in (frame.velodyne, frame.image):
        if not p.is_file():
            raise FileNotFoundError(f"input not found: {p}")
    points = read_velodyne(frame.velodyne)
    image = read_image(frame.image)
    calib = read_calibration(frame.calib)
    projector = RangeProjector(64, cfg.data.range_width, tuple(cfg.data.fov_deg), mode="beam")
    labels = torch.full((points.shape[0],), IGNORE_INDEX, dtype=torch.int64)
    sample = build_sample(points, labels, image, calib, projector=projector, name=frame.stem)
    return scale_sample_image(sample, cfg.data.image_scale)  # type: ignore[arg-type]


def load_model(
    checkpoint: Path | None, variant: str | None, device: torch.device, seed: int = 0
) -> tuple[nn.Module, Config]:
    """A model for inference: trained from ``checkpoint``, or an untrained ``variant`` with the paper's settings.

    Raises:
        CheckpointError: unreadable checkpoint, or ``variant`` given and different from the checkpoint's.
    """
    from fuseseg.engine.checkpoint import CheckpointError

    if checkpoint is not None:
        ckpt = load_checkpoint(checkpoint, map_location="cpu")
        if variant is not None and variant != ckpt["variant"]:
            raise CheckpointError(
                f"--variant {variant} but checkpoint {checkpoint} holds a {ckpt['variant']!r} model; drop --variant"
            )
        cfg = config_from_dict(ckpt["config"], f" (in the configuration stored in {checkpoint})")
        model = build_from_config(cfg.model)
        try:
            model.load_state_dict(ckpt["model"])
        except RuntimeError as e:
            raise CheckpointError(f"checkpoint {checkpoint} does not fit a {cfg.model.variant} model: {e}") from e
    else:
        if variant is None:
            raise ValueError("give --checkpoint PATH or --variant NAME")
        cfg = config_from_dict({"model": {"variant": variant}})
        seed_everything(seed)
        warnings.warn(f"{variant} is untrained (random weights): its labels are meaningless", stacklevel=2)
        model = build_from_config(cfg.model)
    return model.to(device).eval(), cfg


@torch.no_grad()
def predict(model: nn.Module, sample: dict[str, Any], device: torch.device) -> tuple[np.ndarray, np.ndarray]:
    """``(H, W)`` predicted class per range pixel and ``(N,)`` class per point of the sweep."""
    from fuseseg.data import collate

    batch = collate([drop_points(sample)])  # type: ignore[arg-type]
    logits = model(**model_inputs(batch, device, model))
    pixels = logits.argmax(1)[0].cpu()
    pixel = sample["point_pixel"]
    has = pixel[:, 0] >= 0
    per_point = torch.zeros(pixel.shape[0], dtype=torch.int64)
    per_point[has] = pixels[pixel[has, 0], pixel[has, 1]]
    return pixels.numpy(), per_point.numpy()


def infer_frame(
    model: nn.Module, cfg: Config, frame: Frame, out_dir: Path | None, device: torch.device, pictures: bool = True
) -> dict[str, Any]:
    """Predict one frame and write its files (next to the sweep when ``out_dir`` is None).

    Returns:
        The paths written and the class counts.
    """
    from fuseseg.engine import viz

    sample = read_frame(frame, cfg)
    pixels, per_point = predict(model, sample, device)
    out = Path(out_dir) if out_dir is not None else frame.velodyne.parent
    out.mkdir(parents=True, exist_ok=True)
    label_path = out / f"{frame.stem}.label.npy"
    np.save(label_path, per_point.astype(np.int64))
    written = {"labels": label_path}
    if pictures:
        mask = sample["mask"].numpy()
        rng = viz.range_picture(sample["range_image"][3], mask)
        pred = viz.label_picture(pixels, mask)
        written["range_png"] = viz.save_png(
            out / f"{frame.stem}.range.png",
            viz.stack([viz.caption(rng, "range"), viz.caption(pred, f"prediction ({cfg.model.variant})"),
                       viz.legend(rng.shape[1])]),
        )  # fmt: skip
        xy = sample["corr_image_xy"]
        col = sample["corr_range_xy"].floor().long()
        classes = torch.from_numpy(pixels)[col[:, 1], col[:, 0]]
        img = viz.points_on_image(sample["image"], xy, classes)
        written["image_png"] = viz.save_png(out / f"{frame.stem}.image.png", viz.stack([img, viz.legend(img.shape[1])]))
    counts = np.bincount(per_point, minlength=4).tolist()
    return {"frame": frame.stem, "points": int(per_point.shape[0]), "class_counts": counts, **written}
