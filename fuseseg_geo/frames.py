"""Frame conventions: where a feature map's pixels sit in its sensor's frame, and which of them data covers.

A frame of size ``(H, W)`` spans ``[0, W] x [0, H]`` (the corner convention of :mod:`fuseseg_geo.calibration`):
pixel ``(r, c)`` has its centre at ``(c + 0.5, r + 0.5)``. A feature map of size ``(h, w)`` covers its whole frame,
so its pixel ``(i, j)`` sits at ``((j + 0.5) W / w, (i + 0.5) H / h)``. :func:`frame_to_grid` is the one place that
converts frame positions to ``grid_sample``'s normalised coordinates (``align_corners=False``), and
:func:`visibility_mask` says which feature pixels hold data (e.g. which range pixels a camera sees).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from fuseseg_geo._checks import check_mask, check_shape, check_size

__all__ = ["feature_pixel_centres", "frame_to_grid", "visibility_mask"]


def feature_pixel_centres(
    feature_size: tuple[int, int],
    frame_size: tuple[int, int],
    device: torch.device | None = None,
    dtype: torch.dtype = torch.float32,
) -> Tensor:
    """Frame positions of the pixel centres of a feature map, row-major, ``(h * w, 2)`` as ``(x, y)``.

    Example:
        >>> feature_pixel_centres((1, 2), (64, 512)).tolist()
        [[128.0, 32.0], [384.0, 32.0]]
    """
    h, w = check_size(feature_size, "feature_size")
    height, width = check_size(frame_size, "frame_size")
    ys = (torch.arange(h, device=device, dtype=dtype) + 0.5) * (height / h)
    xs = (torch.arange(w, device=device, dtype=dtype) + 0.5) * (width / w)
    grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([grid_x, grid_y], -1).reshape(-1, 2)


def frame_to_grid(positions: Tensor, frame_size: tuple[int, int] | Tensor) -> Tensor:
    """Frame positions ``(..., 2)`` to ``grid_sample`` coordinates (``align_corners=False``): ``2 x / W - 1``.

    Args:
        positions: :math:`(..., 2)` frame positions ``(x, y)``.
        frame_size: ``(H, W)``, or a tensor :math:`(B, 2)` of ``(H, W)`` per sample of ``positions`` ``(B, ..., 2)``
            (cameras of different sizes in one batch).

    Example:
        >>> frame_to_grid(torch.tensor([[0.0, 0.0], [5.0, 2.0]]), (4, 10)).tolist()
        [[-1.0, -1.0], [0.0, 0.0]]
    """
    if positions.ndim < 1 or positions.shape[-1] != 2:
        raise ValueError(f"Invalid shape for positions, expected (..., 2) as (x, y). Got {tuple(positions.shape)}")
    if isinstance(frame_size, Tensor):
        check_shape(frame_size, "frame_size", (positions.shape[0], 2))
        sizes = frame_size.to(positions.dtype).flip(-1)  # (B, 2) as (W, H)
        scale = (2.0 / sizes).reshape(positions.shape[0], *(1,) * (positions.ndim - 2), 2)
        return positions * scale - 1.0
    height, width = check_size(frame_size, "frame_size")
    scale = positions.new_tensor([2.0 / width, 2.0 / height])
    return positions * scale - 1.0


def visibility_mask(
    target_xy: Tensor, level_size: tuple[int, int], frame_size: tuple[int, int], mask: Tensor | None = None
) -> Tensor:
    """Which pixels of a feature map hold at least one of the given positions: ``(B, h, w)`` bool.

    A feature pixel of a level ``(h, w)`` over a frame ``(H, W)`` covers the frame pixels of its footprint (the
    ``H / h`` x ``W / w`` block when the level divides the frame, adaptive-pooling footprints otherwise: pixel ``j``
    covers frame pixels ``floor(j W / w)`` to ``ceil((j + 1) W / w) - 1``). It is visible if any of them holds a
    position. With the range-frame positions of a camera's correspondences this is the set of range feature pixels
    that the camera sees: a warp's output is extrapolated everywhere else.

    Args:
        target_xy: :math:`(B, M, 2)` frame positions, e.g. the range-pixel centres of the correspondences.
        level_size: ``(h, w)`` of the feature map.
        frame_size: ``(H, W)`` of the frame the positions live in.
        mask: :math:`(B, M)` bool, false for positions to ignore (padding). Non-finite positions and positions
            outside ``[0, W) x [0, H)`` are ignored too.

    Example:
        >>> xy = torch.tensor([[[0.5, 0.5], [5.5, 2.5]]])
        >>> visibility_mask(xy, (2, 4), (4, 8)).int().tolist()
        [[[1, 0, 0, 0], [0, 0, 1, 0]]]
    """
    check_shape(target_xy, "target_xy", ("B", "M", 2))
    rows, cols = check_size(level_size, "level_size")
    height, width = check_size(frame_size, "frame_size")
    batch, num, _ = target_xy.shape
    valid = check_mask(mask, "mask", (batch, num), target_xy.device)
    positions = target_xy.detach()
    if positions.dtype in (torch.float16, torch.bfloat16):  # exactly, so that W and H compare unrounded
        positions = positions.float()
    x, y = positions.unbind(-1)
    # NaN fails every comparison, so it is outside too.
    inside = valid & (x >= 0) & (x < width) & (y >= 0) & (y < height)
    # Positions that are not used go to an extra bin past the frame, so one scatter of a constant marks the rest.
    # The linear index is formed in int64: in the positions' dtype it would round (bfloat16, float32 past 2^24
    # pixels) or overflow (float16).
    zero = torch.zeros((), dtype=x.dtype, device=x.device)
    col = torch.where(inside, x, zero).floor().to(torch.int64)
    row = torch.where(inside, y, zero).floor().to(torch.int64)
    cells = torch.where(inside, row * width + col, height * width)
    hit = torch.zeros(batch, height * width + 1, dtype=torch.uint8, device=target_xy.device)
    hit.scatter_(1, cells, 1)
    hit = hit[:, :-1].view(batch, 1, height, width)
    if (rows, cols) == (height, width):
        return hit[:, 0].bool()
    if height % rows == 0 and width % cols == 0:
        blocks = hit.view(batch, rows, height // rows, cols, width // cols)
        return blocks.amax((2, 4)).bool()
    return F.adaptive_max_pool2d(hit.float(), (rows, cols))[:, 0] > 0
