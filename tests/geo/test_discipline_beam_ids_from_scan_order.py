"""beam_ids_from_scan_order: smoke, exceptions, shapes, values against a loop and the real frames, torch.compile.

The reference is the documented rule written as a plain loop over the points: a new beam starts where the azimuth
steps from negative to non-negative between two consecutive points that have one, once the current beam has had a
point in the back half (|azimuth| > 90 deg) since it started. Points without an azimuth (NaN, or on the z axis like
the (0, 0, 0) of a missing return) take the current beam's id and are skipped. On the real KITTI frames the ids
must give 64 beams, top to bottom (docs/paper.md "LiDAR geometry").

There is no gradient case: the ids are integers computed on the host, so inputs that require grad are accepted
and the result carries none.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from fuseseg_geo import beam_ids_from_scan_order


def _loop_reference(xyz: np.ndarray) -> list[int]:
    ids, beam, back_since_start, previous = [], 0, False, math.nan
    for x, y, _ in xyz.astype(np.float64).tolist():
        if not (math.isfinite(x) and math.isfinite(y)) or math.hypot(x, y) == 0:
            ids.append(beam)  # no azimuth: it neither opens nor hides a crossing
            continue
        azimuth = math.atan2(y, x)
        if previous < 0 <= azimuth and back_since_start:
            beam, back_since_start = beam + 1, False
        back_since_start |= abs(azimuth) > math.pi / 2
        ids.append(beam)
        previous = azimuth
    return ids


def _sweep(num_beams: int, points_per_beam: int, seed: int, nan_fraction: float = 0.0) -> np.ndarray:
    """A scan-ordered sweep: every beam turns from just right of the front through the back to just left of it,
    with azimuth jitter (crossing zero just after its start), and optionally points without an azimuth: NaN,
    (0, 0, 0) and (0, 0, z), some of them right at a beam change."""
    rng = np.random.default_rng(seed)
    beams = []
    for b in range(num_beams):
        azimuth = np.linspace(0.002, 2 * math.pi - 0.002, points_per_beam)
        azimuth[:3] = [0.004, -0.003, 0.002]  # jitter around the start: no new beam without the back half
        azimuth[-3:] = 2 * math.pi - np.array([0.003, 0.001, 0.002])  # and non-monotonic before the end
        distance = rng.uniform(2.0, 40.0, points_per_beam)
        z = distance * math.tan(math.radians(2.0 - 0.4 * b))
        beams.append(np.stack([distance * np.cos(azimuth), distance * np.sin(azimuth), z], 1))
    xyz = np.concatenate(beams)
    if nan_fraction:
        without = np.flatnonzero(rng.random(len(xyz)) < nan_fraction)
        xyz[without[0::3]] = np.nan
        xyz[without[1::3]] = 0.0
        xyz[without[2::3], :2] = 0.0
        xyz[2 * points_per_beam - 1] = np.nan  # the last point of beam 1
        xyz[2 * points_per_beam] = 0.0  # the first of beam 2, a missing return
        xyz[3 * points_per_beam] = np.nan  # the first of beam 3
    return xyz


class TestBeamIdsFromScanOrder:
    def test_smoke(self, device: torch.device, dtype: torch.dtype) -> None:
        points = torch.from_numpy(_sweep(3, 40, seed=0)).to(device=device, dtype=dtype)
        ids = beam_ids_from_scan_order(points)
        assert isinstance(ids, torch.Tensor) and ids.dtype == torch.int64 and ids.device.type == device.type
        assert ids.tolist() == _loop_reference(points.cpu().double().numpy())

    @pytest.mark.parametrize("shape", [(5,), (5, 2), (2, 5, 3)])
    def test_exception_shape(self, shape: tuple[int, ...]) -> None:
        with pytest.raises(ValueError, match="points"):
            beam_ids_from_scan_order(np.zeros(shape))

    def test_exception_type(self) -> None:
        with pytest.raises(TypeError, match="points"):
            beam_ids_from_scan_order([[1.0, 0.0, 0.0]])

    @pytest.mark.parametrize("num", [0, 1, 2, 50])
    def test_cardinality(self, num: int, device: torch.device) -> None:
        xyz = _sweep(2, 25, seed=1)[:num]
        from_array = beam_ids_from_scan_order(np.concatenate([xyz, np.ones((num, 1))], 1))  # extra columns ignored
        assert isinstance(from_array, np.ndarray) and from_array.shape == (num,) and from_array.dtype == np.int64
        from_tensor = beam_ids_from_scan_order(torch.from_numpy(xyz).to(device))
        assert from_tensor.shape == (num,) and from_tensor.device.type == device.type
        assert from_tensor.tolist() == from_array.tolist() == _loop_reference(xyz)

    @pytest.mark.parametrize("seed", range(4))
    @pytest.mark.parametrize("nan_fraction", [0.0, 0.05])
    def test_feature_against_loop(self, seed: int, nan_fraction: float, dtype: torch.dtype) -> None:
        xyz = torch.from_numpy(_sweep(6, 60, seed, nan_fraction)).to(dtype)
        ids = beam_ids_from_scan_order(xyz)
        expected = _loop_reference(xyz.double().numpy())
        assert ids.tolist() == expected
        if nan_fraction == 0.0:
            assert expected == np.repeat(np.arange(6), 60).tolist()  # the jitter opened no extra beam

    def test_feature_real_frames(self, frames: dict) -> None:
        for frame in frames.values():
            ids = beam_ids_from_scan_order(frame.points)
            assert ids.tolist() == _loop_reference(frame.points[:, :3])
            assert int(ids.max()) + 1 == 64 and bool(np.all(np.diff(ids) >= 0))
            # Beam 0 is the top beam, beam 63 the bottom one (elevation from the raw coordinates).
            elevation = np.degrees(np.arctan2(frame.points[:, 2], np.hypot(frame.points[:, 0], frame.points[:, 1])))
            assert np.median(elevation[ids == 0]) > 2.0 and np.median(elevation[ids == 63]) < -23.0

    def test_gradcheck_not_differentiable(self) -> None:
        points = torch.from_numpy(_sweep(2, 30, seed=2)).requires_grad_()
        ids = beam_ids_from_scan_order(points)
        assert not ids.requires_grad and ids.tolist() == _loop_reference(points.detach().numpy())

    @pytest.mark.slow
    def test_dynamo(self, device: torch.device) -> None:
        # A host-side (numpy) preprocessing step: it may break the graph, but it must give the same ids compiled.
        torch._dynamo.reset()
        compiled = torch.compile(beam_ids_from_scan_order, backend="eager")
        points = torch.from_numpy(_sweep(3, 30, seed=3)).to(device)
        assert torch.equal(compiled(points), beam_ids_from_scan_order(points))
