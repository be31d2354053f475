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
   (distances to every pick so far), and each near-side pick brings its partner: both sides of the jump. A
   near-side point whose partner is already picked (by the coverage or an earlier pair) is skipped. When a sample
   runs out of near-side points, its remaining slots go back to plain farthest point sampling.

Measured on the bundled KITTI frames (``experiments/warp_cross_validation.md``), this does not help the spline
itself: one global spline cannot jump between two control points one range pixel apart, and the coverage slots
given away cost more than the edge pairs gain. It is kept so that the comparison can be measured and rerun.

Degenerate cases follow :func:`~fuseseg_geo.sampling.farthest_point_sampling`: without discontinuities the result
equals it exactly; a sample with fewer than ``k`` valid points returns all of them first (the first
``min(k, mask.sum(1))`` slots are distinct) and repeats its first pick; a sample without valid points returns 0s.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from fuseseg_geo._checks import check_finite, check_floating, check_mask, check_same_device, check_shape
from fuseseg_geo.sampling import (  # farthest_point_sampling: the docstring example compares with it
    _checked_farthest_point_sampling,
    _farthest_point_sampling,
    farthest_point_sampling,  # noqa: F401
)

__all__ = ["depth_discontinuities", "edge_aware_sampling"]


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
    near = _near_side(range_xy, range_m, valid, float(jump_m), with_edge=True)
    partner = torch.full(range_m.shape, -1, dtype=torch.int64, device=range_m.device)
    partner.view(-1).index_copy_(0, near.flat, near.partner)
    assert near.edge is not None
    return partner, near.edge


class _NearSide(NamedTuple):
    """The near-side points of a batch, row-major (sample, then index), and optionally every point's edge flag."""

    sample: Tensor  # (P,) sample of each near-side point
    flat: Tensor  # (P,) its index into the flattened (B * M) points
    partner: Tensor  # (P,) the index into M of its far-side partner
    edge: Tensor | None  # (B, M) bool, when asked for


# Directions in the order the partner rule prefers on equal jumps, (drow, dcol).
_OFFSETS = ((0, 1), (0, -1), (1, 0), (-1, 0))


def _neighbour_max(grid: Tensor, width: int) -> Tensor:
    """Largest 4-neighbour of each interior cell of a flattened ``(B, H * width)`` grid with a one-cell rim.

    Contiguous shifted slices of the flat grid and maxima in place: half the time of 2-D slices copied into a padded
    grid. The first and last rows are left uninitialised and the rim cells get wrapped-around values; nothing reads
    either.
    """
    stop = grid.shape[1] - width
    out = torch.empty_like(grid)
    rows = out[:, width:stop]
    torch.maximum(grid[:, width - 1 : stop - 1], grid[:, width + 1 : stop + 1], out=rows)
    torch.maximum(rows, grid[:, : stop - width], out=rows)
    torch.maximum(rows, grid[:, 2 * width :], out=rows)
    return out


def _near_side(range_xy: Tensor, range_m: Tensor, valid: Tensor, jump_m: float, with_edge: bool = False) -> _NearSide:
    """:func:`depth_discontinuities` on checked input, in the compact form the sampler uses.

    The points are binned into a dense grid with a one-cell rim (so every cell has four neighbour cells) holding, per
    cell, the lowest valid index (its *owner*) and the owner's range, -inf where empty. A point's largest jump is then
    the largest neighbour range minus its own (the rounding of a difference is monotonic, so this equals the largest
    of the four differences); only the few near-side points resolve which neighbour that is.
    """
    # Row-major layouts: the flat views below would fail on strided input (elementwise results keep its layout).
    range_xy, range_m, valid = range_xy.contiguous(), range_m.contiguous(), valid.contiguous()
    batch, num, _ = range_xy.shape
    device = range_xy.device
    empty = range_xy.new_zeros(0, dtype=torch.int64)
    all_valid = bool(valid.all())
    if num == 0 or not (all_valid or bool(valid.any())):
        edge = torch.zeros(batch, num, dtype=torch.bool, device=device) if with_edge else None
        return _NearSide(empty, empty, empty, edge)
    with torch.no_grad():
        cell = range_xy.detach().floor()
        index = torch.arange(num, device=device).expand(batch, -1)
        if not all_valid:
            cell = torch.where(valid[..., None], cell, 0.0)  # masked entries may be NaN
            index = torch.where(valid, index, num)  # and write "no point" into the grid
        x, y = cell[..., 0], cell[..., 1]
        # Per-column reductions: over (B, M, 2) with dims (0, 1) they are 5x slower on CPU.
        (low_x, high_x), (low_y, high_y) = (torch.aminmax(c) for c in (x, y))
        # The grid spans [min(0, lowest cell), highest cell] plus the rim (shared by the batch), so any frame works.
        low_col, low_row = min(0, int(low_x)), min(0, int(low_y))
        height, width = int(high_y) - low_row + 3, int(high_x) - low_col + 3
        # Linear index with the rim, in floating point (whole numbers are exact below 2^24 in float32): one conversion.
        if cell.dtype != torch.float64 and (cell.dtype != torch.float32 or height * width >= 2**24):
            x, y = x.double(), y.double()
        linear = torch.add(x, y, alpha=width).add_((1 - low_row) * width + 1 - low_col).to(torch.int64)
        grid = torch.full((batch, height * width), num, dtype=torch.int64, device=device)
        grid.scatter_reduce_(1, linear, index, "amin")
        # Every valid point owns its cell unless two share one. Correspondences usually come row-major from the range
        # image: strictly increasing cells prove it at half the cost of counting the filled cells.
        distinct = bool((linear[:, 1:] > linear[:, :-1]).all()) or torch.equal((grid < num).sum(1), valid.sum(1))
        owner = valid if distinct else valid & (grid.gather(1, linear) == index)
        # The owners' ranges; the appended -inf is what the empty cells (owner index num) read.
        ranges = torch.cat([range_m.detach(), range_m.new_full((batch, 1), float("-inf"))], 1).gather(1, grid)
        own = range_m.detach()
        near = owner & (_neighbour_max(ranges, width).gather(1, linear) - own > jump_m)
        edge = None
        if with_edge:  # the far side: a neighbour nearer by more than jump_m (-inf for the empty cells again)
            negated = torch.nan_to_num(-ranges, posinf=float("-inf"))
            edge = near | (owner & (_neighbour_max(negated, width).gather(1, linear) + own > jump_m))
        flat = torch.nonzero(near.view(-1))[:, 0]
        sample = flat.div(num, rounding_mode="floor")
        # Flat (B * cells) positions of the near-side cells and their four neighbours.
        offsets = torch.tensor([drow * width + dcol for drow, dcol in _OFFSETS], device=device)
        cells = (linear.view(-1).index_select(0, flat) + sample * (height * width))[:, None] + offsets
        # The jumps themselves at the near-side points: max(dim) returns the first of equal ones, as the rule says.
        jumps = (
            ranges.view(-1).index_select(0, cells.view(-1)).view(-1, 4) - own.view(-1).index_select(0, flat)[:, None]
        )
        partner = grid.view(-1).index_select(0, cells.gather(1, jumps.max(1, keepdim=True).indices)[:, 0])
    return _NearSide(sample, flat, partner, edge)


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
    return _edge_aware_sampling(range_xy, k, range_m, valid, float(edge_fraction), float(jump_m))


def _edge_aware_sampling(
    range_xy: Tensor, k: int, range_m: Tensor, valid: Tensor, edge_fraction: float, jump_m: float
) -> Tensor:
    """:func:`edge_aware_sampling` on checked input (:meth:`~fuseseg_geo.SplineWarp.fit` checks its own)."""
    batch, num, _ = range_xy.shape
    device = range_xy.device
    num_pairs = int(edge_fraction * k) // 2
    num_cover = k - 2 * num_pairs
    if num == 0:
        return torch.zeros(batch, k, dtype=torch.int64, device=device)
    near = _near_side(range_xy, range_m, valid, jump_m) if num_pairs else None
    if near is None or near.flat.numel() == 0:
        return _checked_farthest_point_sampling(range_xy, k, valid)

    small: Tensor | None = None
    if bool((valid.sum(1) < k).any()):  # every valid point is taken, then repeats: FPS's order and repeat rule
        small = valid.sum(1, keepdim=True) < k
        plain = _checked_farthest_point_sampling(range_xy, k, valid)
    cover, min_dist = _farthest_point_sampling(range_xy, num_cover, valid)  # min_dist: -1 taken or masked
    pairs = _pairs(range_xy, valid, near, min_dist, num_pairs)
    index = torch.cat([cover, pairs], 1)
    return torch.where(small, plain, index) if small is not None else index


def _pairs(range_xy: Tensor, valid: Tensor, near: _NearSide, min_dist: Tensor, num_pairs: int) -> Tensor:
    """Step 3 of the module docstring: ``(B, 2 num_pairs)`` picks ``near, far, near, far, ...``.

    FPS over the near-side points runs on their ``(B, C)`` subset (C = the most near-side points of a sample, about
    ten times fewer than all points), one step per pair: the near-side pick and its partner update the distances
    together. Per candidate slot, one float table holds the coordinates of the candidate and of its partner and one
    int table their indices, the partner's slot and whether it was taken before the pairs, so a step reads its pick
    with two gathers. Column C is a trash slot (distance -1) that absent slots write to. Slots it cannot fill (no
    near-side point left, or a far side taken before) are filled afterwards by plain FPS over all points, in slot
    order. ``min_dist`` is the FPS state after the coverage picks; it is updated in place.
    """
    batch, num = min_dist.shape
    device, dtype = min_dist.device, min_dist.dtype
    count = torch.bincount(near.sample, minlength=batch)
    width = int(count.max())
    # Flat indices and index_select / index_copy_ throughout: 2-D advanced indexing costs several times more on CPU.
    # The list is row-major, so a point's slot is its rank after its sample's start.
    slot = torch.arange(near.flat.shape[0], device=device) - (count.cumsum(0) - count).index_select(0, near.sample)
    row = near.sample * (width + 1) + slot  # the slot's entry in the flattened (B, C + 1) tables
    far = near.sample * num + near.partner
    slot_of = torch.full((batch * num,), width, dtype=torch.int64, device=device)  # point -> its slot, or the trash
    slot_of.index_copy_(0, near.flat, slot)
    pair = torch.stack([near.flat, far], 1).view(-1)  # near, far, near, far, ... flat indices
    dist = min_dist.view(-1).index_select(0, pair).view(-1, 2)
    coords = torch.zeros(batch * (width + 1), 4, dtype=dtype, device=device)  # candidate x, y, partner x, y
    coords.index_copy_(0, row, range_xy.detach().to(dtype).reshape(-1, 2).index_select(0, pair).view(-1, 4))
    ids = torch.zeros(batch * (width + 1), 4, dtype=torch.int64, device=device)  # candidate, partner, slot, taken
    # taken: the partner is a coverage pick (partners are valid, so -1 means taken)
    taken = (dist[:, 1] < 0).long()
    ids.index_copy_(
        0, row, torch.stack([near.flat - near.sample * num, near.partner, slot_of.index_select(0, far), taken], -1)
    )
    cand_dist = torch.full((batch * (width + 1),), -1.0, dtype=dtype, device=device)  # -1: padding, trash or taken
    cand_dist.index_copy_(0, row, dist[:, 0])
    coords, ids, cand_dist = coords.view(batch, -1, 4), ids.view(batch, -1, 4), cand_dist.view(batch, -1)
    cand_x, cand_y = (c[:, None] for c in coords[..., :2].unbind(-1))  # (B, 1, C + 1)
    trash = torch.full((batch, 2), width, dtype=torch.int64, device=device)
    out = torch.full((batch, 2 * num_pairs), -1, dtype=torch.int64, device=device)
    for step in range(num_pairs):
        best, pick = cand_dist.max(1)  # the first of equal distances, as FPS
        at = pick[:, None, None].expand(-1, 1, 4)
        picked_xy = coords.gather(1, at).view(batch, 2, 2)  # (B, pick, coordinate): the near side, then the far
        first, far_side, far_slot, far_taken = ids.gather(1, at)[:, 0].unbind(1)
        has_near = best >= 0
        # A far side taken before (by coverage or another pair) would be a wasted duplicate: FPS fills that slot.
        fresh = has_near & (far_taken == 0) & (out != far_side[:, None]).all(1)
        ok = torch.stack([has_near, fresh], 1)
        # Distances to both picks at once; a pick that is not taken sits at infinity and changes nothing.
        picked_xy = torch.where(ok[..., None], picked_xy, float("inf"))
        dist = (cand_x - picked_xy[..., :1]).square_() + (cand_y - picked_xy[..., 1:]).square_()  # (B, 2, C + 1)
        torch.minimum(cand_dist, dist.amin(1), out=cand_dist)
        cand_dist.scatter_(1, torch.where(ok, torch.stack([pick, far_slot], 1), trash), -1.0)
        out[:, 2 * step : 2 * step + 2] = torch.where(ok, torch.stack([first, far_side], 1), -1)

    missing = out < 0
    if bool(missing.any()):
        columns = [c.contiguous() for c in torch.where(valid[..., None], range_xy.detach(), 0.0).unbind(-1)]
        batch_index = torch.arange(batch, device=device)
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
