"""depth_discontinuities and edge_aware_sampling: hand cases, a grid reference, the FPS degenerate rules, pairs
straddling the jumps of a real KITTI frame, batching and bad input."""

from __future__ import annotations

import doctest

import numpy as np
import pytest
import torch

import fuseseg_geo.edge_sampling
from fuseseg_geo import depth_discontinuities, edge_aware_sampling, farthest_point_sampling


def grid_points(seed: int, height: int = 12, width: int = 20, fill: float = 0.8):
    """Range-pixel centres of a random subset of a grid with piecewise-constant ranges (1 m steps or 5 m jumps)."""
    gen = torch.Generator().manual_seed(seed)
    rows, cols = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    keep = torch.rand(height, width, generator=gen) < fill
    xy = torch.stack([cols[keep], rows[keep]], -1).float() + 0.5
    ranges = 10.0 + 5.0 * (cols[keep] >= width // 2) + 0.5 * torch.rand(int(keep.sum()), generator=gen)
    return xy[None], ranges[None]


def reference_edges(xy: np.ndarray, ranges: np.ndarray, jump: float) -> tuple[np.ndarray, np.ndarray]:
    cells = {(int(x), int(y)): i for i, (x, y) in enumerate(np.floor(xy))}
    partner = np.full(len(xy), -1)
    edge = np.zeros(len(xy), dtype=bool)
    for (x, y), i in cells.items():
        best = 0.0
        for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            j = cells.get((x + dx, y + dy))
            if j is None:
                continue
            diff = ranges[j] - ranges[i]
            edge[i] |= abs(diff) > jump
            if diff > jump and diff > best:
                partner[i], best = j, diff
    return partner, edge


def reference_sampling(xy: np.ndarray, ranges: np.ndarray, k: int, fraction: float, mask: np.ndarray) -> list[int]:
    """The module docstring's rule with loops, one sample (distinct pixels): FPS coverage, then FPS over the near
    side, each near-side pick with its partner, slots left over filled by plain FPS over all points."""
    num_pairs = int(fraction * k) // 2
    index = np.flatnonzero(mask)
    sub_partner, _ = reference_edges(xy[index], ranges[index], 1.0)
    partner = np.full(len(xy), -1)
    partner[index] = np.where(sub_partner >= 0, index[np.maximum(sub_partner, 0)], -1)
    dist = np.full(len(xy), np.inf)
    taken: list[int] = []

    def take(i: int) -> int:
        taken.append(i)
        np.minimum(dist, ((xy - xy[i]) ** 2).sum(1), out=dist)
        return i

    def farthest(pool: list[int]) -> int:  # the lowest index wins ties
        return max(pool, key=lambda i: (dist[i], -i))

    num_cover = k - 2 * num_pairs  # with none, every distance is infinite: the pairs start at the lowest index
    cover = (
        farthest_point_sampling(torch.from_numpy(xy)[None], num_cover, torch.from_numpy(mask)[None])
        if num_cover
        else None
    )
    out = [take(i) for i in cover[0].tolist()] if cover is not None else []
    for _ in range(num_pairs):
        near = [i for i in index if partner[i] >= 0 and i not in taken]
        first = take(farthest(near)) if near else -1
        far = -1 if first < 0 or partner[first] in taken else take(partner[first])
        out += [first, far]
    return [i if i >= 0 else take(farthest([j for j in index if j not in taken])) for i in out]


class TestDepthDiscontinuities:
    def test_hand_case(self):
        xy = torch.tensor([[[0.5, 0.5], [1.5, 0.5], [2.5, 0.5], [1.5, 1.5]]])
        partner, edge = depth_discontinuities(xy, torch.tensor([[5.0, 5.2, 9.0, 30.0]]))
        # point 1 has two farther 4-neighbours (2 at +3.8 m, 3 at +24.8 m): the farthest is its partner; 2 and 3
        # are diagonal, not neighbours
        assert partner.tolist() == [[-1, 3, -1, -1]] and edge.tolist() == [[False, True, True, True]]

    @pytest.mark.parametrize("seed", [0, 1])
    def test_against_reference(self, seed):
        xy, ranges = grid_points(seed)
        partner, edge = depth_discontinuities(xy, ranges, jump_m=1.0)
        expected_partner, expected_edge = reference_edges(xy[0].numpy(), ranges[0].numpy(), 1.0)
        assert edge.any() and np.array_equal(partner[0].numpy(), expected_partner)
        assert np.array_equal(edge[0].numpy(), expected_edge)

    def test_masked_points_and_duplicates(self):
        xy = torch.tensor([[[0.5, 0.5], [1.5, 0.5], [1.7, 0.2], [2.5, 0.5]]])  # points 1 and 2 share a pixel
        ranges = torch.tensor([[5.0, 5.0, 50.0, 20.0]])
        partner, edge = depth_discontinuities(xy, ranges)
        assert partner.tolist() == [[-1, 3, -1, -1]] and edge.tolist() == [[False, True, False, True]]
        mask = torch.tensor([[True, False, True, True]])  # now point 2 owns the pixel
        partner, edge = depth_discontinuities(xy, ranges, mask)
        assert partner.tolist() == [[2, -1, -1, 2]] and edge.tolist() == [[True, False, True, True]]

    def test_no_discontinuities_empty_and_all_masked(self):
        xy, _ = grid_points(2)
        partner, edge = depth_discontinuities(xy, torch.full(xy.shape[:2], 7.0))
        assert (partner == -1).all() and not edge.any()
        partner, edge = depth_discontinuities(torch.zeros(2, 0, 2), torch.zeros(2, 0))
        assert partner.shape == (2, 0) and edge.shape == (2, 0)
        _, edge = depth_discontinuities(xy, torch.rand(xy.shape[:2]) * 50, torch.zeros(xy.shape[:2], dtype=torch.bool))
        assert not edge.any()

    def test_negative_and_large_coordinates(self):
        xy = torch.tensor([[[-3.5, 100.5], [-2.5, 100.5]]])
        partner, _ = depth_discontinuities(xy, torch.tensor([[2.0, 9.0]]))
        assert partner.tolist() == [[1, -1]]


class TestEdgeAwareSampling:
    def test_equals_fps_without_discontinuities_or_edge_share(self):
        xy, ranges = grid_points(3)
        fps = farthest_point_sampling(xy, 24)
        assert torch.equal(edge_aware_sampling(xy, 24, torch.full_like(ranges, 4.0)), fps)
        assert torch.equal(edge_aware_sampling(xy, 24, ranges, edge_fraction=0.0), fps)

    def test_coverage_then_pairs_across_the_jumps(self):
        xy, ranges = grid_points(4)
        k, fraction = 24, 0.5
        index = edge_aware_sampling(xy, k, ranges, edge_fraction=fraction)
        num_pairs = int(fraction * k) // 2
        cover = k - 2 * num_pairs
        assert torch.equal(index[:, :cover], farthest_point_sampling(xy, cover))
        assert len(set(index[0].tolist())) == k
        pairs = index[0, cover:].reshape(-1, 2)
        for near, far in pairs.tolist():
            assert ranges[0, far] - ranges[0, near] > 1.0  # the far side of the jump
            assert (xy[0, far] - xy[0, near]).abs().sum() == 1.0  # 4-neighbours
        # the pairs spread along the discontinuity (x = 10) instead of bunching up
        assert pairs.shape[0] == 6 and len({int(xy[0, n, 1]) for n in pairs[:, 0]}) == 6

    @pytest.mark.parametrize("seed", [11, 12, 13])
    @pytest.mark.parametrize(
        ("k", "fraction", "scene"),
        [(12, 0.5, "steps"), (24, 0.25, "steps"), (30, 1.0, "steps"), (12, 0.5, "rough"), (30, 1.0, "rough")],
    )
    def test_against_the_loop_reference(self, seed, k, fraction, scene):
        # pixel centres: distances are exact in float32, so ties (lowest index) must match too. "steps": the grid's
        # jump plus extra steps on every third point; "rough": random ranges on a small grid, discontinuities
        # everywhere, so far sides taken before and slots left over for plain FPS occur as well. Masked points too.
        gen = torch.Generator().manual_seed(seed)
        if scene == "steps":
            xy, ranges = grid_points(seed, fill=0.7)
            ranges[0, ::3] += 4.0 * torch.rand(ranges[0, ::3].shape, generator=gen)
        else:
            xy, ranges = grid_points(seed, height=6, width=8, fill=0.8)
            ranges = 5.0 + 20.0 * torch.rand(ranges.shape, generator=gen)
        mask = torch.rand(xy.shape[:2], generator=gen) > 0.1
        index = edge_aware_sampling(xy, k, ranges, mask, edge_fraction=fraction)
        expected = reference_sampling(xy[0].double().numpy(), ranges[0].double().numpy(), k, fraction, mask[0].numpy())
        assert index[0].tolist() == expected

    def test_runs_out_of_edge_points(self):
        # one discontinuity pair only: the other pair slots go back to farthest point sampling
        xy = torch.tensor([[[0.5, 0.5], [1.5, 0.5], [5.5, 0.5], [9.5, 0.5], [9.5, 5.5], [0.5, 5.5], [4.5, 3.5]]])
        ranges = torch.tensor([[5.0, 20.0, 20.0, 20.0, 20.0, 20.0, 20.0]])
        index = edge_aware_sampling(xy, 6, ranges, edge_fraction=1.0)
        assert index[0, :2].tolist() == [0, 1] and len(set(index[0].tolist())) == 6

    def test_k_larger_than_the_valid_points(self):
        xy, ranges = grid_points(5, height=3, width=4, fill=1.0)
        mask = torch.ones(xy.shape[:2], dtype=torch.bool)
        mask[0, 5:] = False
        index = edge_aware_sampling(xy, 9, ranges, mask, edge_fraction=0.5)
        assert torch.equal(index, farthest_point_sampling(xy, 9, mask))
        assert sorted(index[0, :5].tolist()) == [0, 1, 2, 3, 4] and (index[0, 5:] == index[0, 0]).all()

    def test_empty_and_all_masked(self):
        assert edge_aware_sampling(torch.zeros(2, 0, 2), 3, torch.zeros(2, 0)).tolist() == [[0, 0, 0]] * 2
        xy, ranges = grid_points(6)
        none = torch.zeros(xy.shape[:2], dtype=torch.bool)
        assert (edge_aware_sampling(xy, 4, ranges, none) == 0).all()

    def test_batch_samples_are_independent(self):
        parts = [grid_points(seed, fill=0.9) for seed in (7, 8)]
        num = min(p[0].shape[1] for p in parts)
        xy = torch.cat([p[0][:, :num] for p in parts])
        ranges = torch.cat([p[1][:, :num] for p in parts])
        ranges[1] = 3.0  # the second sample has no discontinuity at all
        together = edge_aware_sampling(xy, 16, ranges, edge_fraction=0.5)
        for b in range(2):
            assert torch.equal(
                together[b], edge_aware_sampling(xy[b : b + 1], 16, ranges[b : b + 1], edge_fraction=0.5)[0]
            )
        assert torch.equal(together[1], farthest_point_sampling(xy[1:], 16)[0])

    def test_real_frame(self, frames):
        frame = frames["000001"]
        valid = frame.correspondences.valid
        rows, cols = torch.nonzero(frame.range_image.mask, as_tuple=True)
        ranges = frame.range_image.data[3, rows, cols][valid][None]
        index = edge_aware_sampling(frame.target_xy, 48, ranges)
        assert len(set(index[0].tolist())) == 48
        pairs = index[0, 36:].reshape(-1, 2)
        assert pairs.shape == (6, 2)
        assert (ranges[0, pairs[:, 1]] - ranges[0, pairs[:, 0]] > 1.0).all()

    def test_strided_inputs(self):
        # batch-major views of point-major storage (e.g. a (M, B, ...) buffer transposed) give the same picks
        parts = [grid_points(seed, fill=0.9) for seed in (7, 8)]
        num = min(p[0].shape[1] for p in parts)
        xy = torch.cat([p[0][:, :num] for p in parts])
        ranges = torch.cat([p[1][:, :num] for p in parts])
        mask = torch.rand(ranges.shape, generator=torch.Generator().manual_seed(0)) > 0.1
        strided = [t.transpose(0, 1).contiguous().transpose(0, 1) for t in (xy, ranges, mask)]
        assert not any(t.is_contiguous() for t in strided)
        expected = edge_aware_sampling(xy, 16, ranges, mask, edge_fraction=0.5)
        assert torch.equal(edge_aware_sampling(strided[0], 16, strided[1], strided[2], edge_fraction=0.5), expected)
        partner, edge = depth_discontinuities(xy, ranges, mask)
        assert edge.any() and all(torch.equal(a, b) for a, b in zip(depth_discontinuities(*strided), (partner, edge)))

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_dtype(self, dtype):
        xy, ranges = grid_points(9)
        expected = edge_aware_sampling(xy, 12, ranges, edge_fraction=0.5)
        assert torch.equal(edge_aware_sampling(xy.to(dtype), 12, ranges.to(dtype), edge_fraction=0.5), expected)

    def test_bad_input(self):
        xy, ranges = grid_points(10)
        with pytest.raises(ValueError, match="k must"):
            edge_aware_sampling(xy, 0, ranges)
        with pytest.raises(ValueError, match="range_m"):
            edge_aware_sampling(xy, 4, ranges[:, :-1])
        with pytest.raises(TypeError, match="range_m"):
            edge_aware_sampling(xy, 4, ranges.long())
        with pytest.raises(ValueError, match="range_xy"):
            edge_aware_sampling(xy[0], 4, ranges)
        with pytest.raises(ValueError, match="edge_fraction"):
            edge_aware_sampling(xy, 4, ranges, edge_fraction=1.5)
        with pytest.raises(ValueError, match="jump_m"):
            edge_aware_sampling(xy, 4, ranges, jump_m=0.0)
        with pytest.raises(ValueError, match="mask"):
            edge_aware_sampling(xy, 4, ranges, torch.ones(1, 3, dtype=torch.bool))
        bad = ranges.clone()
        bad[0, 0] = float("nan")
        with pytest.raises(ValueError, match="range_m"):
            edge_aware_sampling(xy, 4, bad)

    def test_docstrings(self):
        assert doctest.testmod(fuseseg_geo.edge_sampling, raise_on_error=False).failed == 0
