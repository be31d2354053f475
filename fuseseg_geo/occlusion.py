"""Camera occlusion of LiDAR points: a z-buffer test in the camera image.

The camera and the LiDAR sit about 0.3 m apart on a KITTI car (the LiDAR 0.27 m behind and 0.08 m above the left
colour camera), so near a depth discontinuity the LiDAR sees background points that the camera does not: in the
image they project onto the foreground object. Their projected positions are geometrically right, but the image
features there belong to the occluder, and as spline control points they sit where the range-to-image mapping
folds over.

The test (z-buffer style): every point writes its depth into the image pixel it falls in (the nearest wins); a
point is occluded when some pixel of the window of ``(2 rx + 1) x (2 ry + 1)`` pixels around its own holds a
point nearer than ``depth / (1 + rel_tolerance) - abs_tolerance_m``. LiDAR points are samples, not surfaces: the
window stands for the patch of surface each nearer sample represents, about half the sample spacing on either
side. On KITTI (f = 707 px) an HDL-64E's columns are 0.18 deg apart (2.2 px in the image, more towards the image
sides) and its beams 0.33 to 0.5 deg (4 to 6 px), so the default ``radius_px = (1, 4)`` reaches the next sample
across and the next beam up or down. The tolerances keep continuous surfaces from hiding themselves: across a
window, the ground seen at a grazing angle or a car body can get 20% nearer without occluding anything.

Convention:
    Image positions use the corner convention of :mod:`fuseseg_geo.calibration`: a point at ``(x, y)`` falls in
    pixel ``(floor(y), floor(x))`` of an image of size ``(H, W)``; points outside ``[0, W) x [0, H)`` or at a
    depth <= 0 neither occlude nor are occluded.

Accuracy on the synthetic scenes, whose generator knows the true visibility (``tests/geo/test_occlusion.py``,
``experiments/warp_cross_validation.md``): precision about 0.8, recall about 0.75. Misses come from occluders the
LiDAR barely returns from (bicycle tubes and tyres drop 80-90% of the returns) and from the sub-sample band along
every silhouette, where the samples cannot tell whether the occluder's edge covers a point or not.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from fuseseg_geo._checks import check_floating, check_mask, check_same_device, check_shape

__all__ = ["DEFAULT_OCCLUSION_RADIUS_PX", "camera_occlusion_mask", "occlusion_radius"]

#: ``(rx, ry)`` half-size of the z-buffer window in image pixels (see the module docstring).
DEFAULT_OCCLUSION_RADIUS_PX: tuple[int, int] = (1, 4)


def occlusion_radius(radius_px: int | tuple[int, int], name: str = "radius_px") -> tuple[int, int]:
    """``radius_px`` as ``(rx, ry)``; raises naming ``name`` unless it is an int >= 0 or a pair of them."""
    values = (radius_px, radius_px) if isinstance(radius_px, int) and not isinstance(radius_px, bool) else radius_px
    if (
        not isinstance(values, (tuple, list))
        or len(values) != 2
        or any(not isinstance(v, int) or isinstance(v, bool) or v < 0 for v in values)
    ):
        raise ValueError(f"{name} must be an int >= 0 or a pair (rx, ry) of them, got {radius_px!r}")
    return int(values[0]), int(values[1])


def camera_occlusion_mask(
    image_xy: Tensor,
    depth: Tensor,
    image_size: tuple[int, int],
    mask: Tensor | None = None,
    radius_px: int | tuple[int, int] = DEFAULT_OCCLUSION_RADIUS_PX,
    rel_tolerance: float = 0.3,
    abs_tolerance_m: float = 0.3,
) -> Tensor:
    r"""Correspondences whose LiDAR point is hidden from the camera by a nearer point projecting close to it.

    A point of depth :math:`d` is occluded when a valid point of depth :math:`d'` falls within ``radius_px`` of
    its pixel (Chebyshev distance in pixels, per axis) with :math:`d > (1 + \text{rel}) d' + \text{abs}`.

    Args:
        image_xy: :math:`(B, M, 2)` image positions ``(x, y)`` of the correspondences (corner convention).
        depth: :math:`(B, M)` their camera depths (the third homogeneous coordinate of the projection).
        image_size: ``(H, W)`` of the camera image.
        mask: :math:`(B, M)` bool, false for padding: such entries neither occlude nor are occluded.
        radius_px: half-size of the window, ``r`` or ``(rx, ry)`` in pixels; 0 tests the point's own pixel only.
        rel_tolerance: how much farther, relative to the nearer point, a point must be to count as hidden.
        abs_tolerance_m: and by how much more, in the unit of ``depth`` (metres).

    Returns:
        :math:`(B, M)` bool, true for occluded correspondences. The nearest valid point of a sample is never
        occluded, so a sample with a valid point always keeps at least one.

    Example:
        >>> xy = torch.tensor([[[10.5, 10.5], [11.5, 12.5], [40.5, 10.5]]])  # the second sits behind the first
        >>> depth = torch.tensor([[5.0, 20.0, 20.0]])
        >>> camera_occlusion_mask(xy, depth, (32, 64)).tolist()
        [[False, True, False]]
    """
    check_shape(image_xy, "image_xy", ("B", "M", 2))
    check_floating(image_xy, "image_xy")
    check_shape(depth, "depth", tuple(image_xy.shape[:2]))
    check_floating(depth, "depth")
    check_same_device({"image_xy": image_xy, "depth": depth})
    if len(image_size) != 2 or any(not isinstance(v, int) or isinstance(v, bool) or v <= 0 for v in image_size):
        raise ValueError(f"image_size must be (H, W) with positive ints, got {image_size!r}")
    rx, ry = occlusion_radius(radius_px)
    if not float(rel_tolerance) >= 0.0:
        raise ValueError(f"rel_tolerance must be >= 0, got {rel_tolerance!r}")
    if not float(abs_tolerance_m) >= 0.0:
        raise ValueError(f"abs_tolerance_m must be >= 0, got {abs_tolerance_m!r}")
    batch, num, _ = image_xy.shape
    valid = check_mask(mask, "mask", (batch, num), image_xy.device)
    height, width = int(image_size[0]), int(image_size[1])
    if num == 0:
        return torch.zeros(batch, 0, dtype=torch.bool, device=image_xy.device)

    with torch.no_grad():
        xy = image_xy.detach()
        z = depth.detach()
        col, row = xy[..., 0].floor(), xy[..., 1].floor()
        # NaN positions or depths fail every comparison, so they drop out here.
        inside = valid & (z > 0) & (col >= 0) & (col < width) & (row >= 0) & (row < height)
        if not bool(inside.any()):
            return inside
        # The buffer covers the rows and columns the points occupy (a LiDAR fills the lower half of a KITTI image).
        col = torch.where(inside, col, 0.0).to(torch.int64)
        row = torch.where(inside, row, 0.0).to(torch.int64)
        top, left = int(row[inside].min()), int(col[inside].min())
        rows, cols = int(row.max()) - top + 1, int(col.max()) - left + 1
        row, col = (row - top).clamp_min(0), (col - left).clamp_min(0)
        pixel = row * cols + col
        zbuffer = torch.full((batch, rows * cols), float("inf"), dtype=z.dtype, device=z.device)
        zbuffer.scatter_reduce_(1, pixel, torch.where(inside, z, float("inf")), "amin")
        # The window minimum is separable: a minimum along each row over 2 rx + 1 shifted views (max_pool2d is 4x
        # slower on this single-channel shape on CPU), then the minimum of 2 ry + 1 rows, read at the points only.
        padded = F.pad(zbuffer.reshape(batch, rows, cols), (rx, rx), value=float("inf"))
        along = padded[..., :cols].clone()
        for dx in range(1, 2 * rx + 1):
            torch.minimum(along, padded[..., dx : dx + cols], out=along)
        # ry rows of inf above and below: the row reads need no bounds test.
        along = F.pad(along, (0, 0, ry, ry), value=float("inf")).reshape(batch, (rows + 2 * ry) * cols)
        nearest = along.gather(1, pixel)  # dy = -ry: row - ry + ry
        for dy in range(1, 2 * ry + 1):
            torch.minimum(nearest, along.gather(1, pixel + dy * cols), out=nearest)
        return inside & (z > nearest * (1.0 + float(rel_tolerance)) + float(abs_tolerance_m))
