"""Edge-aware control points: farthest point sampling plus point pairs straddling depth discontinuities.

FuseSeg's future work names control-point sampling "focusing on depth discontinuities": there the range-to-image
mapping jumps by the camera-LiDAR parallax (several pixels at a few metres), which a smooth spline on
farthest-point-sampled control points cannot follow. The rule here:

1. Discontinuities: points are binned to the range-image pixel ``floor(range_xy)``. A point is on the *near side*
   of a discontinuity when one of its 4-neighbour pixels holds a valid point more than ``jump_m`` farther away;
   its *partner* is the farthest such neighbour (the far side).
2. Coverage: the first ``k - 2 * floor(edge_fraction * k / 2)`` picks are plain farthest point sampling
   (:func:`~fuseseg_geo.sampling.farthest_point_sampling`, same start and tie rules), so the range image is
   covered as before.
3. Edges: the remaining picks come in pairs. Farthest point sampling continues over the near-side points only
   (distances to every pick so far), and each near-side pick brings its partner: both sides of the jump.
   When a sample runs out of near-side points, its remaining slots go back to plain farthest point sampling.

Measured on the bundled KITTI frames (``experiments/warp_cross_validation.md``), this does not help the spline
itself: one global spline cannot jump between two control points one range pixel apart, and the coverage slots
given away cost more than the edge pairs gain. It is kept as the sampler the issue asks to measure.

Degenerate cases follow :func:`~fuseseg_geo.sampling.farthest_point_sampling`: without discontinuities the result
equals it exactly; a sample with fewer than ``k`` valid points returns all of them first (the first
``min(k, mask.sum(1))`` slots are distinct) and repeats its first pick; a sample without valid points returns 0s.
"""

from __future__ import annotations

import torch
from torch import Tensor

from fuseseg_geo._checks import check_finite, check_floating, check_mask, check_same_device, check_shape
from fuseseg_geo.sampling import _farthest_point_sampling, farthest_point_sampling

__all__ = ["depth_discontinuities", "edge_aware_sampling"]

_NEIGHBOURS = ((0, 1), (0, -1), (1, 0), (-1, 0))  # (drow, dcol): the 4-neighbourhood


def _check(range_xy: Tensor, range_m: Tensor, mask: Tensor | None, jump_m: float) -> Tensor:
    check_shape(range_xy, "range_xy", ("B", "M", 2))
    check_floating(range_xy, "range_xy")
    check_shape(range_m, "range_m", tuple(range_xy.shape[:2]))
    check_floating(range_m, "range_m")
    check_same_device({"range_xy": range_xy, "range_m": range_m})
    if not float(jump_m) > 0.0:
        raise ValueError(f"jump_m must be > 0, got {jump_m!r}")
    valid = check_mask(mask, "mask", tuple(range_xy.shape[:2]), range_xy.device)
    check_finite(range_xy, "range_xy", valid)
    check_finite(range_m, "range_m", valid)
    return valid


def depth_discontinuities(
    range_xy: Tensor, range_m: Tensor, mask: Tensor | None = None, jump_m: float = 1.0
) -> tuple[Tensor, Tensor]:
    """Points next to a depth discontinuity in the range image, and the far-side partner of each near-side point.

    Args:
        range_xy: :math:`(B, M, 2)` range-frame positions (corner convention: pixel ``(floor(y), floor(x))``).
        range_m: :math:`(B, M)` LiDAR ranges.
        mask: :math:`(B, M)` bool, false for points to ignore.
        jump_m: the smallest range difference between 4-neighbour pixels that counts as a discontinuity.

    Returns:
        ``partner`` :math:`(B, M)` int64, for a near-side point the index of its farthest 4-neighbour beyond the
        jump, -1 elsewhere; ``edge`` :math:`(B, M)` bool, true for points on either side of a discontinuity.
        Of several valid points in one pixel only the lowest index takes part (the others get -1 / false).

    Example:
        >>> xy = torch.tensor([[[0.5, 0.5], [1.5, 0.5], [2.5, 0.5]]])
        >>> partner, edge = depth_discontinuities(xy, torch.tensor([[5.0, 5.2, 9.0]]))
        >>> partner.tolist(), edge.tolist()
        ([[-1, 2, -1]], [[False, True, True]])
    """
    valid = _check(range_xy, range_m, mask, jump_m)
    batch, num, _ = range_xy.shape
    device = range_xy.device
    partner = torch.full((batch, num), -1, dtype=torch.int64, device=device)
    edge = torch.zeros(batch, num, dtype=torch.bool, device=device)
    if num == 0 or not bool(valid.any()):
        return partner, edge
    with torch.no_grad():
        cell = range_xy.detach().floor()
        zero = torch.zeros((), dtype=cell.dtype, device=device)
        cell = torch.where(valid[..., None], cell, zero)
        # The grid spans the valid points' bounding box (shared by the batch), so any frame size works.
        low = torch.where(valid[..., None], cell, torch.full((), float("inf"), dtype=cell.dtype, device=device))
        low = low.amin((0, 1))
        col = (cell[..., 0] - low[0]).clamp_min(0).to(torch.int64)
        row = (cell[..., 1] - low[1]).clamp_min(0).to(torch.int64)
        height = int(torch.where(valid, row, 0).max()) + 1
        width = int(torch.where(valid, col, 0).max()) + 1
        index = torch.arange(num, device=device).expand(batch, -1)
        # Lowest valid index per pixel: scatter-min over indices (masked points write num, "no point").
        grid = torch.full((batch, height * width), num, dtype=torch.int64, device=device)
        grid.scatter_reduce_(1, row * width + col, torch.where(valid, index, num), "amin")
        owner = valid & (grid.gather(1, row * width + col) == index)
        ranges = range_m.detach()
        best = torch.zeros(batch, num, dtype=ranges.dtype, device=device)
        for drow, dcol in _NEIGHBOURS:
            nrow, ncol = row + drow, col + dcol
            inside = owner & (nrow >= 0) & (nrow < height) & (ncol >= 0) & (ncol < width)
            linear = torch.where(inside, nrow * width + ncol, 0)
            other = torch.where(inside, grid.gather(1, linear), num)
            inside = inside & (other < num)
            other = other.clamp_max(num - 1)
            jump = torch.where(inside, ranges.gather(1, other) - ranges, zero.to(ranges.dtype))
            farther = inside & (jump > jump_m) & (jump > best)
            partner = torch.where(farther, other, partner)
            best = torch.where(farther, jump, best)
            edge |= inside & (jump.abs() > jump_m)
    return partner, edge


def edge_aware_sampling(
    range_xy: Tensor,
    k: int,
    range_m: Tensor,
    mask: Tensor | None = None,
    edge_fraction: float = 0.25,
    jump_m: float = 1.0,
) -> Tensor:
    """Control points that cover the range image like FPS and straddle its depth discontinuities (module doc).

    Args:
        range_xy: :math:`(B, M, 2)` range-frame positions of the candidates (the correspondences).
        k: number of points to take, ``k >= 1``.
        range_m: :math:`(B, M)` their LiDAR ranges.
        mask: :math:`(B, M)` bool, true for points that may be taken.
        edge_fraction: share of ``k`` given to discontinuity pairs, in ``[0, 1]``; 0 is plain FPS.
        jump_m: range difference between 4-neighbour pixels that counts as a discontinuity (metres).

    Returns:
        :math:`(B, k)` int64 indices into ``M``: the coverage picks first, then the pairs (near, far).

    Example:
        >>> xy = torch.tensor([[[0.5, 0.5], [1.5, 0.5], [2.5, 0.5], [5.5, 0.5], [9.5, 0.5]]])
        >>> rng = torch.tensor([[5.0, 5.0, 20.0, 20.0, 20.0]])  # a jump between points 1 and 2
        >>> edge_aware_sampling(xy, 4, rng, edge_fraction=0.5).tolist()  # FPS takes 0, 4; the pair is (1, 2)
        [[0, 4, 1, 2]]
        >>> farthest_point_sampling(xy, 4).tolist()
        [[0, 4, 3, 2]]
    """
    if not isinstance(k, int) or isinstance(k, bool) or k < 1:
        raise ValueError(f"k must be a positive int, got {k!r}")
    if not 0.0 <= float(edge_fraction) <= 1.0:
        raise ValueError(f"edge_fraction must lie in [0, 1], got {edge_fraction!r}")
    valid = _check(range_xy, range_m, mask, jump_m)
    batch, num, _ = range_xy.shape
    device = range_xy.device
    num_pairs = int(edge_fraction * k) // 2
    num_cover = k - 2 * num_pairs
    if num == 0:
        return torch.zeros(batch, k, dtype=torch.int64, device=device)
    partner, _ = depth_discontinuities(range_xy, range_m, valid, jump_m)
    near = partner >= 0
    if num_pairs == 0 or not bool(near.any()):
        return farthest_point_sampling(range_xy, k, valid)

    small: Tensor | None = None
    if bool((valid.sum(1) < k).any()):  # every valid point is taken, then repeats: FPS's order and repeat rule
        small = valid.sum(1, keepdim=True) < k
        plain = farthest_point_sampling(range_xy, k, valid)
    cover, min_dist = _farthest_point_sampling(range_xy, num_cover, valid)  # min_dist: -1 taken or masked
    columns = [c.contiguous() for c in torch.where(valid[..., None], range_xy.detach(), 0.0).unbind(-1)]
    batch_index = torch.arange(batch, device=device)

    def take(pick: Tensor) -> None:  # one FPS update of min_dist with the picks (B,)
        dist = sum((column - column[batch_index, pick, None]).square() for column in columns)
        torch.minimum(min_dist, dist, out=min_dist)
        min_dist[batch_index, pick] = -1.0

    picks = [cover]
    for _ in range(num_pairs):
        best_near, near_pick = torch.where(near, min_dist, -1.0).max(1)
        has_near = best_near >= 0  # a sample out of near-side points takes plain FPS picks instead
        first = torch.where(has_near, near_pick, min_dist.argmax(1))
        take(first)
        far_side = partner.gather(1, first[:, None])[:, 0].clamp_min(0)
        # A far side taken before (by coverage or another pair) would be a wasted duplicate: FPS picks instead.
        fresh = has_near & (min_dist.gather(1, far_side[:, None])[:, 0] >= 0)
        second = torch.where(fresh, far_side, min_dist.argmax(1))
        take(second)
        near[batch_index, first] = False
        picks.append(torch.stack([first, second], 1))
    index = torch.cat(picks, 1)
    return torch.where(small, plain, index) if small is not None else index
