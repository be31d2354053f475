"""median_beam_elevations: smoke, exceptions, shapes, values against a per-beam loop and the real frames.

The reference groups the points by beam in a plain loop and takes ``statistics.median`` of the finite elevations
``degrees(atan2(z, hypot(x, y)))``; a beam without finite points is NaN. On the real KITTI frames the 64 medians
fall from about +2.7 deg (beam 0) to about -23.6 deg (beam 63) (docs/paper.md "LiDAR geometry").

There is no gradient case: the result is a numpy array computed on the host, whatever the input.
"""

from __future__ import annotations

import math
import statistics

import numpy as np
import pytest
import torch

from fuseseg_geo import beam_ids_from_scan_order, median_beam_elevations


def _loop_reference(xyz: np.ndarray, ids: np.ndarray) -> list[float]:
    by_beam: dict[int, list[float]] = {}
    for (x, y, z), b in zip(xyz.astype(np.float64).tolist(), ids.tolist()):
        elevation = math.degrees(math.atan2(z, math.hypot(x, y)))
        by_beam.setdefault(b, [])
        if math.isfinite(elevation):
            by_beam[b].append(elevation)
    num_beams = max(by_beam) + 1 if by_beam else 0
    return [statistics.median(by_beam[b]) if by_beam.get(b) else math.nan for b in range(num_beams)]


def _points(num: int, num_beams: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    ids = rng.integers(0, num_beams, num)
    distance = rng.uniform(1.0, 50.0, num)
    azimuth = rng.uniform(-math.pi, math.pi, num)
    elevation = np.radians(3.0 - 0.45 * ids + rng.normal(0.0, 0.3, num))
    xyz = np.stack([distance * np.cos(azimuth), distance * np.sin(azimuth), distance * np.tan(elevation)], 1)
    return xyz, ids


def _assert_equal_with_nan(actual: np.ndarray, expected: list[float], rtol: float = 1e-12) -> None:
    expected_array = np.asarray(expected, dtype=np.float64)
    assert actual.shape == expected_array.shape
    assert np.array_equal(np.isnan(actual), np.isnan(expected_array))
    np.testing.assert_allclose(actual, expected_array, rtol=rtol, atol=1e-9)


class TestMedianBeamElevations:
    def test_smoke(self, device: torch.device, dtype: torch.dtype) -> None:
        xyz, ids = _points(200, 5, seed=0)
        points = torch.from_numpy(xyz).to(device=device, dtype=dtype)
        out = median_beam_elevations(points, torch.from_numpy(ids).to(device))
        assert isinstance(out, np.ndarray) and out.dtype == np.float64 and out.shape == (5,)
        _assert_equal_with_nan(out, _loop_reference(points.cpu().double().numpy(), ids))

    @pytest.mark.parametrize("ids_shape", [(9,), (10, 1), ()])
    def test_exception_beam_ids_shape(self, ids_shape: tuple[int, ...]) -> None:
        with pytest.raises(ValueError, match="beam_ids"):
            median_beam_elevations(np.zeros((10, 3)), np.zeros(ids_shape, dtype=np.int64))

    def test_exception_points(self) -> None:
        with pytest.raises(ValueError, match="points"):
            median_beam_elevations(np.zeros((10, 2)), np.zeros(10, dtype=np.int64))

    def test_exception_negative_beam_ids(self) -> None:
        with pytest.raises(ValueError, match="beam_ids"):
            median_beam_elevations(np.ones((3, 3)), np.array([0, -1, 1]))

    @pytest.mark.parametrize(("num", "num_beams"), [(0, 0), (1, 1), (30, 4), (500, 64)])
    def test_cardinality(self, num: int, num_beams: int) -> None:
        xyz, ids = _points(num, max(num_beams, 1), seed=1)
        assert median_beam_elevations(xyz, ids).shape == ((int(ids.max()) + 1) if num else 0,)

    @pytest.mark.parametrize("seed", range(3))
    def test_feature_against_loop(self, seed: int) -> None:
        xyz, ids = _points(400, 8, seed)
        ids[ids == 3] = 4  # an empty beam in the middle: NaN
        xyz[::17] = np.nan  # non-finite points do not count
        xyz[ids == 6] = np.nan  # nor does a beam of NaN points: NaN too
        out = median_beam_elevations(xyz, ids)
        _assert_equal_with_nan(out, _loop_reference(xyz, ids))
        assert np.isnan(out[[3, 6]]).all() and np.isfinite(np.delete(out, [3, 6])).all()

    def test_feature_real_frames(self, frames: dict) -> None:
        for frame in frames.values():
            ids = beam_ids_from_scan_order(frame.points)
            out = median_beam_elevations(frame.points, ids)
            _assert_equal_with_nan(out, _loop_reference(frame.points[:, :3], ids))
            assert out.shape == (64,) and bool(np.all(np.diff(out) < 0))  # top to bottom
            assert out[0] == pytest.approx(2.7, abs=0.5) and out[63] == pytest.approx(-23.6, abs=0.2)

    def test_gradcheck_not_differentiable(self) -> None:
        xyz, ids = _points(50, 3, seed=4)
        points = torch.from_numpy(xyz).requires_grad_()
        _assert_equal_with_nan(median_beam_elevations(points, torch.from_numpy(ids)), _loop_reference(xyz, ids))

    def test_dynamo(self) -> None:
        # Host-side (numpy) statistics: they may break the graph, but must give the same medians compiled.
        torch._dynamo.reset()
        compiled = torch.compile(median_beam_elevations, backend="eager")
        xyz, ids = _points(80, 4, seed=5)
        points = torch.from_numpy(xyz)
        np.testing.assert_array_equal(compiled(points, torch.from_numpy(ids)), median_beam_elevations(points, ids))
