"""Camera occlusion of LiDAR points: a z-buffer test in the camera image.

The camera and the LiDAR sit about 0.3 m apart on a KITTI car (the LiDAR 0.27 m behind and 0.08 m above the left
colour camera), so near a depth discontinuity the LiDAR sees background points that the camera does not: in the
image they project onto the foreground object. Their projected positions are geometrically right, but the image
features there belong to the occluder, and as spline control points they sit where the range-to-image mapping
folds over.

The test (z-buffer style): every point writes its depth into the image pixel it falls in (the nearest wins). A
point of depth ``d`` is hidden by a nearer depth ``d'`` when ``d > (1 + rel_tolerance) d' + abs_tolerance_m``, and
it is occluded when

1. *footprint*: a hidden-by depth lies in the window of ``(2 rx + 1) x (2 ry + 1)`` pixels around its own pixel
   (``radius_px = (rx, ry)``), or
2. *bracket*: hidden-by depths of one surface (the two nearest agree within the same tolerances) lie on both sides
   of it, left and right within ``span_px[0]`` pixels (in the rows of the footprint window), or above and below
   within ``span_px[1]`` pixels (in its columns).

LiDAR points are samples, not surfaces. The footprint stands for the patch of surface each nearer sample
represents, about half the sample spacing on either side: on KITTI (f = 707 px) an HDL-64E's columns are 0.17 deg
apart (2.2 px in the image, more towards the image sides) and its beams 0.33 to 0.5 deg (4 to 6 px), hence the
default ``(1, 2)``. A wider footprint finds more of the hidden points next to silhouettes but flags as many
visible ones; on the synthetic scenes (below) no window does better than about 0.8 for both precision and recall.
The bracket finds what the footprint misses inside an occluder: where its own returns are missing (dark glass,
tyres, the camera seeing a part of it between two beams) the points behind show through, and the occluder's
returns around them give them away. One surface on both sides keeps the gap between two objects from counting.
The tolerances keep continuous surfaces from hiding themselves: across a window, the ground seen at a grazing
angle or a car body can get 20% nearer without occluding anything.

Convention:
    Image positions use the corner convention of :mod:`fuseseg_geo.calibration`: a point at ``(x, y)`` falls in
    pixel ``(floor(y), floor(x))`` of an image of size ``(H, W)``; points outside ``[0, W) x [0, H)`` or at a
    depth <= 0 (or NaN) neither occlude nor are occluded.

Accuracy on the synthetic scenes, whose generator knows the true visibility (``tests/geo/test_occlusion.py``,
``experiments/warp_cross_validation.md``): precision 0.82 to 0.86 and recall 0.79 to 0.80 on two sets of 8 frames
(the first rule, a (1, 4) window alone: 0.78 to 0.82 and 0.74). What limits both is mostly the sampling, not
the rule. Occluders the LiDAR barely returns from (bicycle tubes and tyres lose 80-90% of the returns) leave no
trace: they hide 13% of the occluded points, so even a test that found every other one would reach recall 0.87.
And a silhouette lies somewhere between the last foreground sample and the first background one, so at every
silhouette row the first background sample is hidden or not depending on where in that gap the edge falls, which
no sample tells (73% of the other misses lie within one beam spacing of a point that hides them).
With the camera-LiDAR offset tripled (three times the parallax for the same sample spacing) the same rule
reaches precision 0.89 and recall 0.75 (4 frames): the 0.9 an application may want needs a denser sensor or the
image itself.

Other resolutions: the windows are pixels of KITTI's full-resolution colour camera (f = 707 px,
:data:`OCCLUSION_REFERENCE_FOCAL_PX`), i.e. angles. For an image scaled by ``s`` (or any camera, ``s = f / 707``)
pass ``pixel_scale=s``: positions are divided by it before the test, so a half-resolution image gets the
full-resolution answer instead of windows twice as wide in angle.
"""

from __future__ import annotations

import torch
from torch import Tensor

from fuseseg_geo._checks import check_floating, check_mask, check_same_device, check_shape, check_size

__all__ = [
    "DEFAULT_OCCLUSION_RADIUS_PX",
    "DEFAULT_OCCLUSION_SPAN_PX",
    "OCCLUSION_REFERENCE_FOCAL_PX",
    "camera_occlusion_mask",
    "occlusion_radius",
]

#: ``(rx, ry)`` half-size of the footprint window in image pixels (see the module docstring).
DEFAULT_OCCLUSION_RADIUS_PX: tuple[int, int] = (1, 2)
#: ``(sx, sy)`` reach of the bracket test in image pixels, left/right and up/down (see the module docstring).
DEFAULT_OCCLUSION_SPAN_PX: tuple[int, int] = (8, 10)
#: Focal length (px) of the camera the windows are meant for: KITTI's colour camera at full resolution.
OCCLUSION_REFERENCE_FOCAL_PX: float = 707.0493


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


def _pixel_scale(pixel_scale: float | Tensor, batch: int, like: Tensor) -> Tensor | None:
    """``pixel_scale`` as a ``(B,)`` tensor of ``like``'s dtype, None for 1; raises naming it unless all are > 0."""
    if isinstance(pixel_scale, Tensor):
        if pixel_scale.ndim > 1 or pixel_scale.numel() not in (1, batch):
            raise ValueError(
                f"pixel_scale must be a float or a ({batch},) tensor, got shape {tuple(pixel_scale.shape)}"
            )
        scale = pixel_scale.detach().to(like.device, like.dtype).reshape(-1).expand(batch)
    elif isinstance(pixel_scale, (int, float)) and not isinstance(pixel_scale, bool):
        if float(pixel_scale) == 1.0:
            return None
        scale = like.new_full((batch,), float(pixel_scale))
    else:
        raise TypeError(f"pixel_scale must be a float or a tensor, got {type(pixel_scale).__name__}")
    if not bool((scale > 0).all() & torch.isfinite(scale).all()):
        raise ValueError(f"pixel_scale must be finite and > 0, got {pixel_scale!r}")
    return scale


def _window_min(values: Tensor, length: int, dim: int) -> Tensor:
    """``out[j] = min(values[j : j + length])`` along ``dim`` (which gets ``length - 1`` shorter).

    By doubling (a sparse table): about ``log2(length) + 1`` passes instead of ``length - 1`` shifted minima. These
    passes over the image-sized buffer are most of the test's time.
    """
    out, covered = values, 1
    while 2 * covered <= length:
        size = out.shape[dim] - covered
        out = torch.minimum(out.narrow(dim, 0, size), out.narrow(dim, covered, size))
        covered *= 2
    if covered < length:  # two overlapping windows of `covered` cover `length`
        rest = length - covered
        size = out.shape[dim] - rest
        out = torch.minimum(out.narrow(dim, 0, size), out.narrow(dim, rest, size))
    return out


def camera_occlusion_mask(
    image_xy: Tensor,
    depth: Tensor,
    image_size: tuple[int, int],
    mask: Tensor | None = None,
    radius_px: int | tuple[int, int] = DEFAULT_OCCLUSION_RADIUS_PX,
    rel_tolerance: float = 0.2,
    abs_tolerance_m: float = 0.3,
    span_px: int | tuple[int, int] = DEFAULT_OCCLUSION_SPAN_PX,
    pixel_scale: float | Tensor = 1.0,
) -> Tensor:
    r"""Correspondences whose LiDAR point is hidden from the camera by a nearer point projecting close to it.

    A point of depth :math:`d` is hidden by a depth :math:`d'` when :math:`d > (1 + \text{rel}) d' + \text{abs}`.
    It is occluded when a valid point that hides it falls within ``radius_px`` of its pixel (Chebyshev distance in
    pixels, per axis), or when the nearest points on both sides of it hide it and agree (one surface: depths
    :math:`a \le b` with :math:`b \le (1 + \text{rel}) a + \text{abs}`), left and right within ``span_px[0]``
    columns (and ``radius_px[1]`` rows), or above and below within ``span_px[1]`` rows (and ``radius_px[0]``
    columns). See the module docstring for why.

    Args:
        image_xy: :math:`(B, M, 2)` image positions ``(x, y)`` of the correspondences (corner convention).
        depth: :math:`(B, M)` their camera depths (the third homogeneous coordinate of the projection).
        image_size: ``(H, W)`` of the camera image.
        mask: :math:`(B, M)` bool, false for padding: such entries neither occlude nor are occluded.
        radius_px: footprint half-size, ``r`` or ``(rx, ry)`` in pixels; 0 tests the point's own pixel only.
        rel_tolerance: how much farther, relative to the nearer point, a point must be to count as hidden.
        abs_tolerance_m: and by how much more, in the unit of ``depth`` (metres).
        span_px: reach of the bracket test, ``s`` or ``(sx, sy)`` in pixels; 0 turns it off along that axis
            (``span_px=0`` is the footprint test alone).
        pixel_scale: image pixels per window pixel, a float > 0 or :math:`(B,)` per sample: ``f / 707`` for a
            camera of focal length ``f`` (0.5 for KITTI's image at half size), see the module docstring.

    Returns:
        :math:`(B, M)` bool, true for occluded correspondences. The nearest valid point of a sample is never
        occluded, so a sample with a valid point always keeps at least one.

    Example:
        >>> xy = torch.tensor([[[10.5, 10.5], [11.5, 12.5], [40.5, 10.5]]])  # the second sits behind the first
        >>> depth = torch.tensor([[5.0, 20.0, 20.0]])
        >>> camera_occlusion_mask(xy, depth, (32, 64)).tolist()
        [[False, True, False]]
        >>> xy = torch.tensor([[[10.5, 10.5], [16.5, 10.5], [22.5, 10.5]]])  # a gap of 6 px in a near surface
        >>> camera_occlusion_mask(xy, torch.tensor([[5.0, 20.0, 5.5]]), (32, 64)).tolist()
        [[False, True, False]]
    """
    check_shape(image_xy, "image_xy", ("B", "M", 2))
    check_floating(image_xy, "image_xy")
    check_shape(depth, "depth", tuple(image_xy.shape[:2]))
    check_floating(depth, "depth")
    check_same_device({"image_xy": image_xy, "depth": depth})
    height, width = check_size(image_size, "image_size")
    rx, ry = occlusion_radius(radius_px)
    sx, sy = occlusion_radius(span_px, "span_px")
    if not float(rel_tolerance) >= 0.0:
        raise ValueError(f"rel_tolerance must be >= 0, got {rel_tolerance!r}")
    if not float(abs_tolerance_m) >= 0.0:
        raise ValueError(f"abs_tolerance_m must be >= 0, got {abs_tolerance_m!r}")
    batch, num, _ = image_xy.shape
    valid = check_mask(mask, "mask", (batch, num), image_xy.device)
    scale = _pixel_scale(pixel_scale, batch, image_xy)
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
        if scale is not None:  # the image decides what is inside; the windows count window pixels
            xy = xy / scale[:, None, None]
            col, row = xy[..., 0].floor(), xy[..., 1].floor()
        # The buffer covers the rows and columns the points occupy (a LiDAR fills the lower half of a KITTI image),
        # padded with inf so that no window read needs a bounds test.
        col = torch.where(inside, col, 0.0).to(torch.int64)
        row = torch.where(inside, row, 0.0).to(torch.int64)
        top, left = int(row[inside].min()), int(col[inside].min())
        rows, cols = int(row.max()) - top + 1, int(col.max()) - left + 1
        pad_x, pad_y = max(rx, sx), max(ry, sy)
        wide = cols + 2 * pad_x
        row, col = (row - top).clamp_min(0) + pad_y, (col - left).clamp_min(0) + pad_x
        zbuffer = torch.full((batch, (rows + 2 * pad_y) * wide), float("inf"), dtype=z.dtype, device=z.device)
        zbuffer.scatter_reduce_(1, row * wide + col, torch.where(inside, z, float("inf")), "amin")
        zbuffer = zbuffer.reshape(batch, rows + 2 * pad_y, wide)

        def hidden_by(nearer: Tensor) -> Tensor:
            return z > nearer * (1.0 + float(rel_tolerance)) + float(abs_tolerance_m)

        def bracket(a: Tensor, b: Tensor) -> Tensor:
            near, far = torch.minimum(a, b), torch.maximum(a, b)
            return hidden_by(far) & (far <= near * (1.0 + float(rel_tolerance)) + float(abs_tolerance_m))

        # Window minima are separable: over a run of columns, then over a run of rows (`_window_min`: entry (i, j)
        # of the result covers the window whose first row is i and first column j), read at the points. The inf
        # padding of max(r, s) pixels keeps every window inside the buffer. Dense passes over the buffer beat
        # reading each window row at the points: the points fill about a tenth of the pixels of their rows.
        def read(grid: Tensor, row_offset: int, col_offset: int) -> Tensor:
            return grid.flatten(1).gather(1, (row + row_offset) * grid.shape[-1] + col + col_offset)

        columns = _window_min(zbuffer, 2 * rx + 1, -1)
        occluded = hidden_by(read(_window_min(columns, 2 * ry + 1, -2), -ry, -rx))
        if sy > 0:
            vertical = _window_min(columns, sy, -2)
            occluded |= bracket(read(vertical, -sy, -rx), read(vertical, 1, -rx))
        if sx > 0:
            horizontal = _window_min(_window_min(zbuffer, sx, -1), 2 * ry + 1, -2)
            occluded |= bracket(read(horizontal, -ry, -sx), read(horizontal, -ry, 1))
        return inside & occluded
