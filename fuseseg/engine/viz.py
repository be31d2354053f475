"""Pictures with OpenCV only (matplotlib is a development extra): range images, labels, overlays, loss curves.

Every function returns an ``(H, W, 3)`` uint8 **BGR** image (OpenCV's order) ready for :func:`save_png`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor

from fuseseg.contract import CLASS_NAMES

__all__ = [
    "CLASS_COLORS_BGR",
    "caption",
    "control_points_picture",
    "label_picture",
    "legend",
    "loss_curve",
    "points_on_image",
    "range_picture",
    "save_png",
    "stack",
    "widen",
    "widen_columns",
]

#: Colour per class (BGR): unknown dark grey, car blue, pedestrian red, cyclist yellow; empty pixels black.
CLASS_COLORS_BGR = np.array([[90, 90, 90], [235, 120, 30], [40, 40, 230], [0, 210, 240]], dtype=np.uint8)
_NAMES = CLASS_NAMES


def _np(x: Tensor | np.ndarray) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, Tensor) else np.asarray(x)


def _tall(img: np.ndarray, row_scale: int) -> np.ndarray:
    """Repeat rows: a 64-row range image is hard to read at 1:1."""
    return np.repeat(img, row_scale, axis=0) if row_scale > 1 else img


def range_picture(range_values: Tensor | np.ndarray, mask: Tensor | np.ndarray, row_scale: int = 3) -> np.ndarray:
    """Range (metres) as a colour map (near = warm), empty pixels black; log scale from 1 to 80 m."""
    r = _np(range_values).astype(np.float32)
    m = _np(mask).astype(bool)
    v = np.clip((np.log(np.clip(r, 1.0, 80.0)) - 0.0) / np.log(80.0), 0.0, 1.0)
    img = cv2.applyColorMap((255 * (1.0 - v)).astype(np.uint8), cv2.COLORMAP_TURBO)
    img[~m] = 0
    return _tall(img, row_scale)


def label_picture(labels: Tensor | np.ndarray, mask: Tensor | np.ndarray, row_scale: int = 3) -> np.ndarray:
    """Class colours per pixel, black where empty."""
    lab = _np(labels).astype(np.int64)
    m = _np(mask).astype(bool) & (lab >= 0)
    img = np.zeros((*lab.shape, 3), dtype=np.uint8)
    img[m] = CLASS_COLORS_BGR[np.clip(lab[m], 0, 3)]
    return _tall(img, row_scale)


def rgb_to_bgr_uint8(image: Tensor | np.ndarray) -> np.ndarray:
    """``(3, H, W)`` float RGB in [0, 1] -> ``(H, W, 3)`` uint8 BGR."""
    arr = _np(image)
    if arr.ndim == 3 and arr.shape[0] == 3:
        arr = arr.transpose(1, 2, 0)
    return np.ascontiguousarray((np.clip(arr, 0.0, 1.0) * 255 + 0.5).astype(np.uint8)[..., ::-1])


def points_on_image(
    image: Tensor | np.ndarray, image_xy: Tensor | np.ndarray, classes: Tensor | np.ndarray, radius: int = 1
) -> np.ndarray:
    """Draw points (corner-convention positions) coloured by class on the (dimmed) camera image."""
    img = (rgb_to_bgr_uint8(image).astype(np.float32) * 0.6).astype(np.uint8)
    xy = _np(image_xy)
    cls = _np(classes).astype(np.int64)
    h, w = img.shape[:2]
    for cls_id in (0, 1, 2, 3):  # background first, objects on top
        sel = cls == cls_id
        for x, y in xy[sel]:
            u, v = int(x), int(y)
            if 0 <= u < w and 0 <= v < h:
                cv2.circle(img, (u, v), radius, tuple(int(c) for c in CLASS_COLORS_BGR[cls_id]), -1)
    return img


def control_points_picture(
    base: np.ndarray, points_xy: Tensor | np.ndarray, row_scale: int = 3, color: tuple[int, int, int] = (255, 255, 255)
) -> np.ndarray:
    """Mark control points (corner-convention range-frame positions) on a range picture."""
    img = base.copy()
    for x, y in _np(points_xy):
        cv2.circle(img, (int(x), int(y * row_scale)), 4, color, 1, lineType=cv2.LINE_AA)
        cv2.circle(img, (int(x), int(y * row_scale)), 1, color, -1)
    return img


def caption(img: np.ndarray, text: str) -> np.ndarray:
    """Add a text bar above ``img``."""
    bar = np.full((22, img.shape[1], 3), 255, dtype=np.uint8)
    cv2.putText(bar, text, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return np.vstack([bar, img])


def legend(width: int) -> np.ndarray:
    """A bar naming the class colours."""
    bar = np.full((22, width, 3), 255, dtype=np.uint8)
    x = 4
    for name, color in zip(_NAMES, CLASS_COLORS_BGR):
        cv2.rectangle(bar, (x, 5), (x + 12, 17), tuple(int(c) for c in color), -1)
        cv2.putText(bar, name, (x + 16, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        x += 20 + 9 * len(name)
    return bar


def widen(img: np.ndarray, width: int) -> np.ndarray:
    """Enlarge by the integer factor (nearest neighbour: pixels stay crisp) making ``img`` at least ``width`` wide."""
    factor = max(1, -(-width // img.shape[1]))
    if factor == 1:
        return img
    return cv2.resize(img, (img.shape[1] * factor, img.shape[0] * factor), interpolation=cv2.INTER_NEAREST)


def widen_columns(img: np.ndarray, factor: int) -> np.ndarray:
    """Repeat columns ``factor`` times (a 64-row range image enlarged across only, keeping its rows' scale)."""
    return np.repeat(img, factor, axis=1) if factor > 1 else img


def stack(images: Sequence[np.ndarray], gap: int = 4) -> np.ndarray:
    """Stack pictures vertically (padded to the widest, white gaps)."""
    width = max(i.shape[1] for i in images)
    rows = []
    for img in images:
        pad = np.full((img.shape[0], width - img.shape[1], 3), 255, dtype=np.uint8)
        rows += [np.hstack([img, pad]), np.full((gap, width, 3), 255, dtype=np.uint8)]
    return np.vstack(rows[:-1])


def loss_curve(
    series: dict[str, tuple[Sequence[float], Sequence[float]]], size: tuple[int, int] = (360, 640), title: str = ""
) -> np.ndarray:
    """Line plot of ``{name: (steps, values)}`` on a log-scaled loss axis."""
    h, w = size
    img = np.full((h, w, 3), 255, dtype=np.uint8)
    left, right, top, bottom = 60, 20, 30, 40
    colors = [(200, 90, 20), (30, 30, 210), (20, 160, 20), (150, 20, 150)]
    data = {k: (np.asarray(s, float), np.asarray(v, float)) for k, (s, v) in series.items() if len(s)}
    if not data:
        return caption(img, title or "no data")
    xs = np.concatenate([s for s, _ in data.values()])
    ys = np.concatenate([v for _, v in data.values()])
    ys = ys[np.isfinite(ys) & (ys > 0)]
    x0, x1 = float(xs.min()), float(max(xs.max(), xs.min() + 1))
    y0, y1 = (np.log10(ys.min()), np.log10(ys.max())) if ys.size else (0.0, 1.0)
    if y1 - y0 < 1e-6:
        y0, y1 = y0 - 0.5, y1 + 0.5

    def px(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        u = left + (x - x0) / (x1 - x0) * (w - left - right)
        v = top + (1 - (np.log10(np.clip(y, 1e-12, None)) - y0) / (y1 - y0)) * (h - top - bottom)
        return np.stack([u, v], 1).astype(np.int32)

    cv2.rectangle(img, (left, top), (w - right, h - bottom), (0, 0, 0), 1)
    for frac in (0.0, 0.5, 1.0):
        yv = 10 ** (y0 + frac * (y1 - y0))
        v = int(top + (1 - frac) * (h - top - bottom))
        cv2.putText(img, f"{yv:.3g}", (4, v + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        xv = x0 + frac * (x1 - x0)
        u = int(left + frac * (w - left - right))
        cv2.putText(img, f"{xv:.0f}", (u - 10, h - bottom + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    cv2.putText(img, "step", (w // 2 - 15, h - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for i, (name, (s, v)) in enumerate(data.items()):
        ok = np.isfinite(v) & (v > 0)
        color = colors[i % len(colors)]
        if ok.sum() >= 2:
            cv2.polylines(img, [px(s[ok], v[ok])], False, color, 2, cv2.LINE_AA)
        cv2.putText(img, name, (w - right - 150, top + 18 + 18 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.5, color, 1)
    return caption(img, title) if title else img


def save_png(path: str | Path, img: np.ndarray) -> Path:
    """Write a BGR uint8 picture as PNG (creating the folder), atomically (:mod:`fuseseg.engine.atomic`).

    Raises:
        ValueError: OpenCV cannot encode ``img`` as PNG.
        OutputError: the disk refused the write (the previous file is unchanged).
    """
    from fuseseg.engine.atomic import write_bytes

    path = Path(path)
    ok, encoded = cv2.imencode(".png", img)
    if not ok:
        raise ValueError(f"cannot encode a picture of shape {img.shape} ({img.dtype}) as PNG for {path}")
    return write_bytes(path, encoded.tobytes())


def warped_image_picture(sample: dict, num_control_points: int = 48, row_scale: int = 3) -> tuple[np.ndarray, Tensor]:
    """The camera image warped into the range view by the fitted spline, and the control points used.

    Returns:
        The picture (BGR, rows repeated) and the ``(K, 2)`` control points (range-frame corner positions).
    """
    from fuseseg_geo import SplineWarp

    range_xy = sample["corr_range_xy"][None]
    image_xy = sample["corr_image_xy"][None]
    h, w = (int(s) for s in sample["range_image"].shape[-2:])
    image = sample["image"][None]
    warp = SplineWarp(num_control_points=num_control_points)
    field = warp.fit(range_xy, image_xy)
    with torch.no_grad():
        source_size = tuple(int(s) for s in image.shape[-2:])
        warped = warp(image, field, target_size=(h, w), target_frame_size=(h, w), source_frame_size=source_size)[0]
    control, _ = warp.select_control_points(range_xy)  # the points the fit used
    warped = warped * sample["mask"][None].to(warped.dtype)
    return _tall(rgb_to_bgr_uint8(warped), row_scale), range_xy[0, control[0]]
