"""The geometry on the bundled real KITTI frames, as pictures: range image, control points, RGB warped into it.

``run(out_dir)`` writes, per frame, ``<frame>_geometry.png``: the range channel of the beam-id range image with
the 48 FPS control points, the camera image with the projected points (coloured by camera depth) and the control
points, and the camera image warped into the range view by the paper's order-1 spline. It returns the measured
figures. The files are read by :mod:`fuseseg.data.kitti_io` and the pictures drawn by :mod:`fuseseg.engine.viz`,
as everywhere else in the application.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from fuseseg.data.kitti_io import read_image, read_velodyne
from fuseseg.engine import viz
from fuseseg_geo import LidarCameraCalibration, RangeProjector, SplineWarp, samples

__all__ = ["render_frame", "run"]

ROW_SCALE = 4  # 64 beams drawn 4 px tall: the range image is 512 x 64


def _depth_colours(depth: np.ndarray, vmax: float = 60.0) -> np.ndarray:
    """``(M, 3)`` BGR colours of depths in metres (near = warm), the colour map of :func:`viz.range_picture`."""
    scaled = np.clip(depth / vmax, 0.0, 1.0)
    return cv2.applyColorMap((255 * (1 - scaled)).astype(np.uint8)[:, None], cv2.COLORMAP_TURBO)[:, 0]


def render_frame(name: str, num_control_points: int = 48) -> tuple[np.ndarray, dict[str, float]]:
    """Picture (BGR uint8) and figures of one bundled KITTI object frame."""
    root = samples.kitti_object_root() / "training"
    points = read_velodyne(root / "velodyne" / f"{name}.bin")  # (N, 4)
    image = read_image(root / "image_2" / f"{name}.png")  # (3, H, W) RGB in [0, 1]
    height, width = (int(s) for s in image.shape[1:])
    calibration = LidarCameraCalibration.from_kitti_object(root / "calib" / f"{name}.txt")
    range_image = RangeProjector()(points)
    corr = calibration.correspondences(range_image, (height, width))
    target, source = corr.range_xy[corr.valid][None], corr.image_xy[corr.valid][None]  # (1, M, 2) each

    warp = SplineWarp(num_control_points)
    field = warp.fit(target, source)
    control_range = field.centers[0]  # (N, 2): the control points the fit chose
    control_image = field(control_range[None])[0]  # exact there: the spline interpolates its control points
    error = (warp.positions(field, target) - source).norm(dim=-1)[0]

    mask = range_image.mask
    range_view = viz.control_points_picture(
        viz.range_picture(range_image.data[3], mask, ROW_SCALE), control_range, ROW_SCALE
    )
    camera = viz.rgb_to_bgr_uint8(image)
    colours = _depth_colours(corr.depth[corr.valid].numpy())
    for (x, y), colour in zip(source[0].numpy()[::3], colours[::3]):
        cv2.circle(camera, (int(x), int(y)), 1, tuple(int(c) for c in colour), -1)
    for x, y in control_image.tolist():
        cv2.drawMarker(camera, (int(x), int(y)), (255, 255, 255), cv2.MARKER_CROSS, 12, 2)
    camera = cv2.resize(camera, (512, round(height * 512 / width)), interpolation=cv2.INTER_AREA)

    with torch.no_grad():
        warped = warp(
            image[None], field, target_size=(64, 512), target_frame_size=(64, 512), source_frame_size=(height, width)
        )
    warped_view = np.repeat(viz.rgb_to_bgr_uint8(warped[0]), ROW_SCALE, axis=0)

    picture = viz.stack(
        [
            viz.caption(range_view, f"{name}: beam-id range image (range), {num_control_points} FPS control points"),
            viz.caption(camera, f"camera image, {int(corr.valid.sum())} correspondences, control points (+)"),
            viz.caption(
                warped_view, f"camera image warped into the range view (order-1 spline, N={num_control_points})"
            ),
        ]
    )
    figures = {
        "points": float(points.shape[0]),
        "fill_fraction": float(mask.float().mean()),
        "correspondences": float(corr.valid.sum()),
        "warp_median_px": float(error.median()),
        "warp_p90_px": float(error.quantile(0.9)),
    }
    return picture, figures


def run(out_dir: str | Path, num_control_points: int = 48) -> dict[str, dict[str, float]]:
    """Write one picture per bundled frame to ``out_dir`` and return the figures per frame."""
    out = Path(out_dir)
    results = {}
    for name in samples.KITTI_OBJECT_FRAMES:
        picture, figures = render_frame(name, num_control_points)
        viz.save_png(out / f"{name}_geometry.png", picture)
        results[name] = figures
    return results
