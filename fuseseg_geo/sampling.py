"""Control-point sampling: farthest point sampling on (range-image) coordinates."""

from __future__ import annotations

import torch
from torch import Tensor

from fuseseg_geo._checks import check_finite, check_floating, check_mask, check_shape

__all__ = ["farthest_point_sampling"]


def farthest_point_sampling(points: Tensor, k: int, mask: Tensor | None = None) -> Tensor:
    r"""Farthest point sampling of ``k`` points per sample, batched.

    Deterministic: each sample starts at its first valid point (lowest index), then repeatedly takes the valid
    point farthest (Euclidean) from all points taken so far, the lowest index winning ties.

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


def _checked_farthest_point_sampling(points: Tensor, k: int, valid: Tensor) -> Tensor:
    """:func:`farthest_point_sampling` on checked input (for callers that have validated it already)."""
    batch, num, _ = points.shape
    if num == 0:
        return torch.zeros(batch, k, dtype=torch.int64, device=points.device)
    picks, _ = _farthest_point_sampling(points, k, valid)
    num_valid = valid.sum(1, keepdim=True)
    slot = torch.arange(k, device=points.device)[None]
    return torch.where(slot < num_valid, picks, picks[:, :1])


def _farthest_point_sampling(points: Tensor, k: int, valid: Tensor) -> tuple[Tensor, Tensor]:
    """The FPS loop on checked input: raw picks ``(B, k)`` and the final state ``(B, M)``.

    The state holds each point's squared distance to its nearest pick, -1 for taken and masked points; samplers
    that continue FPS under other rules (:mod:`fuseseg_geo.edge_sampling`) start from it.
    """
    batch, num, _ = points.shape
    coords = torch.where(valid[..., None], points.detach(), torch.zeros((), dtype=points.dtype, device=points.device))
    columns = [c.contiguous() for c in coords.unbind(-1)]  # (B, M) each: cheaper than (B, M, D) reductions
    # Masked points start at -1 and distances are >= 0, so they can never beat a valid point.
    min_dist = torch.full((batch, num), float("inf"), dtype=points.dtype, device=points.device)
    min_dist.masked_fill_(~valid, -1.0)
    picks = torch.empty(batch, k, dtype=torch.int64, device=points.device)
    current = valid.to(torch.int8).argmax(1)  # first valid point (0 for all-masked samples)
    batch_index = torch.arange(batch, device=points.device)
    dist = torch.empty_like(min_dist)
    for step in range(k):
        picks[:, step] = current
        dist.zero_()
        for column in columns:
            dist.addcmul_(column - column[batch_index, current, None], column - column[batch_index, current, None])
        torch.minimum(min_dist, dist, out=min_dist)
        min_dist[batch_index, current] = -1.0  # taken points are never taken again, duplicates still can be
        current = min_dist.argmax(1)  # torch.argmax returns the first maximal index
    return picks, min_dist
