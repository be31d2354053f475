"""edge_aware_sampling: smoke, exceptions, shapes, values against a loop of the documented rule, gradients, compile.

Reference: the module docstring's rule written as dictionaries and loops over one sample: every valid point is
binned to ``floor(range_xy)`` and the lowest index owns its pixel; an owner is on the near side when one of its
4-neighbour owners (right, left, below, above: the first of equal jumps wins) is more than ``jump_m`` farther,
that one being its partner. Then exact farthest point sampling for the ``k - 2 floor(edge_fraction k / 2)``
coverage picks (first valid start, lowest index on ties), farthest point sampling over the untaken near-side
points for the pairs, each bringing its partner unless that is taken already (the slot is left for later), and
finally plain farthest point sampling over all points for the slots left, in slot order. A sample with fewer
than ``k`` valid points gets the plain farthest point sampling result. Positions are range-pixel centres, so all
squared distances are exact and ties are real ties.

Gradients: the indices are integers, piecewise constant in the positions and ranges; the picked positions
``range_xy.gather(idx)`` are differentiable (gradcheck in float64 away from pixel borders and ties).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from fuseseg_geo import edge_aware_sampling, farthest_point_sampling

# 4-neighbours as (dx, dy) = (dcol, drow), in the order the partner rule prefers on equal jumps.
_NEIGHBOURS = ((1, 0), (-1, 0), (0, 1), (0, -1))


def _partners(xy: np.ndarray, ranges: np.ndarray, valid: np.ndarray, jump: float) -> dict[int, int]:
    owner: dict[tuple[int, int], int] = {}
    for i in np.flatnonzero(valid).tolist():
        owner.setdefault((math.floor(xy[i, 0]), math.floor(xy[i, 1])), i)
    partner = {}
    for (col, row), i in owner.items():
        best, best_jump = -1, -math.inf
        for dx, dy in _NEIGHBOURS:
            j = owner.get((col + dx, row + dy))
            if j is not None and ranges[j] - ranges[i] > best_jump:
                best, best_jump = j, ranges[j] - ranges[i]
        if best_jump > jump:
            partner[i] = best
    return partner


def _reference(
    xy: np.ndarray, ranges: np.ndarray, k: int, fraction: float, jump: float, valid: np.ndarray
) -> list[int]:
    """The documented rule on one sample: ``xy (M, 2)``, ``ranges (M,)``, ``valid (M,)``."""
    xy = xy.astype(np.float64)
    dist = np.where(valid, np.inf, -1.0)  # squared distance to the nearest pick, -1 for taken and masked points
    taken: list[int] = []

    def take(i: int) -> int:
        taken.append(i)
        np.minimum(dist, ((xy - xy[i]) ** 2).sum(1), out=dist)
        dist[taken] = -1.0
        return i

    def farthest(pool: list[int]) -> int:
        return max(pool, key=lambda i: (dist[i], -i))  # the lowest index on ties

    first = np.flatnonzero(valid)
    if first.size == 0:
        return [0] * k
    if first.size < k:  # plain farthest point sampling: every valid point, then the first pick again
        out = [take(int(first[0]))]
        while len(out) < first.size:
            out.append(take(farthest(np.flatnonzero(dist >= 0).tolist())))
        return out + [out[0]] * (k - len(out))
    num_pairs = int(fraction * k) // 2
    out = []
    for step in range(k - 2 * num_pairs):
        out.append(take(int(first[0]) if step == 0 else farthest(np.flatnonzero(dist >= 0).tolist())))
    partner = _partners(xy, ranges, valid, jump)
    for _ in range(num_pairs):
        near = [i for i in partner if i not in taken]
        if not near:
            out += [-1, -1]
            continue
        pick = take(farthest(near))
        out += [pick, -1 if partner[pick] in taken else take(partner[pick])]
    return [i if i >= 0 else take(farthest(np.flatnonzero(dist >= 0).tolist())) for i in out]


def _scene(batch: int, seed: int, size: tuple[int, int] = (12, 24), fill: float = 0.7):
    """Range-pixel centres of random subsets of a small range image with a few depth planes: ``(B, M, 2)``,
    ``(B, M)`` ranges and a ``(B, M)`` mask (padding masked, plus a few holes)."""
    gen = torch.Generator().manual_seed(seed)
    height, width = size
    rows, cols = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    samples = []
    for _ in range(batch):
        keep = torch.rand(height, width, generator=gen) < fill
        xy = torch.stack([cols[keep], rows[keep]], -1).double() + 0.5
        plane = (cols[keep] >= width // 3).double() + (cols[keep] >= 2 * width // 3).double() * (rows[keep] < 6)
        ranges = 8.0 + 6.0 * plane + 0.3 * torch.rand(len(xy), generator=gen, dtype=torch.float64)
        samples.append((xy, ranges))
    num = max(len(xy) for xy, _ in samples)
    xy = torch.zeros(batch, num, 2, dtype=torch.float64)
    ranges = torch.zeros(batch, num, dtype=torch.float64)
    mask = torch.zeros(batch, num, dtype=torch.bool)
    for b, (p, r) in enumerate(samples):
        xy[b, : len(p)], ranges[b, : len(p)], mask[b, : len(p)] = p, r, True
    mask &= torch.rand(batch, num, generator=gen) > 0.05
    return xy, ranges, mask


class TestEdgeAwareSampling:
    def test_smoke(self, device: torch.device, dtype: torch.dtype) -> None:
        # One range row: a wall at 5 m on the left, at 20 m on the right. Coverage takes both ends, the pair
        # straddles the jump (near side 4, far side 5).
        xy = torch.tensor([[[c + 0.5, 0.5] for c in range(10)]], device=device, dtype=dtype)
        ranges = torch.tensor([[5.0] * 5 + [20.0] * 5], device=device, dtype=dtype)
        out = edge_aware_sampling(xy, 4, ranges, edge_fraction=0.5)
        assert out.dtype == torch.int64 and out.device.type == device.type
        assert out.tolist() == [[0, 9, 4, 5]]

    @pytest.mark.parametrize("k", [0, -1, 2.0, True, None])
    def test_exception_k(self, k: object) -> None:
        with pytest.raises(ValueError, match="k must be a positive int"):
            edge_aware_sampling(torch.rand(1, 5, 2), k, torch.rand(1, 5))  # type: ignore[arg-type]

    @pytest.mark.parametrize("fraction", [-0.1, 1.5, math.nan])
    def test_exception_edge_fraction(self, fraction: float) -> None:
        with pytest.raises(ValueError, match="edge_fraction"):
            edge_aware_sampling(torch.rand(1, 5, 2), 2, torch.rand(1, 5), edge_fraction=fraction)

    @pytest.mark.parametrize("jump", [0.0, -1.0, math.nan])
    def test_exception_jump_m(self, jump: float) -> None:
        with pytest.raises(ValueError, match="jump_m"):
            edge_aware_sampling(torch.rand(1, 5, 2), 2, torch.rand(1, 5), jump_m=jump)

    @pytest.mark.parametrize(
        ("range_xy", "range_m", "error", "match"),
        [
            (torch.rand(5, 2), torch.rand(1, 5), ValueError, "range_xy"),
            (torch.rand(1, 5, 3), torch.rand(1, 5), ValueError, "range_xy"),
            (np.zeros((1, 5, 2)), torch.rand(1, 5), TypeError, "range_xy"),
            (torch.ones(1, 5, 2, dtype=torch.int64), torch.rand(1, 5), TypeError, "range_xy"),
            (torch.rand(1, 5, 2), torch.rand(1, 4), ValueError, "range_m"),
            (torch.rand(1, 5, 2), torch.rand(5), ValueError, "range_m"),
            (torch.rand(1, 5, 2), torch.ones(1, 5, dtype=torch.int64), TypeError, "range_m"),
            (torch.tensor([[[math.nan, 0.5], [1.5, 0.5]]]), torch.ones(1, 2), ValueError, "range_xy holds 1"),
            (torch.rand(1, 2, 2), torch.tensor([[1.0, math.inf]]), ValueError, "range_m holds 1"),
        ],
    )
    def test_exception_tensors(self, range_xy: object, range_m: object, error: type[Exception], match: str) -> None:
        with pytest.raises(error, match=match):
            edge_aware_sampling(range_xy, 2, range_m)  # type: ignore[arg-type]

    @pytest.mark.parametrize(
        ("mask", "error"),
        [(torch.ones(1, 4, dtype=torch.bool), ValueError), (torch.ones(1, 5), TypeError), ([True] * 5, TypeError)],
    )
    def test_exception_mask(self, mask: object, error: type[Exception]) -> None:
        with pytest.raises(error, match="mask"):
            edge_aware_sampling(torch.rand(1, 5, 2), 2, torch.rand(1, 5), mask)  # type: ignore[arg-type]

    @pytest.mark.parametrize(
        ("batch", "num", "k", "fraction"),
        [(1, 0, 4, 0.5), (0, 6, 2, 0.5), (2, 1, 1, 1.0), (3, 20, 20, 0.25), (2, 30, 8, 1.0), (1, 40, 5, 0.0)],
    )
    def test_cardinality(self, batch: int, num: int, k: int, fraction: float, device: torch.device) -> None:
        gen = torch.Generator().manual_seed(0)
        xy = (torch.rand(batch, num, 2, generator=gen) * torch.tensor([24.0, 12.0])).to(device)
        ranges = (torch.rand(batch, num, generator=gen) * 30.0).to(device)
        out = edge_aware_sampling(xy, k, ranges, edge_fraction=fraction)
        assert out.shape == (batch, k) and out.dtype == torch.int64
        if num == 0:
            assert (out == 0).all()  # no points: 0 in every slot
        for row in out.tolist():  # the first min(k, M) picks are distinct, the rest repeat the first pick
            distinct = min(k, num)
            assert len(set(row[:distinct])) == distinct and set(row[distinct:]) <= {row[0]}

    def test_cardinality_masked_rows(self, device: torch.device) -> None:
        xy, ranges, mask = _scene(3, seed=1)
        mask[0] = False  # all masked: 0 everywhere
        mask[1, 5:] = False  # fewer valid points than k: plain FPS, the first pick repeated
        xy[~mask] = math.nan  # masked positions and ranges are never read
        ranges[~mask] = math.nan
        out = edge_aware_sampling(xy.to(device), 8, ranges.to(device), mask.to(device), edge_fraction=0.5)
        assert out[0].tolist() == [0] * 8
        expected = farthest_point_sampling(xy[1:2].nan_to_num(), 8, mask[1:2])[0].tolist()
        assert out[1].tolist() == expected and sorted(expected[:5]) == list(np.flatnonzero(mask[1]))
        assert len(set(out[2].tolist())) == 8

    @pytest.mark.parametrize("seed", range(3))
    @pytest.mark.parametrize(("k", "fraction"), [(8, 0.5), (16, 0.25), (10, 1.0), (12, 0.0)])
    def test_feature_against_loop(
        self, seed: int, k: int, fraction: float, device: torch.device, dtype: torch.dtype
    ) -> None:
        xy, ranges, mask = _scene(3, seed)
        out = edge_aware_sampling(
            xy.to(device, dtype), k, ranges.to(device, dtype), mask.to(device), edge_fraction=fraction, jump_m=2.0
        )
        for b in range(3):
            # the reference sees the ranges the op sees (rounded to dtype): the jumps are several metres anyway
            expected = _reference(
                xy[b].numpy(), ranges[b].to(dtype).double().numpy(), k, fraction, 2.0, mask[b].numpy()
            )
            assert out[b].tolist() == expected

    def test_feature_hand_cases(self) -> None:
        # Points 0 .. 4 at x = 0.5, 8.5, 9.5, 3.5, 5.5 of one row, point 1 in front (5 m) of the others (20 m).
        # Coverage: 0, then 2. The pair's near side is 1; its far side 2 is taken, so plain FPS fills the slot:
        # 3 and 4 tie at squared distance 9 from the picks, the lower index wins. Plain FPS would give 0, 2, 4, 3.
        xy = torch.tensor([[[0.5, 0.5], [8.5, 0.5], [9.5, 0.5], [3.5, 0.5], [5.5, 0.5]]])
        ranges = torch.tensor([[20.0, 5.0, 20.0, 20.0, 20.0]])
        assert edge_aware_sampling(xy, 4, ranges, edge_fraction=0.5).tolist() == [[0, 2, 1, 3]]
        assert farthest_point_sampling(xy, 4).tolist() == [[0, 2, 4, 3]]
        # A jump of exactly jump_m is no discontinuity: plain FPS.
        assert edge_aware_sampling(xy, 4, ranges, edge_fraction=0.5, jump_m=15.0).tolist() == [[0, 2, 4, 3]]
        # Two points in one pixel: only the lower index takes part (point 2 shares point 1's pixel).
        xy = torch.tensor([[[0.5, 0.5], [4.5, 0.5], [4.9, 0.9], [5.5, 0.5], [9.5, 0.5]]])
        ranges = torch.tensor([[5.0, 5.0, 1.0, 20.0, 20.0]])
        assert edge_aware_sampling(xy, 4, ranges, edge_fraction=0.5).tolist() == [[0, 4, 1, 3]]

    def test_feature_equals_fps_without_edges(self) -> None:
        xy, ranges, mask = _scene(2, seed=4)
        plain = farthest_point_sampling(xy, 12, mask)
        assert torch.equal(edge_aware_sampling(xy, 12, ranges, mask, edge_fraction=0.0), plain)
        flat = torch.full_like(ranges, 10.0)  # no discontinuity anywhere
        assert torch.equal(edge_aware_sampling(xy, 12, flat, mask, edge_fraction=1.0), plain)

    def test_feature_real_frame(self, frame: object) -> None:
        # KITTI correspondences with the LiDAR range of their range pixel.
        target = frame.target_xy  # type: ignore[attr-defined]
        data = frame.range_image.data  # type: ignore[attr-defined]
        ranges = data[3][target[0, :, 1].long(), target[0, :, 0].long()][None]
        mask = torch.ones(target.shape[:2], dtype=torch.bool)
        out = edge_aware_sampling(target, 48, ranges, mask, edge_fraction=0.25)
        assert out[0].tolist() == _reference(
            target[0].numpy(), ranges[0].double().numpy(), 48, 0.25, 1.0, mask[0].numpy()
        )
        # the pairs straddle real jumps: far side more than 1 m behind its 4-neighbour near side
        near, far = out[0, 36::2], out[0, 37::2]
        assert bool((ranges[0, far] - ranges[0, near] > 1.0).all())
        assert bool(((target[0, far] - target[0, near]).abs().sum(1) == 1.0).all())

    def test_gradcheck(self) -> None:
        # The indices carry no gradient; the picked positions do (the selection is constant near generic input).
        gen = torch.Generator().manual_seed(5)
        xy = (torch.rand(1, 16, 2, generator=gen, dtype=torch.float64) * torch.tensor([8.0, 2.0])).requires_grad_()
        ranges = torch.where(xy[..., 0] > 4.0, 18.0, 10.0).double().detach().requires_grad_()
        index = edge_aware_sampling(xy, 6, ranges, edge_fraction=0.5)
        assert index.dtype == torch.int64 and not index.requires_grad

        def picked(p: torch.Tensor, r: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            idx = edge_aware_sampling(p, 6, r, edge_fraction=0.5)
            return p.gather(1, idx[..., None].expand(-1, -1, 2)), r.gather(1, idx)

        assert torch.autograd.gradcheck(picked, (xy, ranges))

    def test_dynamo(self, device: torch.device) -> None:
        # edge_fraction 0 is plain farthest point sampling: one graph.
        torch._dynamo.reset()
        compiled = torch.compile(edge_aware_sampling, fullgraph=True, backend="aot_eager")
        xy, ranges, mask = (t.to(device) for t in _scene(2, seed=6))
        expected = edge_aware_sampling(xy, 8, ranges, mask, edge_fraction=0.0)
        assert torch.equal(compiled(xy, 8, ranges, mask, edge_fraction=0.0), expected)

    @pytest.mark.slow
    def test_dynamo_pairs(self, device: torch.device) -> None:
        # The discontinuity search sizes its grid from the data (host reads): it compiles with graph breaks only.
        torch._dynamo.reset()
        compiled = torch.compile(edge_aware_sampling, backend="aot_eager")
        xy, ranges, mask = (t.to(device) for t in _scene(2, seed=7))
        expected = edge_aware_sampling(xy, 8, ranges, mask, edge_fraction=0.5)
        assert torch.equal(compiled(xy, 8, ranges, mask, edge_fraction=0.5), expected)
