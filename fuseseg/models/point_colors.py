"""Point colours as range-image channels: the input of the ``sqseg_rgb`` baseline.

``docs/paper.md``, section "FuseSeg (RGB branch and fusion)": "SqSeg w/ RGB (the colour of each point's pixel
as 3 extra input channels, zero where the point is not in the image)".

Convention:
    Corner convention of :mod:`fuseseg_geo`: a frame of size (H, W) spans [0, W] x [0, H] and pixel (row r, col c)
    has its centre at (x, y) = (c + 0.5, r + 0.5). So a range position ``(x, y)`` lies in range pixel
    ``(floor(y), floor(x))`` and an image position ``(u, v)`` in image pixel ``(floor(v), floor(u))``: the colour is
    that pixel's, not an interpolation (the point's own pixel, as the paper describes the baseline).
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["point_colors"]


def point_colors(
    image: Tensor,
    corr_range_xy: Tensor,
    corr_image_xy: Tensor,
    corr_mask: Tensor,
    range_size: tuple[int, int],
) -> Tensor:
    """Scatter the colour of each range pixel's point into a range-view image.

    Args:
        image: ``(B, 3, Hi, Wi)`` RGB.
        corr_range_xy: ``(B, M, 2)`` range-frame positions ``(col + 0.5, row + 0.5)``.
        corr_image_xy: ``(B, M, 2)`` image-frame positions (corner convention).
        corr_mask: ``(B, M)`` bool; false entries (padding, points behind the camera) are ignored.
        range_size: ``(H, W)`` of the range image.

    Returns:
        ``(B, 3, H, W)``: the colour of the image pixel each range pixel's point falls into, zero where the
        pixel has no valid correspondence or its position lies outside the image.

    Example:
        >>> img = torch.rand(1, 3, 8, 8)
        >>> out = point_colors(img, torch.tensor([[[0.5, 0.5]]]), torch.tensor([[[2.5, 3.5]]]),
        ...                    torch.tensor([[True]]), (2, 4))
        >>> bool((out[0, :, 0, 0] == img[0, :, 3, 2]).all())
        True
    """
    B, C, Hi, Wi = image.shape
    H, W = range_size
    col = torch.floor(corr_range_xy[..., 0]).long()  # (B, M)
    row = torch.floor(corr_range_xy[..., 1]).long()
    u = torch.floor(corr_image_xy[..., 0]).long()
    v = torch.floor(corr_image_xy[..., 1]).long()
    inside = (u >= 0) & (u < Wi) & (v >= 0) & (v < Hi) & (col >= 0) & (col < W) & (row >= 0) & (row < H)
    valid = corr_mask & inside
    src = (v.clamp(0, Hi - 1) * Wi + u.clamp(0, Wi - 1)).unsqueeze(1).expand(B, C, -1)  # (B, 3, M)
    colours = torch.gather(image.reshape(B, C, Hi * Wi), 2, src) * valid.unsqueeze(1).to(image.dtype)
    # Invalid entries all go to one spare slot past the end, which is dropped: no duplicate write can then
    # overwrite a valid pixel (valid range positions are unique per sample, one per range pixel).
    dst = torch.where(valid, row.clamp(0, H - 1) * W + col.clamp(0, W - 1), torch.full_like(row, H * W))
    canvas = image.new_zeros(B, C, H * W + 1)
    canvas = canvas.scatter(2, dst.unsqueeze(1).expand(B, C, -1), colours)
    return canvas[..., : H * W].reshape(B, C, H, W)
