import numpy as np
import pytest
import torch

from fuseseg_geo import beam_ids_from_scan_order, median_beam_elevations
from fuseseg_geo.beams import scan_order_beam_ids


def _turns(num_beams: int, per_beam: int, jitter: float = 0.0, seed: int = 0) -> np.ndarray:
    """Points of ``num_beams`` full turns in KITTI order (azimuth 0 -> +180 -> -180 -> 0), beam b at z = -b."""
    rng = np.random.default_rng(seed)
    azimuth = np.linspace(0.0, 2 * np.pi, per_beam, endpoint=False) + 1e-3
    azimuth = np.where(azimuth > np.pi, azimuth - 2 * np.pi, azimuth)
    rows = []
    for b in range(num_beams):
        a = azimuth + rng.normal(0.0, jitter, per_beam)
        rows.append(np.stack([10 * np.cos(a), 10 * np.sin(a), np.full(per_beam, -0.1 * b)], 1))
    return np.concatenate(rows).astype(np.float32)


class TestBeamIdsFromScanOrder:
    def test_real_frames_have_64_decreasing_beams(self, frame):
        ids = beam_ids_from_scan_order(frame.points)
        assert ids.dtype == np.int64 and ids.shape == (frame.points.shape[0],)
        assert ids.max() + 1 == 64 and np.all(np.diff(ids) >= 0)
        elevation = median_beam_elevations(frame.points, ids)
        assert np.all(np.diff(elevation) < 0)
        # paper: beam 0 about +2.7 deg, beam 63 about -23.6 deg (median elevation seen from the origin)
        assert elevation[0] == pytest.approx(2.7, abs=0.5) and elevation[-1] == pytest.approx(-23.6, abs=0.3)

    def test_synthetic_turns(self):
        points = _turns(5, 400)
        expected = np.repeat(np.arange(5), 400)
        np.testing.assert_array_equal(beam_ids_from_scan_order(points), expected)

    def test_azimuth_jitter_at_the_crossing_opens_no_beam(self):
        points = _turns(3, 2000, jitter=2e-3)  # crosses 0 back and forth at the start of each turn
        np.testing.assert_array_equal(beam_ids_from_scan_order(points), np.repeat(np.arange(3), 2000))

    def test_tensor_in_tensor_out(self):
        points = torch.from_numpy(_turns(2, 100))
        ids = beam_ids_from_scan_order(points)
        assert isinstance(ids, torch.Tensor) and ids.dtype == torch.int64
        assert ids.tolist() == [0] * 100 + [1] * 100

    def test_point_zero_is_a_point_like_any_other(self):
        ids = beam_ids_from_scan_order(_turns(2, 50))
        assert ids[0] == 0 and (ids == 0).sum() == 50

    def test_empty_and_single(self):
        assert beam_ids_from_scan_order(np.zeros((0, 4), np.float32)).shape == (0,)
        assert beam_ids_from_scan_order(np.ones((1, 3))).tolist() == [0]

    def test_nan_points_keep_the_beam_they_sit_in(self):
        points = _turns(2, 100)
        points[[10, 150]] = np.nan
        np.testing.assert_array_equal(beam_ids_from_scan_order(points), np.repeat([0, 1], 100))

    def test_shuffled_points_give_garbage_beams(self, frames):
        points = frames["000000"].points[np.random.default_rng(0).permutation(len(frames["000000"].points))]
        assert beam_ids_from_scan_order(points).max() + 1 > 1000

    @pytest.mark.parametrize("shape", [(10,), (10, 2)])
    def test_bad_shape(self, shape):
        with pytest.raises(ValueError, match="points"):
            beam_ids_from_scan_order(np.zeros(shape))

    def test_bad_type(self):
        with pytest.raises(TypeError, match="points"):
            beam_ids_from_scan_order([[0.0, 0.0, 0.0]])


class TestNoReturnPoints:
    def test_zero_points_open_no_beam(self):
        points = _turns(3, 200)
        holes = [5, 199, 200, 333, 599]  # 199 | 200 straddle the start of beam 1
        points[holes] = 0.0  # (0, 0, 0): "no return"
        ids = beam_ids_from_scan_order(points)
        keep = np.setdiff1d(np.arange(600), holes)
        np.testing.assert_array_equal(ids[keep], np.repeat(np.arange(3), 200)[keep])
        assert ids.max() == 2

    def test_kitti_sweep_with_no_returns_keeps_64_beams(self, frames):
        points = frames["000001"].points.copy()
        holes = np.random.default_rng(0).choice(len(points), 10, replace=False)
        expected = beam_ids_from_scan_order(points)
        points[holes, :3] = 0.0
        ids = beam_ids_from_scan_order(points)
        assert ids.max() + 1 == 64
        keep = np.setdiff1d(np.arange(len(points)), holes)
        np.testing.assert_array_equal(ids[keep], expected[keep])

    def test_concatenated_sweeps_count_from_zero_each(self, frames):
        a, b = frames["000000"].points, frames["000001"].points
        both = np.concatenate([a, b])
        azimuth = torch.from_numpy(np.arctan2(both[:, 1], both[:, 0]).astype(np.float64))
        ids = scan_order_beam_ids(azimuth, torch.ones(len(both), dtype=torch.bool), torch.tensor([0, len(a)]))
        np.testing.assert_array_equal(ids[: len(a)].numpy(), beam_ids_from_scan_order(a))
        np.testing.assert_array_equal(ids[len(a) :].numpy(), beam_ids_from_scan_order(b))
