import numpy as np
import pytest
import torch

from fuseseg_geo import farthest_point_sampling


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
