import numpy as np
import pytest
import torch

from fuseseg_geo import farthest_point_sampling, sampling
from fuseseg_geo.sampling import _farthest_point_sampling


def _reference_fps(points: np.ndarray, k: int, mask: np.ndarray) -> list[int]:
    """Plain numpy FPS with the documented rules (first valid start, lowest index on ties)."""
    valid = np.flatnonzero(mask)
    if valid.size == 0:
        return [0] * k
    picks = [int(valid[0])]
    dist = np.full(len(points), np.inf)
    dist[~mask] = -1
    while len(picks) < min(k, valid.size):
        dist = np.minimum(dist, ((points - points[picks[-1]]) ** 2).sum(1))
        dist[picks] = -1
        dist[~mask] = -1
        picks.append(int(np.argmax(dist)))
    return picks + [picks[0]] * (k - len(picks))


class TestFarthestPointSampling:
    def test_hand_case(self):
        pts = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [10.0, 0.0], [5.0, 0.0]]])
        assert farthest_point_sampling(pts, 4).tolist() == [[0, 2, 3, 1]]

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_against_reference_with_mask(self, dtype):
        gen = torch.Generator().manual_seed(0)
        pts = torch.rand(3, 200, 2, generator=gen, dtype=dtype) * torch.tensor([512.0, 64.0], dtype=dtype)
        mask = torch.rand(3, 200, generator=gen) > 0.3
        pts[~mask] = float("nan")  # masked coordinates are ignored, even NaN
        got = farthest_point_sampling(pts, 24, mask)
        for b in range(3):
            expected = _reference_fps(np.nan_to_num(pts[b].double().numpy()), 24, mask[b].numpy())
            assert got[b].tolist() == expected

    def test_batch_samples_are_independent(self):
        pts = torch.rand(4, 50, 2, generator=torch.Generator().manual_seed(1))
        together = farthest_point_sampling(pts, 10)
        for b in range(4):
            assert torch.equal(together[b], farthest_point_sampling(pts[b : b + 1], 10)[0])

    def test_real_range_coordinates_cover_the_image(self, frames):
        frame = frames["000000"]
        index = farthest_point_sampling(frame.target_xy, 48)
        chosen = frame.target_xy[0, index[0]]
        assert len(set(index[0].tolist())) == 48
        # every correspondence is within the covering radius of the last pick
        nearest = torch.cdist(frame.target_xy[0], chosen).min(1).values
        last = torch.cdist(chosen[-1:], chosen[:-1]).min()
        assert nearest.max() <= last + 1e-4

    def test_fewer_valid_points_than_k(self):
        pts = torch.tensor([[[0.0, 0.0], [3.0, 0.0], [1.0, 0.0], [9.0, 9.0]]])
        mask = torch.tensor([[True, True, True, False]])
        assert farthest_point_sampling(pts, 6, mask).tolist() == [[0, 1, 2, 0, 0, 0]]

    def test_all_masked_and_empty(self):
        pts = torch.rand(2, 5, 2)
        mask = torch.zeros(2, 5, dtype=torch.bool)
        assert farthest_point_sampling(pts, 3, mask).tolist() == [[0, 0, 0], [0, 0, 0]]
        assert farthest_point_sampling(torch.zeros(1, 0, 2), 2).tolist() == [[0, 0]]

    def test_duplicates_are_distinct_indices(self):
        pts = torch.tensor([[[0.0, 0.0], [0.0, 0.0], [5.0, 0.0]]])
        assert farthest_point_sampling(pts, 3).tolist() == [[0, 2, 1]]

    def test_deterministic(self):
        pts = torch.rand(2, 500, 2, generator=torch.Generator().manual_seed(2))
        assert torch.equal(farthest_point_sampling(pts, 30), farthest_point_sampling(pts.clone(), 30))

    def test_bad_input(self):
        with pytest.raises(ValueError, match="k must"):
            farthest_point_sampling(torch.rand(1, 5, 2), 0)
        with pytest.raises(ValueError, match="points"):
            farthest_point_sampling(torch.rand(5, 2), 2)
        with pytest.raises(TypeError, match="points"):
            farthest_point_sampling(torch.ones(1, 5, 2, dtype=torch.int64), 2)
        with pytest.raises(ValueError, match="mask"):
            farthest_point_sampling(torch.rand(1, 5, 2), 2, torch.ones(1, 4, dtype=torch.bool))
        with pytest.raises(TypeError, match="mask"):
            farthest_point_sampling(torch.rand(1, 5, 2), 2, torch.ones(1, 5))
        with pytest.raises(ValueError, match="non-finite"):
            farthest_point_sampling(torch.tensor([[[float("nan"), 0.0]]]), 1)


class TestGridFarthestPointSampling:
    """The CPU grid form against the dense loop: identical picks and identical final state, bit for bit."""

    @staticmethod
    def _both(points: torch.Tensor, k: int, mask: torch.Tensor | None = None):
        valid = torch.ones(points.shape[:2], dtype=torch.bool) if mask is None else mask
        dense = _farthest_point_sampling(points, k, valid, "dense")
        grid = _farthest_point_sampling(points, k, valid, "grid")
        return dense, grid

    def test_real_frames_batched_with_masks(self, frames):
        xy = [f.target_xy[0] for f in frames.values()]
        num = max(len(x) for x in xy)
        points = torch.zeros(len(xy), num, 2)
        mask = torch.zeros(len(xy), num, dtype=torch.bool)
        for b, x in enumerate(xy):
            points[b, : len(x)], mask[b, : len(x)] = x, True
        mask[0, ::7] = False  # holes inside a sample too
        (dense, dense_state), (grid, grid_state) = self._both(points, 384, mask)
        assert torch.equal(dense, grid)
        assert torch.equal(dense_state, grid_state)
        for b in range(len(xy)):  # and the independent reference
            expected = _reference_fps(points[b].double().numpy(), 96, mask[b].numpy())
            assert grid[b, :96].tolist() == expected

    def test_lattice_ties_go_to_the_lowest_index(self):
        # Pixel centres of a shuffled lattice: many equal distances, so the tie rule decides most picks.
        gen = torch.Generator().manual_seed(3)
        ys, xs = torch.meshgrid(torch.arange(40.0), torch.arange(120.0), indexing="ij")
        lattice = torch.stack([xs, ys], -1).reshape(-1, 2) + 0.5
        points = torch.stack([lattice[torch.randperm(len(lattice), generator=gen)] for _ in range(2)])
        (dense, dense_state), (grid, grid_state) = self._both(points, 200)
        assert torch.equal(dense, grid) and torch.equal(dense_state, grid_state)
        expected = _reference_fps(points[1].double().numpy(), 200, np.ones(len(lattice), dtype=bool))
        assert grid[1].tolist() == expected

    @pytest.mark.parametrize("dims", [1, 3])
    @pytest.mark.parametrize("dtype", [torch.float16, torch.float32, torch.float64])
    def test_other_dimensions_and_dtypes(self, dims, dtype):
        points = (torch.rand(3, 3000, dims, generator=torch.Generator().manual_seed(4)) * 100).to(dtype)
        (dense, dense_state), (grid, grid_state) = self._both(points, 64)
        assert torch.equal(dense, grid) and torch.equal(dense_state, grid_state)

    def test_exhausted_duplicates_and_empty_samples(self):
        points = torch.rand(3, 2500, 2, generator=torch.Generator().manual_seed(5)) * 50
        points[1, 1000:] = points[1, 0]  # mostly one point: distance-0 picks once the rest is taken
        mask = torch.ones(3, 2500, dtype=torch.bool)
        mask[0, 30:] = False  # fewer valid points than picks
        mask[2] = False  # none
        (dense, dense_state), (grid, grid_state) = self._both(points, 1200, mask)
        assert torch.equal(dense, grid) and torch.equal(dense_state, grid_state)
        public = farthest_point_sampling(points, 1200, mask)
        assert public[0, :30].unique().numel() == 30 and bool((public[0, 30:] == public[0, 0]).all())
        assert bool((public[2] == 0).all())
        assert public[1].unique().numel() == 1200  # the duplicates are distinct indices

    def test_more_cells_than_16_bit_keys(self, monkeypatch):
        # About one point per cell: past 65535 cells per sample the cells are sorted by wider keys. The skip is
        # exact whatever the cells hold (their boxes are their points'), so the picks cannot show a wrong sort:
        # the table's rows can. The cells are row-major and hold one lattice point each here, so the points in
        # table order climb the lattice's rows.
        monkeypatch.setattr(sampling, "_CELL_POINTS", 1)
        ys, xs = torch.meshgrid(torch.arange(250.0), torch.arange(300.0), indexing="ij")
        lattice = torch.stack([xs, ys], -1).reshape(-1, 2) + 0.5
        points = lattice[torch.randperm(len(lattice), generator=torch.Generator().manual_seed(7))][None]
        columns = [np.ascontiguousarray(c.numpy()) for c in points.unbind(-1)]
        layout = sampling._cell_layout(columns, np.ones((1, len(lattice)), dtype=bool))
        assert layout is not None
        cells, size, order = layout[:3]
        assert cells >= 2**16 and size == 1
        assert bool((np.diff(columns[1].reshape(-1).take(order)) >= 0).all())
        (dense, dense_state), (grid, grid_state) = self._both(points, 60)
        assert torch.equal(dense, grid) and torch.equal(dense_state, grid_state)

    def test_uneven_spread_falls_back_to_dense(self):
        points = torch.zeros(1, 4000, 2)
        points[0, :3999] = torch.rand(3999, 2, generator=torch.Generator().manual_seed(6))
        points[0, 3999] = 1e6  # one far point: every other point in one cell
        (dense, dense_state), (grid, grid_state) = self._both(points, 50)
        assert torch.equal(dense, grid) and torch.equal(dense_state, grid_state)

    def test_public_function_uses_the_same_rule(self, frames):
        xy = frames["000000"].target_xy.expand(2, -1, -1)
        valid = torch.ones(xy.shape[:2], dtype=torch.bool)
        assert torch.equal(farthest_point_sampling(xy, 128), _farthest_point_sampling(xy, 128, valid, "dense")[0])

    def test_bad_method(self):
        with pytest.raises(ValueError, match="method"):
            _farthest_point_sampling(torch.rand(1, 5, 2), 2, torch.ones(1, 5, dtype=torch.bool), "fast")
