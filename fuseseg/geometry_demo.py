"""The geometry on the bundled real KITTI frames, as pictures: range image, control points, RGB warped into it.

``run(out_dir)`` writes, per frame, ``<frame>_geometry.png``: the range channel of the beam-id range image, the
48 FPS control points on it, the camera image with the projected points and the control points, and the camera
image warped into the range view by the paper's order-1 spline. It returns the measured figures.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from fuseseg_geo import LidarCameraCalibration, RangeProjector, SplineWarp, samples

__all__ = ["render_frame", "run"]

ROW_SCALE = 4  # 64 beams drawn 4 px tall: the range image is 512 x 64


def _colorize(values: np.ndarray, mask: np.ndarray, vmax: float) -> np.ndarray:
    scaled = np.clip(values / vmax, 0, 1)
    colours = cv2.applyColorMap((255 * (1 - scaled)).astype(np.uint8), cv2.COLORMAP_TURBO)
    colours[~mask] = 0
    return colours


def _upscale_rows(image: np.ndarray) -> np.ndarray:
    return np.repeat(image, ROW_SCALE, axis=0)


def _label(image: np.ndarray, text: str) -> np.ndarray:
    banner = np.full((22, image.shape[1], 3), 32, np.uint8)
    cv2.putText(banner, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return np.concatenate([banner, image], 0)


def render_frame(name: str, num_control_points: int = 48) -> tuple[np.ndarray, dict[str, float]]:
    """Picture (BGR uint8) and figures of one bundled KITTI object frame."""
    root = samples.kitti_object_root() / "training"
    points = np.fromfile(root / "velodyne" / f"{name}.bin", dtype=np.float32).reshape(-1, 4)
    bgr = cv2.imread(str(root / "image_2" / f"{name}.png"), cv2.IMREAD_COLOR)
    if bgr is None:
        raise FileNotFoundError(root / "image_2" / f"{name}.png")
    height, width = bgr.shape[:2]
    calibration = LidarCameraCalibration.from_kitti_object(root / "calib" / f"{name}.txt")
    image = RangeProjector()(points)
    corr = calibration.correspondences(image, (height, width))
    target, source = corr.range_xy[corr.valid][None], corr.image_xy[corr.valid][None]

    warp = SplineWarp(num_control_points)
    field = warp.fit(target, source)
    control, _ = warp.select_control_points(target)
    control_range = target[0, control[0]].numpy()
    control_image = source[0, control[0]].numpy()
    error = (warp.positions(field, target) - source).norm(dim=-1)[0]

    mask = image.mask.numpy()
    range_view = _upscale_rows(_colorize(image.data[3].numpy(), mask, 60.0))
    for x, y in control_range:
        cv2.circle(range_view, (int(x), int(y * ROW_SCALE)), 4, (255, 255, 255), -1, cv2.LINE_AA)
        cv2.circle(range_view, (int(x), int(y * ROW_SCALE)), 4, (0, 0, 0), 1, cv2.LINE_AA)

    camera = bgr.copy()
    depth = corr.depth[corr.valid].numpy()
    colours = _colorize(depth[None], np.ones((1, len(depth)), bool), 60.0)[0]
    for (x, y), colour in zip(source[0].numpy()[::3], colours[::3]):
        cv2.circle(camera, (int(x), int(y)), 1, tuple(int(c) for c in colour), -1)
    for x, y in control_image:
        cv2.drawMarker(camera, (int(x), int(y)), (255, 255, 255), cv2.MARKER_CROSS, 12, 2)

    rgb = torch.from_numpy(bgr[..., ::-1].copy()).permute(2, 0, 1)[None].float() / 255
    warped = warp(rgb, field, (64, 512), (64, 512), (height, width))
    warped_bgr = (warped[0].permute(1, 2, 0).numpy()[..., ::-1] * 255).astype(np.uint8)
    warped_bgr = _upscale_rows(warped_bgr)

    camera = cv2.resize(camera, (512, round(height * 512 / width)), interpolation=cv2.INTER_AREA)
    panels = [
        _label(range_view, f"{name}: beam-id range image (range), {num_control_points} FPS control points"),
        _label(camera, f"camera image, {int(corr.valid.sum())} correspondences, control points (+)"),
        _label(warped_bgr, f"camera image warped into the range view (order-1 spline, N={num_control_points})"),
    ]
    figures = {
        "points": float(points.shape[0]),
        "fill_fraction": float(mask.mean()),
        "correspondences": float(corr.valid.sum()),
        "warp_median_px": float(error.median()),
        "warp_p90_px": float(error.quantile(0.9)),
    }
    return np.concatenate(panels, 0), figures


def run(out_dir: str | Path, num_control_points: int = 48) -> dict[str, dict[str, float]]:
    """Write one picture per bundled frame to ``out_dir`` and return the figures per frame."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    results = {}
    for name in samples.KITTI_OBJECT_FRAMES:
        picture, figures = render_frame(name, num_control_points)
        cv2.imwrite(str(out / f"{name}_geometry.png"), picture)
        results[name] = figures
    return results
