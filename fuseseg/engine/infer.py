"""``fuseseg infer``: per-point labels for KITTI sweeps (+ image + calibration), and pictures of the prediction.

For each frame it writes ``<stem>.label.npy``: ``(N,)`` int64, one class per point of the ``.bin`` file, in the
file's order (0 unknown/background, 1 car, 2 pedestrian, 3 cyclist). A point takes the prediction of the
range-image pixel it falls in (also when another point won that pixel); points outside the range image's field of
view (FuseSeg: the front 90 degrees) and non-finite points get 0. Alongside: ``<stem>.range.png`` (range image,
prediction) and ``<stem>.image.png`` (the predicted classes of the points drawn on the camera image).

Inputs: one frame (``--velodyne``, ``--image``, ``--calib``) or a folder in the KITTI object layout
(``velodyne/``, ``image_2/``, ``calib/``, possibly under ``training/`` or ``testing/``). A KITTI raw calibration is
accepted too: ``--calib .../calib_cam_to_cam.txt`` with ``calib_velo_to_cam.txt`` beside it.

Every frame passes the data sets' checks (:func:`fuseseg.data.validation.check_frame`: the image fits the
calibration, the calibration can project), and a prediction that is not finite is refused, so a bad frame is an
error naming its file, never labels computed from wrong correspondences. Over a folder, :func:`infer_frames`
predicts every good frame, collects the bad ones (file and reason) and reports them at the end. Outputs are
written atomically (:mod:`fuseseg.engine.atomic`): a killed run leaves each file either as it was or complete.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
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

__all__ = ["FRAME_ERRORS", "Frame", "FrameFailure", "find_frames", "infer_frame", "infer_frames", "load_model",
           "read_frame"]  # fmt: skip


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

    A frame that lacks its image or calibration is listed all the same: predicting it fails with the missing
    file named, and :func:`infer_frames` reports it among the failed frames.

    Raises:
        FileNotFoundError: the folder or its ``velodyne/*.bin`` sweeps are missing.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"input folder not found: {folder}")
    for base in (folder, folder / "training", folder / "testing"):
        if (base / "velodyne").is_dir():
            break
    else:
        raise FileNotFoundError(f"{folder} holds no velodyne/ folder (expected the KITTI object layout)")
    frames = [
        Frame(bin_path, base / "image_2" / f"{bin_path.stem}.png", base / "calib" / f"{bin_path.stem}.txt")
        for bin_path in sorted((base / "velodyne").glob("*.bin"))
    ]
    if not frames:
        raise FileNotFoundError(f"no .bin sweeps in {base / 'velodyne'}")
    return frames


def read_calibration(path: Path) -> Any:
    """A KITTI object calibration, or a raw one (``calib_cam_to_cam.txt`` + ``calib_velo_to_cam.txt`` beside)."""
    from fuseseg_geo import LidarCameraCalibration

    if not path.is_file():
        raise FileNotFoundError(f"calibration not found: {path}")
    try:
        if path.name == "calib_cam_to_cam.txt":
            velo = path.with_name("calib_velo_to_cam.txt")
            if not velo.is_file():
                raise FileNotFoundError(f"{path} is a KITTI raw calibration but {velo} is missing")
            return LidarCameraCalibration.from_kitti_raw(path, velo, camera=2)
        return LidarCameraCalibration.from_kitti_object(path)
    except ValueError as error:  # e.g. a matrix with NaN entries: say which file
        if str(path) in str(error):
            raise
        raise ValueError(f"{path}: {error}") from error


def read_frame(frame: Frame, cfg: Config) -> dict[str, Any]:
    """The sample of a frame (unlabelled), projected as the model's configuration says.

    A frame of another rig (:class:`fuseseg.data.nuscenes.NuScenesFrame`, every camera and labels from the boxes;
    :class:`fuseseg.data.opencalib.OpenCalibFrame`, one distorted camera) reads itself with ``cfg.data``.
    """
    from fuseseg.data import IGNORE_INDEX, build_sample
    from fuseseg.data.kitti_io import read_image, read_velodyne
    from fuseseg.data.rig_sample import range_projector, sensor_from_config
    from fuseseg.data.validation import check_frame

    if hasattr(frame, "read_sample"):
        return frame.read_sample(cfg.data)
    for p in (frame.velodyne, frame.image):
        if not p.is_file():
            raise FileNotFoundError(f"input not found: {p}")
    points = read_velodyne(frame.velodyne)
    image = read_image(frame.image)
    calib = read_calibration(frame.calib)
    check_frame(image, calib, frame.image, frame.calib)
    projector = range_projector(sensor_from_config(cfg.data.sensor), cfg.data.range_width, cfg.data.fov_deg,
                                cfg.data.azimuth_origin_deg or 0.0)  # fmt: skip
    labels = torch.full((points.shape[0],), IGNORE_INDEX, dtype=torch.int64)
    try:
        sample = build_sample(points, labels, image, calib, projector=projector, name=frame.stem)
    except ValueError as error:  # e.g. a sweep not in scan order: say which file, as the data sets do
        raise ValueError(f"{frame.velodyne}: {error}") from error
    return scale_sample_image(sample, cfg.data.image_scale)  # type: ignore[arg-type]


def load_model(
    checkpoint: Path | None, variant: str | None, device: torch.device, seed: int = 0
) -> tuple[nn.Module, Config]:
    """A model for inference: trained from ``checkpoint``, or an untrained ``variant`` with the paper's settings.

    Raises:
        CheckpointError: unreadable checkpoint, or ``variant`` given and different from the checkpoint's.
    """
    from fuseseg.engine.checkpoint import CheckpointError, model_from_checkpoint

    if checkpoint is not None:
        ckpt = load_checkpoint(checkpoint, map_location="cpu")
        if variant is not None and variant != ckpt["variant"]:
            raise CheckpointError(
                f"--variant {variant} but checkpoint {checkpoint} holds a {ckpt['variant']!r} model; drop --variant"
            )
        cfg = config_from_dict(ckpt["config"], f" (in the configuration stored in {checkpoint})")
        model, _ = model_from_checkpoint(ckpt, cfg, checkpoint, device)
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
    if not bool(torch.isfinite(logits).all()):  # argmax of NaN is class 0 everywhere: labels that look valid
        bad = int((~torch.isfinite(logits)).sum())
        raise ValueError(f"the model's output holds {bad} NaN / infinite values for this frame; no labels written")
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
    from fuseseg.engine.atomic import write_with

    sample = read_frame(frame, cfg)
    pixels, per_point = predict(model, sample, device)
    out = Path(out_dir) if out_dir is not None else frame.velodyne.parent
    label_path = out / f"{frame.stem}.label.npy"
    labels = per_point.astype(np.int64)
    write_with(label_path, lambda f: np.save(f, labels))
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
        img = _points_on_images(sample, pixels)
        written["image_png"] = viz.save_png(out / f"{frame.stem}.image.png", viz.stack([img, viz.legend(img.shape[1])]))
    counts = np.bincount(per_point, minlength=4).tolist()
    return {"frame": frame.stem, "points": int(per_point.shape[0]), "class_counts": counts, **written}


def _points_on_images(sample: dict[str, Any], pixels: np.ndarray) -> np.ndarray:
    """The predicted classes of the correspondences drawn on the camera image (every camera of a rig, stacked)."""
    from fuseseg.data.rig_sample import is_rig_sample, single_camera
    from fuseseg.engine import viz

    cameras = [single_camera(sample, k) for k in range(sample["image"].shape[0])] if is_rig_sample(sample) else [sample]
    pictures = []
    for one in cameras:
        col = one["corr_range_xy"].floor().long()
        classes = torch.from_numpy(pixels)[col[:, 1], col[:, 0]]
        pictures.append(viz.points_on_image(one["image"], one["corr_image_xy"], classes))
    return viz.stack(pictures)


#: The errors that make one frame fail (bad or missing input, a refused write) without stopping a folder.
FRAME_ERRORS: tuple[type[BaseException], ...] = (ValueError, OSError)


@dataclass(frozen=True)
class FrameFailure:
    """A frame that could not be predicted, and why."""

    frame: Frame
    reason: str


def infer_frames(
    model: nn.Module,
    cfg: Config,
    frames: list[Frame],
    out_dir: Path | None,
    device: torch.device,
    pictures: bool = True,
    report: Callable[[Frame, dict[str, Any]], None] | None = None,
) -> list[FrameFailure]:
    """Predict every frame; a bad frame is recorded and the next one goes on.

    Args:
        report: called with each predicted frame and what :func:`infer_frame` returned.

    Returns:
        The frames that failed (empty when all succeeded).

    Raises:
        OutputError: an output folder refuses every write (a full disk or read-only folder fails every frame
            alike: it stops at the first one instead of failing them all).
    """
    from fuseseg.engine.atomic import OutputError, clean_stale_temporaries

    failures: list[FrameFailure] = []
    cleaned: set[Path] = set()
    for frame in frames:
        folder = Path(out_dir) if out_dir is not None else frame.velodyne.parent
        if folder not in cleaned:
            cleaned.add(folder)
            clean_stale_temporaries(folder)
        try:
            info = infer_frame(model, cfg, frame, out_dir, device, pictures=pictures)
        except OutputError:
            raise
        except FRAME_ERRORS as error:
            failures.append(FrameFailure(frame, str(error).splitlines()[0] if str(error) else type(error).__name__))
            continue
        if report is not None:
            report(frame, info)
    return failures
