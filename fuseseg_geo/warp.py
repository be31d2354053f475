"""SplineWarp: sample feature maps of one sensor's frame at the positions a fitted spline gives another's.

Convention:
    Frames use the corner convention of :mod:`fuseseg_geo.calibration`: a frame of size ``(H, W)`` spans
    ``[0, W] x [0, H]``, pixel ``(r, c)`` has its centre at ``(c + 0.5, r + 0.5)``. A feature map of size
    ``(h, w)`` covers its whole frame, so its pixel ``(i, j)`` sits at ``((j + 0.5) W / w, (i + 0.5) H / h)``.
    :func:`frame_to_grid` is the one place that converts frame positions to ``grid_sample``'s normalised
    coordinates (``align_corners=False``).

FuseSeg (FACTS "The feature warp"): the target frame is the range image, the source the camera image; the spline
maps range-frame positions to image positions and is fitted once per batch on farthest-point-sampled control
points, then serves every fused layer. The same module warps range features into the image (swap the roles).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fuseseg_geo._checks import check_floating, check_mask, check_same_device, check_shape
from fuseseg_geo.sampling import farthest_point_sampling
from fuseseg_geo.spline import PolyharmonicSpline

__all__ = ["SplineWarp", "feature_pixel_centres", "frame_to_grid"]


def _size(value: tuple[int, int], name: str) -> tuple[int, int]:
    if len(value) != 2 or any(not isinstance(v, int) or isinstance(v, bool) or v <= 0 for v in value):
        raise ValueError(f"{name} must be (H, W) with positive ints, got {value!r}")
    return int(value[0]), int(value[1])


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
    h, w = _size(feature_size, "feature_size")
    height, width = _size(frame_size, "frame_size")
    ys = (torch.arange(h, device=device, dtype=dtype) + 0.5) * (height / h)
    xs = (torch.arange(w, device=device, dtype=dtype) + 0.5) * (width / w)
    grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([grid_x, grid_y], -1).reshape(-1, 2)


def frame_to_grid(positions: Tensor, frame_size: tuple[int, int]) -> Tensor:
    """Frame positions ``(..., 2)`` to ``grid_sample`` coordinates (``align_corners=False``): ``2 x / W - 1``."""
    height, width = _size(frame_size, "frame_size")
    scale = positions.new_tensor([2.0 / width, 2.0 / height])
    return positions * scale - 1.0


class SplineWarp(nn.Module):
    """Warp feature maps between two sensors' frames with a polyharmonic spline fitted to correspondences.

    Args:
        num_control_points: control points per sample, chosen by farthest point sampling on the target
            coordinates (FuseSeg: 48).
        order: spline order (1: ``phi(r) = r`` as the paper; 2: thin-plate spline).
        regularization: spline smoothing, 0 interpolates the control points exactly.

    Example:
        >>> warp = SplineWarp(num_control_points=4)
        >>> target = torch.tensor([[[0.0, 0.0], [8.0, 0.0], [0.0, 8.0], [8.0, 8.0], [4.0, 4.0]]])
        >>> field = warp.fit(target, 2 * target)  # the source frame is the target frame scaled by 2
        >>> warp.positions(field, torch.tensor([[[2.0, 6.0]]])).round(decimals=3).tolist()
        [[[4.0, 12.0]]]
        >>> features = torch.rand(1, 3, 16, 16)
        >>> warp(features, field, (8, 8), (8, 8), (16, 16)).shape
        torch.Size([1, 3, 8, 8])
    """

    def __init__(self, num_control_points: int = 48, order: int = 1, regularization: float = 0.0) -> None:
        super().__init__()
        if not isinstance(num_control_points, int) or num_control_points < 1:
            raise ValueError(f"num_control_points must be a positive int, got {num_control_points!r}")
        if not isinstance(order, int) or order < 1:
            raise ValueError(f"order must be an int >= 1, got {order!r}")
        if not float(regularization) >= 0.0:
            raise ValueError(f"regularization must be >= 0, got {regularization!r}")
        self.num_control_points = num_control_points
        self.order = order
        self.regularization = float(regularization)

    def extra_repr(self) -> str:
        return f"num_control_points={self.num_control_points}, order={self.order}, regularization={self.regularization}"

    def select_control_points(self, target_xy: Tensor, mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Indices ``(B, K)`` of the control points and their validity ``(B, K)``."""
        batch, num, _ = target_xy.shape
        valid = check_mask(mask, "mask", (batch, num), target_xy.device)
        index = farthest_point_sampling(target_xy, self.num_control_points, valid)
        slot = torch.arange(self.num_control_points, device=target_xy.device)
        return index, slot[None] < valid.sum(1, keepdim=True)

    def fit(self, target_xy: Tensor, source_xy: Tensor, mask: Tensor | None = None) -> PolyharmonicSpline:
        """Fit the target-frame -> source-frame spline on FPS control points, once per batch.

        Args:
            target_xy: ``(B, M, 2)`` correspondence positions in the target frame (FuseSeg: range pixels).
            source_xy: ``(B, M, 2)`` their positions in the source frame (FuseSeg: image positions).
            mask: ``(B, M)`` bool, false for padding / correspondences to ignore.

        Returns:
            the fitted spline (the "field"). A sample with fewer than 3 usable (non-collinear) control points gets
            ``field.valid == False``: the module returns zero features for it.
        """
        check_shape(target_xy, "target_xy", ("B", "M", 2))
        check_shape(source_xy, "source_xy", tuple(target_xy.shape))
        check_floating(target_xy, "target_xy")
        if source_xy.dtype != target_xy.dtype:
            raise TypeError(f"source_xy must have the dtype of target_xy ({target_xy.dtype}), got {source_xy.dtype}")
        check_same_device({"target_xy": target_xy, "source_xy": source_xy})
        if target_xy.shape[1] == 0:  # no correspondences at all: one masked dummy, so the field is invalid
            target_xy = target_xy.new_zeros(target_xy.shape[0], 1, 2)
            source_xy = source_xy.new_zeros(source_xy.shape[0], 1, 2)
            mask = torch.zeros(target_xy.shape[0], 1, dtype=torch.bool, device=target_xy.device)
        index, slot_valid = self.select_control_points(target_xy, mask)
        gather = index[..., None].expand(-1, -1, 2)
        return PolyharmonicSpline.fit(
            torch.gather(target_xy, 1, gather),
            torch.gather(source_xy, 1, gather),
            order=self.order,
            regularization=self.regularization,
            mask=slot_valid,
        )

    def positions(self, field: PolyharmonicSpline, query_xy: Tensor) -> Tensor:
        """Source-frame positions ``(B, Q, 2)`` that the fitted warp assigns to target-frame points ``(B, Q, 2)``."""
        return field(query_xy)

    def forward(
        self,
        source: Tensor,
        field: PolyharmonicSpline,
        target_size: tuple[int, int],
        target_frame_size: tuple[int, int],
        source_frame_size: tuple[int, int],
    ) -> Tensor:
        """Sample ``source`` features at every pixel of a target feature map.

        Args:
            source: ``(B, C, h, w)`` features covering the source frame.
            field: the spline from :meth:`fit` (or rebuilt from its tensors, e.g. in an exported graph).
            target_size: ``(H', W')`` of the target feature map to produce.
            target_frame_size: ``(H_t, W_t)`` of the target frame (FuseSeg: the range image, ``(64, 512)``).
            source_frame_size: ``(H_s, W_s)`` of the source frame (FuseSeg: the camera image, ``(375, 1242)``).

        Returns:
            ``(B, C, H', W')``: bilinear samples (clamped to the border within the frame's half-pixel rim); zero
            where the position falls outside the source frame and for samples whose field is not valid.
        """
        check_shape(source, "source", (field.centers.shape[0], None, None, None))
        check_floating(source, "source")
        height, width = _size(target_size, "target_size")
        batch = source.shape[0]
        queries = feature_pixel_centres(target_size, target_frame_size, source.device, field.weights.dtype)
        positions = field(queries.expand(batch, -1, -1))  # (B, H' W', 2) in the source frame
        src_h, src_w = _size(source_frame_size, "source_frame_size")
        inside = (
            (positions[..., 0] >= 0)
            & (positions[..., 0] < src_w)
            & (positions[..., 1] >= 0)
            & (positions[..., 1] < src_h)
        )
        inside = inside & field.valid[:, None]
        grid = frame_to_grid(positions, source_frame_size).to(source.dtype).reshape(batch, height, width, 2)
        # "border" keeps the half-pixel rim of the frame at full strength; outside the frame the mask gives zeros.
        sampled = F.grid_sample(source, grid, mode="bilinear", padding_mode="border", align_corners=False)
        return sampled * inside.reshape(batch, 1, height, width).to(sampled.dtype)
