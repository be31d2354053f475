"""Control-point sampling: farthest point sampling on (range-image) coordinates.

Two exact implementations of the same rule (identical picks and final state, tested against each other):

- ``dense``: every step updates every point's distance to its nearest pick, ``k`` full passes over ``(B, M)``.
  A few whole-tensor operations per step: what runs on accelerators, and on CPU for small ``k`` or ``M``.
- ``grid`` (CPU): the points are bucketed into square cells of about :data:`_CELL_POINTS` points (per sample, over
  the first two coordinates), each cell keeping the bounding box of its points and the largest nearest-pick
  distance among them. A new pick can lower a point's distance only if the cell's largest distance exceeds the
  squared gap between the pick and the cell's box, so each step updates only those cells: after the first few
  picks that is the pick's neighbourhood, a few hundred points instead of ``M``. The skip is exact, not a bound
  on the error: the gap is computed with the same floating-point operations as the distances, and rounding is
  monotonic, so the computed gap never exceeds a computed distance inside the box. Ties still go to the lowest
  index (the cells keep their points in index order; equal cell maxima compare the indices).

The distances are formed with separate multiplies and adds (no fused multiply-add) in both, so the two, and CPU
and CUDA, round alike.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from fuseseg_geo._checks import check_finite, check_floating, check_mask, check_shape, on_host

__all__ = ["farthest_point_sampling"]

# Points per grid cell the bucketing aims at: fewer make more cells to test at every step, more make each updated
# cell dearer (KITTI correspondences, B = 8, k = 48 ... 384: within noise from 96 to 256, 48 is 25 % slower).
_CELL_POINTS = 128
# Below these the grid's set-up and per-step bookkeeping cost more than the passes it saves.
_GRID_MIN_K = 40
_GRID_MIN_POINTS = 2048
# Padding of the cells past this many slots per point (a very uneven spread of points) falls back to dense.
_GRID_MAX_PADDING = 6.0


def farthest_point_sampling(points: Tensor, k: int, mask: Tensor | None = None) -> Tensor:
    r"""Farthest point sampling of ``k`` points per sample, batched.

    Deterministic: each sample starts at its first valid point (lowest index), then repeatedly takes the valid
    point farthest (Euclidean) from all points taken so far, the lowest index winning ties.

    On CPU, large inputs (``k >= 40`` and ``M >= 2048``) run a grid-accelerated form of the same rule that updates
    only the cells a pick can change (module docstring); the picks are identical. Float16 / bfloat16 points are
    compared in float32: their squared distances overflow float16 past ~256 apart.

    Degenerate cases:
        - a sample with fewer than ``k`` valid points returns all its valid points first (in sampling order) and
          repeats its first pick in the remaining slots: the first ``min(k, mask.sum(1))`` slots are distinct;
        - a sample with no valid point returns ``0`` in every slot;
        - coincident points are distinct indices: once only duplicates of taken points remain they are taken
          (a spline fitted on such centres drops the duplicates).

    Args:
        points: :math:`(B, M, D)` coordinates, e.g. range-pixel centres :math:`(B, M, 2)`.
        k: number of points to take, ``k >= 1``.
        mask: :math:`(B, M)` bool, true for points that may be taken; all true when omitted. Coordinates of
            masked points are ignored (they may be NaN).

    Returns:
        :math:`(B, k)` int64 indices into ``M``.

    Example:
        >>> pts = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [10.0, 0.0], [5.0, 0.0]]])
        >>> farthest_point_sampling(pts, 3).tolist()
        [[0, 2, 3]]
    """
    if not isinstance(k, int) or isinstance(k, bool) or k < 1:
        raise ValueError(f"k must be a positive int, got {k!r}")
    check_shape(points, "points", ("B", "M", None))
    check_floating(points, "points")
    batch, num, _ = points.shape
    valid = check_mask(mask, "mask", (batch, num), points.device)
    check_finite(points, "points", valid)
    return _checked_farthest_point_sampling(points, k, valid)


def _checked_farthest_point_sampling(points: Tensor, k: int, valid: Tensor, method: str = "auto") -> Tensor:
    """:func:`farthest_point_sampling` on checked input (for callers that have validated it already)."""
    batch, num, _ = points.shape
    if num == 0:
        return torch.zeros(batch, k, dtype=torch.int64, device=points.device)
    picks, _ = _farthest_point_sampling(points, k, valid, method)
    num_valid = valid.sum(1, keepdim=True)
    slot = torch.arange(k, device=points.device)[None]
    return torch.where(slot < num_valid, picks, picks[:, :1])


def _farthest_point_sampling(points: Tensor, k: int, valid: Tensor, method: str = "auto") -> tuple[Tensor, Tensor]:
    """The FPS loop on checked input: raw picks ``(B, k)`` and the final state ``(B, M)``.

    The state (float32 for half-precision points) holds each point's squared distance to its nearest pick, -1 for
    taken and masked points; samplers that continue FPS under other rules (:mod:`fuseseg_geo.edge_sampling`) start
    from it. After a sample's valid points are exhausted its raw picks are 0. ``method``: ``"dense"``, ``"grid"``
    (falls back to dense where the grid cannot help: no coordinates, a very uneven spread) or ``"auto"`` (grid on
    CPU for large inputs).
    """
    _, num, dims = points.shape
    # Half precision overflows the squared distances (float16 past 65504: points ~256 px apart, as in a 64 x 512
    # range frame; inf ties hand the pick to the lowest index) and rounds them coarsely: the loop runs in float32,
    # exact on pixel coordinates, and its state is float32 (the picks are indices either way).
    work = torch.float32 if points.dtype in (torch.float16, torch.bfloat16) else points.dtype
    coords = torch.where(valid[..., None], points.detach(), torch.zeros((), dtype=points.dtype, device=points.device))
    coords = coords.to(work)
    if method == "auto":
        large = k >= _GRID_MIN_K and num >= _GRID_MIN_POINTS
        method = "grid" if on_host(points) and large else "dense"
    if method == "grid" and dims > 0 and num > 0:
        result = _grid_farthest_point_sampling(coords, k, valid)
        if result is not None:
            return result
    elif method not in ("dense", "grid"):
        raise ValueError(f"method must be 'auto', 'dense' or 'grid', got {method!r}")
    return _dense_farthest_point_sampling(coords, k, valid)


def _squared_distance(columns: list[Tensor], pick: list[Tensor]) -> Tensor:
    """Sum over the coordinates of ``(column - pick) ** 2``, one rounding per multiply and per add (no FMA)."""
    out = None
    for column, value in zip(columns, pick):
        diff = column - value
        out = diff.mul_(diff) if out is None else out.add_(diff.mul_(diff))
    assert out is not None
    return out


def _dense_farthest_point_sampling(coords: Tensor, k: int, valid: Tensor) -> tuple[Tensor, Tensor]:
    """The full-pass FPS loop (module docstring) on masked-to-zero coordinates ``(B, M, D)``."""
    batch, num, _ = coords.shape
    columns = [c.contiguous() for c in coords.unbind(-1)]  # (B, M) each: cheaper than (B, M, D) reductions
    # Masked points start at -1 and distances are >= 0, so they can never beat a valid point.
    min_dist = torch.full((batch, num), float("inf"), dtype=coords.dtype, device=coords.device)
    min_dist.masked_fill_(~valid, -1.0)
    picks = torch.empty(batch, k, dtype=torch.int64, device=coords.device)
    current = valid.to(torch.int8).argmax(1)  # first valid point (0 for all-masked samples)
    batch_index = torch.arange(batch, device=coords.device)
    for step in range(k):
        picks[:, step] = current
        if columns:
            dist = _squared_distance(columns, [column[batch_index, current, None] for column in columns])
            torch.minimum(min_dist, dist, out=min_dist)
        else:
            min_dist.clamp_(max=0.0)  # zero-dimensional points are all coincident
        min_dist[batch_index, current] = -1.0  # taken points are never taken again, duplicates still can be
        current = min_dist.argmax(1)  # torch.argmax returns the first maximal index
    return picks, min_dist


def _grid_farthest_point_sampling(coords: Tensor, k: int, valid: Tensor) -> tuple[Tensor, Tensor] | None:
    """Grid-accelerated FPS (module docstring) on CPU; None where the cells would be too unevenly filled.

    The loop runs in numpy: a step is about forty operations on arrays of a few thousand entries, where torch's
    per-call overhead (3-15 us) would cost more than the arithmetic; numpy's elementwise operations round the
    same (IEEE, one operation at a time).
    """
    if not on_host(coords) or coords.dtype not in _NUMPY_FLOATS:
        return None
    batch, num, dims = coords.shape
    mask = valid.numpy()
    values = [np.ascontiguousarray(c.numpy()) for c in coords.unbind(-1)]  # (B, M) each
    layout = _cell_layout(values, mask)
    if layout is None:
        return None
    cells, size, order, local, slots, counts = layout
    rows = batch * cells
    trash = rows * size  # one spare slot at the end: the masked points' "slot"
    dtype = values[0].dtype

    # Slot tables (B * C, P): coordinates, point index (num: padding), nearest-pick distance (-inf: padding).
    # Masked points all write the trash slot, which no table row covers.
    # Per cell: the bounding box of its points over the grid coordinates (empty cells: +inf / -inf, never
    # reached), the largest distance and its first holder (the lowest index: slots are in index order).
    grid_dims = min(dims, 2)
    groups = np.flatnonzero(counts)  # the filled (sample, cell) groups of the sorted points, masked ones included
    group_rows = groups - groups // (cells + 1)  # their table rows (a masked group's lands on the next sample's)
    real = groups % (cells + 1) < cells
    starts = (np.cumsum(counts) - counts)[groups]
    # Coordinates and boxes are stacked over the coordinate axis, so that a step handles all of them in one call
    # per operation: the loop's cost is its number of numpy calls.
    # (D, B C + 1, P) coordinates per slot; the extra row holds the trash slot and keeps the table contiguous
    # (take() copies a non-contiguous array first)
    columns = np.zeros((dims, trash + size), dtype=dtype)
    low = np.full((grid_dims, rows), np.inf, dtype=dtype)  # (G, B C): bounding boxes, empty cells never reached
    high = np.full((grid_dims, rows), -np.inf, dtype=dtype)
    for d, value in enumerate(values):
        ordered = value.reshape(-1).take(order)
        columns[d, slots] = ordered
        if d < grid_dims:
            low[d, group_rows[real]] = np.minimum.reduceat(ordered, starts)[real]
            high[d, group_rows[real]] = np.maximum.reduceat(ordered, starts)[real]
    table = columns.reshape(dims, rows + 1, size)
    low, high = low.reshape(grid_dims, batch, cells), high.reshape(grid_dims, batch, cells)
    points = np.stack([value.reshape(-1) for value in values])  # (D, B M)
    ids = np.full(trash + 1, num, dtype=np.int32 if num < 2**31 else np.int64)
    ids[slots] = local.astype(ids.dtype)  # a cast first: numpy's casting assignment through an index is slow
    ids = ids[:trash]  # flat over the (B C, P) table
    state = np.full(trash + 1, -np.inf, dtype=dtype)
    state[slots] = np.inf
    table_state = state[:trash].reshape(rows, size)
    target = np.empty(batch * num, dtype=np.int32 if trash < 2**31 else np.int64)  # each point's slot, flat (B, M)
    target[order] = slots
    cell_max = table_state.max(1).reshape(batch, cells)
    cell_first = ids.reshape(rows, size)[:, 0].reshape(batch, cells).copy()  # filled cells start at inf: slot 0
    flat_max, flat_first = cell_max.reshape(-1), cell_first.reshape(-1)
    row_batch = np.repeat(np.arange(batch), cells)
    row_start = np.arange(rows) * size
    flat_mask = mask.reshape(-1)

    # The loop gathers with ndarray.take: numpy's fancy indexing costs several microseconds more per call, and a
    # step is some thirty calls on small arrays.
    picks = np.empty((batch, k), dtype=np.int64)
    current = mask.argmax(1)  # first valid point (0 for all-masked samples)
    samples = np.arange(batch)
    base = samples * num
    stale = True
    more_dims = range(1, dims)
    for step in range(k):
        picks[:, step] = current
        flat = base + current
        pick = points.take(flat, axis=1)  # (D, B)
        pick_slots = target.take(flat)
        state.put(pick_slots, -1.0)  # taken (the trash slot for masked picks)
        # The squared gap between the pick and each box: clamping into the box and subtracting rounds as the
        # distances' differences do (the clamped value is the box edge, or the pick itself for a gap of 0).
        value = pick[:grid_dims, :, None]
        gap = np.maximum(value, low)
        np.minimum(gap, high, out=gap)
        gap -= value
        gap *= gap
        bound = gap[0] if grid_dims == 1 else np.add(gap[0], gap[1], out=gap[0])  # rounded as the distances
        active = cell_max > bound
        if stale:  # a pick at distance 0 leaves its own cell's maximum stale unless the cell is updated
            # the picks' cells within their samples (a masked pick: cell 0, any of its sample's)
            own = np.where(flat_mask.take(flat), pick_slots // size - samples * cells, 0)
            active[samples, own] = True
        touched = active.reshape(-1).nonzero()[0]
        diff = table.take(touched, axis=1)  # (D, T, P)
        diff -= pick.take(row_batch.take(touched), axis=1)[:, :, None]
        diff *= diff
        dist = diff[0]
        for d in more_dims:
            dist += diff[d]
        np.minimum(dist, table_state.take(touched, axis=0), out=dist)
        table_state[touched] = dist
        slot = dist.argmax(1)  # the first of equal maxima: the lowest index in the cell
        flat_max.put(touched, dist.max(1))
        flat_first.put(touched, ids.take(row_start.take(touched) + slot))
        top = cell_max.max(1, keepdims=True)
        current = np.where(cell_max == top, cell_first, num).min(1)
        stale = bool(top.min() <= 0)
        if stale:
            current = np.where(top[:, 0] >= 0, current, 0)  # exhausted (all -1) or empty: 0, as the dense loop
    state[trash] = -1.0  # the masked points' slot: their final state
    final = state.take(target).reshape(batch, num)
    return torch.from_numpy(picks), torch.from_numpy(final)


_NUMPY_FLOATS = (torch.float16, torch.float32, torch.float64)


def _cell_layout(
    values: list[np.ndarray], mask: np.ndarray
) -> tuple[int, int, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """Bucket each sample's valid points into square cells of about :data:`_CELL_POINTS` points.

    Args:
        values: per coordinate, ``(B, M)`` arrays; the first two choose the cells.
        mask: ``(B, M)`` bool, the valid points.

    Returns:
        the cells per sample ``C``, the slots per cell ``P``, the flat point indices ``(B M,)`` in cell order
        (cells row-major per sample, points in index order within a cell, a sample's masked points after its
        cells), the same as indices within their samples, their flat slots in a ``(B C, P)`` table (masked
        points: the trash slot ``B C P``) and the number of points per (sample, cell) group ``(B (C + 1),)``, the
        last of each sample holding its masked points; None where the padding would exceed
        :data:`_GRID_MAX_PADDING` slots per point.
    """
    batch, num = mask.shape
    # The cells only choose buckets, exactness is not at stake: float32 arithmetic (float64 stays float64).
    grid = [v if v.dtype == np.float64 else v.astype(np.float32, copy=False) for v in values[:2]]
    count = mask.sum(1)
    some = count > 0
    everywhere = bool(mask.all())
    low = np.stack([np.where(some, (g if everywhere else np.where(mask, g, np.inf)).min(1), 0.0) for g in grid], 1)
    high = np.stack([np.where(some, (g if everywhere else np.where(mask, g, -np.inf)).max(1), 0.0) for g in grid], 1)
    extent = high - low  # (B, G), float64
    wanted = np.maximum(count / _CELL_POINTS, 1.0)  # cells per sample
    with np.errstate(divide="ignore", invalid="ignore"):
        if len(grid) == 2:
            area = extent[:, 0] * extent[:, 1]
            side = np.where(area > 0, np.sqrt(area / wanted), extent.max(1) / wanted)
        else:
            side = extent[:, 0] / wanted
    side = np.where(side > 0, side, 1.0)  # coincident points: one cell
    per_axis = (np.minimum(np.floor(extent / side[:, None]), num) + 1).astype(np.int64)  # (B, G) cells per axis
    # The (B, M) index arrays are the set-up's cost (each a fresh allocation, page faults included): few and
    # narrow, int32 where the counts allow.
    cells = int(per_axis.prod(1).max())
    narrow = batch * (cells + 1) < 2**31
    index_type = np.int32 if narrow else np.int64
    cell = None
    stride = np.ones(batch, dtype=np.int64)
    for d, g in enumerate(grid):
        scaled = g - low[:, d : d + 1].astype(g.dtype)
        scaled *= (1.0 / side[:, None]).astype(g.dtype)
        index = scaled.astype(index_type)  # truncation: floor for the valid points, which are >= low (so >= 0)
        np.minimum(index, per_axis[:, d : d + 1] - 1, out=index)  # masked points may go below 0: replaced below
        if d:
            index *= stride[:, None].astype(index_type)
            cell += index
        else:
            cell = index
        stride = stride * per_axis[:, d]
    assert cell is not None
    if not everywhere:
        cell = np.where(mask, cell, cells)  # masked points go after the sample's cells
    # Each sample's points sorted by cell, stably (then by index): numpy sorts 16-bit keys by radix, and a row at
    # a time stays in cache (B = 8, M = 19k: 0.7 ms, against 2.5 ms for one flat 16-bit sort and 7 ms for int32).
    local = np.argsort(cell.astype(np.uint16) if cells < 2**16 else cell, axis=1, kind="stable")
    order = local + (np.arange(batch) * num)[:, None]
    order, local = order.reshape(-1), local.reshape(-1)
    cell += (np.arange(batch) * (cells + 1))[:, None].astype(index_type)  # the (sample, cell) group
    per_cell = np.bincount(cell.reshape(-1), minlength=batch * (cells + 1))
    size = int(per_cell.reshape(batch, cells + 1)[:, :cells].max()) if cells else 0
    if size == 0 or batch * cells * size > _GRID_MAX_PADDING * max(int(count.sum()), 1) + 1024:
        return None
    # A point's slot is its group's first slot plus its rank in the group (its sorted position minus the group's
    # start): the groups' offsets, repeated over their sorted points, plus the sorted positions. Masked groups map
    # past the table, then onto the trash slot.
    trash = batch * cells * size
    group = np.arange(batch * (cells + 1))
    sample, in_sample = np.divmod(group, cells + 1)
    offset = (group - sample) * size - (np.cumsum(per_cell) - per_cell)
    offset[in_sample == cells] = trash
    slots = np.repeat(offset, per_cell)
    slots += np.arange(batch * num)
    if not everywhere:
        np.minimum(slots, trash, out=slots)
    return cells, size, order, local, slots, per_cell
