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
    return _discontinuities(range_xy, range_m, _check(range_xy, range_m, mask, jump_m), float(jump_m))


def _discontinuities(range_xy: Tensor, range_m: Tensor, valid: Tensor, jump_m: float) -> tuple[Tensor, Tensor]:
    """:func:`depth_discontinuities` on checked input."""
    batch, num, _ = range_xy.shape
    device = range_xy.device
    partner = torch.full((batch, num), -1, dtype=torch.int64, device=device)
    edge = torch.zeros(batch, num, dtype=torch.bool, device=device)
    if num == 0 or not bool(valid.any()):
        return partner, edge
    # Masks and multiplications instead of torch.where with scalars: the latter is 5x slower on CPU here, and this
    # runs once per batch inside SplineWarp.fit.
    with torch.no_grad():
        cell = torch.where(valid[..., None], range_xy.detach().floor(), 0.0)  # masked entries may be NaN
        # The grid spans [min(0, lowest cell), highest cell] (shared by the batch), so any frame works.
        low_col = min(0, int(cell[..., 0].min()))
        low_row = min(0, int(cell[..., 1].min()))
        col = (cell[..., 0] - low_col).to(torch.int64)
        row = (cell[..., 1] - low_row).to(torch.int64)
        height, width = int(row.max()) + 1, int(col.max()) + 1
        index = torch.arange(num, device=device).expand(batch, -1)
        linear = row * width + col
        # Lowest valid index per pixel: scatter-min over indices (masked points write num, "no point").
        grid = torch.full((batch, height * width), num, dtype=torch.int64, device=device)
        grid.scatter_reduce_(1, linear, torch.where(valid, index, num), "amin")
        owner = valid & (grid.gather(1, linear) == index)
        # The neighbour test runs on the dense grid: one range difference per horizontal and vertical pair of cells,
        # read in both directions, instead of per-point gathers.
        filled = grid < num
        ranges = torch.nan_to_num(range_m.detach()).gather(1, grid.clamp_max(num - 1)) * filled
        filled, ranges = filled.reshape(batch, height, width), ranges.reshape(batch, height, width)
        across = (ranges[:, :, 1:] - ranges[:, :, :-1]) * (filled[:, :, 1:] & filled[:, :, :-1])  # right - left
        down = (ranges[:, 1:] - ranges[:, :-1]) * (filled[:, 1:] & filled[:, :-1])  # lower - upper
        jumps = ranges.new_zeros(len(_NEIGHBOURS), batch, height, width)  # > 0: that neighbour is farther
        jumps[0, :, :, :-1] = across
        jumps[1, :, :, 1:] = -across
        jumps[2, :, :-1] = down
        jumps[3, :, 1:] = -down
        # Elementwise maxima over the four directions (a max over the stacked dim is 8x slower on CPU); the
        # direction is only resolved at the few near-side cells.
        best = torch.maximum(torch.maximum(jumps[0], jumps[1]), torch.maximum(jumps[2], jumps[3])).reshape(-1)
        least = torch.minimum(torch.minimum(jumps[0], jumps[1]), torch.minimum(jumps[2], jumps[3])).reshape(-1)
        near_cells = torch.nonzero(best > jump_m)[:, 0]  # flat (B * H * W) indices
        direction = jumps.reshape(len(_NEIGHBOURS), -1)[:, near_cells].argmax(0)  # first of equal jumps wins
        offset = torch.tensor([drow * width + dcol for drow, dcol in _NEIGHBOURS], device=device)
        partner_grid = torch.full((batch * height * width,), -1, dtype=torch.int64, device=device)
        partner_grid[near_cells] = grid.reshape(-1)[near_cells + offset[direction]]
        partner_grid = partner_grid.reshape(batch, -1)
        edge_grid = ((best > jump_m) | (least < -jump_m)).reshape(batch, -1)
        partner = (partner_grid.gather(1, linear) + 1) * owner - 1
        edge = owner & edge_grid.gather(1, linear)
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
    partner, _ = _discontinuities(range_xy, range_m, valid, float(jump_m))
    near = partner >= 0
    if num_pairs == 0 or not bool(near.any()):
        return farthest_point_sampling(range_xy, k, valid)

    small: Tensor | None = None
    if bool((valid.sum(1) < k).any()):  # every valid point is taken, then repeats: FPS's order and repeat rule
        small = valid.sum(1, keepdim=True) < k
        plain = farthest_point_sampling(range_xy, k, valid)
    cover, min_dist = _farthest_point_sampling(range_xy, num_cover, valid)  # min_dist: -1 taken or masked
    pairs = _pairs(range_xy, valid, partner, near, min_dist, num_pairs)
    index = torch.cat([cover, pairs], 1)
    return torch.where(small, plain, index) if small is not None else index


def _pairs(range_xy: Tensor, valid: Tensor, partner: Tensor, near: Tensor, min_dist: Tensor, num_pairs: int) -> Tensor:
    """Step 3 of the module docstring: ``(B, 2 num_pairs)`` picks ``near, far, near, far, ...``.

    FPS over the near-side points runs on their ``(B, C)`` subset (C = the most near-side points of a sample), about
    ten times fewer than all points; slots it cannot fill (no near-side point left, or a far side taken before)
    are filled afterwards by plain FPS over all points, in slot order. ``min_dist`` is the FPS state after the
    coverage picks; it is updated in place.
    """
    batch, num = near.shape
    device = near.device
    columns = [c.contiguous() for c in torch.where(valid[..., None], range_xy.detach(), 0.0).unbind(-1)]
    batch_index = torch.arange(batch, device=device)
    count = near.sum(1)
    width = int(count.max())
    # Candidates in index order, padded: a stable sort puts each sample's near-side points first.
    candidates = torch.sort((~near).to(torch.int8), dim=1, stable=True).indices[:, :width]  # (B, C)
    real = torch.arange(width, device=device)[None] < count[:, None]
    cand_dist = torch.where(real, min_dist.gather(1, candidates), -1.0)  # -1: padding or taken
    cand_columns = [column.gather(1, candidates) for column in columns]
    slot_of = torch.full((batch, num), -1, dtype=torch.int64, device=device)  # point -> its candidate slot
    slot_of.scatter_(1, candidates, torch.where(real, torch.arange(width, device=device)[None], -1))
    taken = min_dist < 0  # coverage picks and masked points

    def take(pick: Tensor, ok: Tensor) -> None:  # FPS update of the candidates' distances with picks (B,)
        dist = sum((c - column[batch_index, pick, None]).square() for c, column in zip(cand_columns, columns))
        torch.where(ok[:, None], torch.minimum(cand_dist, dist), cand_dist, out=cand_dist)
        slot = slot_of[batch_index, pick]
        cand_dist[batch_index, slot.clamp_min(0)] = torch.where(
            ok & (slot >= 0), -1.0, cand_dist[batch_index, slot.clamp_min(0)]
        )
        taken[batch_index, pick] |= ok

    out = torch.full((batch, 2 * num_pairs), -1, dtype=torch.int64, device=device)
    for step in range(num_pairs):
        best, slot = cand_dist.max(1)
        has_near = best >= 0
        first = candidates.gather(1, slot[:, None])[:, 0]
        take(first, has_near)
        far_side = partner.gather(1, first[:, None])[:, 0].clamp_min(0)
        # A far side taken before (by coverage or another pair) would be a wasted duplicate: FPS fills that slot.
        fresh = has_near & ~taken.gather(1, far_side[:, None])[:, 0]
        take(far_side, fresh)
        out[:, 2 * step] = torch.where(has_near, first, -1)
        out[:, 2 * step + 1] = torch.where(fresh, far_side, -1)

    missing = out < 0
    if bool(missing.any()):
        for column in range(out.shape[1]):  # the full FPS state learns every pair pick
            pick, ok = out[:, column].clamp_min(0), out[:, column] >= 0
            dist = sum((column_ - column_[batch_index, pick, None]).square() for column_ in columns)
            torch.where(ok[:, None], torch.minimum(min_dist, dist), min_dist, out=min_dist)
            min_dist[batch_index, pick] = torch.where(ok, -1.0, min_dist[batch_index, pick])
        rank = missing.cumsum(1) - 1
        for step in range(int(missing.sum(1).max())):
            pick = min_dist.argmax(1)
            needs = missing.sum(1) > step
            dist = sum((column_ - column_[batch_index, pick, None]).square() for column_ in columns)
            torch.where(needs[:, None], torch.minimum(min_dist, dist), min_dist, out=min_dist)
            min_dist[batch_index, pick] = torch.where(needs, -1.0, min_dist[batch_index, pick])
            out = torch.where(missing & (rank == step), pick[:, None], out)
    return out
