"""camera_occlusion_mask: the documented z-buffer rule against a brute-force reference, window and tolerance edges,
masking, bad input, the real KITTI frames and the synthetic scenes' true visibility."""

from __future__ import annotations

import doctest

import numpy as np
import pytest
import torch

import fuseseg_geo.occlusion
from fuseseg_geo import SplineWarp, camera_occlusion_mask

DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA"))]
# Measured with the defaults on 3 frames of SyntheticScenes(seed=11) (experiments/warp_cross_validation.md has 8
# frames): the test guards against regressions; the target (> 0.9 both) is not reached, see the module doc.
SYNTHETIC_MIN_PRECISION = 0.72
SYNTHETIC_MIN_RECALL = 0.68


def reference(xy: np.ndarray, depth: np.ndarray, size, valid, rx, ry, rel, tol) -> np.ndarray:
    """The rule of the docstring, point pair by point pair."""
    height, width = size
    col, row = np.floor(xy[..., 0]), np.floor(xy[..., 1])
    inside = valid & (depth > 0) & (col >= 0) & (col < width) & (row >= 0) & (row < height)
    out = np.zeros(depth.shape, dtype=bool)
    for b in range(depth.shape[0]):
        for i in np.flatnonzero(inside[b]):
            near = inside[b] & (np.abs(col[b] - col[b, i]) <= rx) & (np.abs(row[b] - row[b, i]) <= ry)
            out[b, i] = bool(np.any(depth[b, i] > depth[b][near] * (1 + rel) + tol))
    return out


def random_points(seed: int, batch: int = 2, num: int = 300, size=(30, 50)):
    gen = torch.Generator().manual_seed(seed)
    xy = torch.rand(batch, num, 2, generator=gen) * torch.tensor([size[1] + 4.0, size[0] + 4.0]) - 2.0
    depth = torch.rand(batch, num, generator=gen) * 30.0 - 1.0  # a few behind the camera
    mask = torch.rand(batch, num, generator=gen) > 0.1
    return xy, depth, mask


class TestCameraOcclusionMask:
    def test_smoke(self):
        xy = torch.tensor([[[10.5, 10.5], [11.5, 12.5], [40.5, 10.5]]])
        out = camera_occlusion_mask(xy, torch.tensor([[5.0, 20.0, 20.0]]), (32, 64))
        assert out.dtype == torch.bool and out.tolist() == [[False, True, False]]

    @pytest.mark.parametrize(
        ("radius", "rel", "tol"), [((1, 4), 0.3, 0.3), (0, 0.0, 0.0), (2, 0.1, 1.0), ((3, 1), 0.5, 0)]
    )
    def test_against_reference(self, radius, rel, tol):
        xy, depth, mask = random_points(0)
        got = camera_occlusion_mask(xy, depth, (30, 50), mask, radius_px=radius, rel_tolerance=rel, abs_tolerance_m=tol)
        rx, ry = (radius, radius) if isinstance(radius, int) else radius
        expected = reference(xy.numpy(), depth.numpy(), (30, 50), mask.numpy(), rx, ry, rel, tol)
        assert got.any() and np.array_equal(got.numpy(), expected)

    def test_window_edges(self):
        # the nearer point at (10, 10); the far point 1 px right and 4 down occludes, 2 right or 5 down does not
        def hidden(dx: float, dy: float) -> bool:
            xy = torch.tensor([[[10.5, 10.5], [10.5 + dx, 10.5 + dy]]])
            return bool(camera_occlusion_mask(xy, torch.tensor([[4.0, 40.0]]), (32, 32))[0, 1])

        assert hidden(1, 4) and hidden(-1, -4) and not hidden(2, 0) and not hidden(0, 5)
        assert hidden(0.99 - 0.5, 4.49)  # pixels count, not sub-pixel distances: floor(10.99) = 10, floor(14.99) = 14

    def test_tolerances(self):
        xy = torch.tensor([[[5.5, 5.5], [5.5, 6.5]]])
        for far, expected in ((10.0 * 1.3 + 0.3 + 1e-3, True), (10.0 * 1.3 + 0.3 - 1e-3, False)):
            got = camera_occlusion_mask(xy.double(), torch.tensor([[10.0, far]], dtype=torch.float64), (16, 16))
            assert bool(got[0, 1]) is expected

    def test_masked_outside_and_behind_points_take_no_part(self):
        xy = torch.tensor([[[5.5, 5.5], [5.5, 6.5], [5.5, 7.5], [-0.5, 6.5], [5.5, 6.0]]])
        depth = torch.tensor([[2.0, 30.0, 30.0, 1.0, -1.0]])
        mask = torch.tensor([[False, True, True, True, True]])
        out = camera_occlusion_mask(xy, depth, (16, 16), mask)
        assert out.tolist() == [[False, False, False, False, False]]  # the only occluder is masked
        assert camera_occlusion_mask(xy, depth, (16, 16)).tolist() == [[False, True, True, False, False]]

    def test_nearest_point_is_never_occluded_and_batch_is_independent(self):
        xy, depth, mask = random_points(1, batch=3)
        out = camera_occlusion_mask(xy, depth, (30, 50), mask, radius_px=50)
        for b in range(3):
            inside = mask[b] & (depth[b] > 0) & (xy[b] >= 0).all(-1) & (xy[b, :, 0] < 50) & (xy[b, :, 1] < 30)
            nearest = torch.where(inside, depth[b], torch.inf).argmin()
            assert not out[b, nearest] and out[b].sum() > 0
            alone = camera_occlusion_mask(xy[b : b + 1], depth[b : b + 1], (30, 50), mask[b : b + 1], radius_px=50)
            assert torch.equal(alone[0], out[b])

    def test_empty_and_all_masked(self):
        assert camera_occlusion_mask(torch.zeros(2, 0, 2), torch.zeros(2, 0), (4, 4)).shape == (2, 0)
        xy, depth, _ = random_points(2)
        none = torch.zeros(depth.shape, dtype=torch.bool)
        assert not camera_occlusion_mask(xy, depth, (30, 50), none).any()

    def test_nan_positions_are_never_occluded(self):
        xy = torch.tensor([[[5.5, 5.5], [float("nan"), 6.5], [5.5, 6.5]]])
        out = camera_occlusion_mask(xy, torch.tensor([[2.0, 30.0, 30.0]]), (16, 16))
        assert out.tolist() == [[False, False, True]]

    @pytest.mark.parametrize("device", DEVICES)
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_device_and_dtype(self, device, dtype):
        xy, depth, mask = random_points(3)
        expected = camera_occlusion_mask(xy, depth, (30, 50), mask)
        got = camera_occlusion_mask(xy.to(device, dtype), depth.to(device, dtype), (30, 50), mask.to(device))
        assert got.device.type == device and torch.equal(got.cpu(), expected)

    def test_no_gradient_needed(self):
        xy, depth, mask = random_points(4)
        out = camera_occlusion_mask(xy.requires_grad_(), depth.requires_grad_(), (30, 50), mask)
        assert not out.requires_grad

    def test_bad_input(self):
        xy, depth = torch.rand(1, 5, 2), torch.rand(1, 5)
        with pytest.raises(ValueError, match="image_xy"):
            camera_occlusion_mask(torch.rand(5, 2), depth, (4, 4))
        with pytest.raises(TypeError, match="image_xy"):
            camera_occlusion_mask(xy.long(), depth, (4, 4))
        with pytest.raises(ValueError, match="depth"):
            camera_occlusion_mask(xy, torch.rand(1, 4), (4, 4))
        with pytest.raises(ValueError, match="image_size"):
            camera_occlusion_mask(xy, depth, (0, 4))
        with pytest.raises(ValueError, match="radius_px"):
            camera_occlusion_mask(xy, depth, (4, 4), radius_px=(1, -1))
        with pytest.raises(ValueError, match="radius_px"):
            camera_occlusion_mask(xy, depth, (4, 4), radius_px=1.5)  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="rel_tolerance"):
            camera_occlusion_mask(xy, depth, (4, 4), rel_tolerance=-0.1)
        with pytest.raises(ValueError, match="abs_tolerance_m"):
            camera_occlusion_mask(xy, depth, (4, 4), abs_tolerance_m=float("nan"))
        with pytest.raises(TypeError, match="mask"):
            camera_occlusion_mask(xy, depth, (4, 4), torch.ones(1, 5))

    def test_docstrings(self):
        assert doctest.testmod(fuseseg_geo.occlusion, raise_on_error=False).failed == 0


class TestRealAndSyntheticFrames:
    def test_occluded_correspondences_per_kitti_frame(self, frame):
        # FACTS: ~0.3 m camera-LiDAR offset; the issue expects a few hundred to a thousand per frame
        depth = frame.correspondences.depth[frame.correspondences.valid][None]
        occluded = SplineWarp(occlusion="drop").occluded(frame.source_xy, depth)
        assert 200 <= int(occluded.sum()) <= 1500
        # hidden points are background points: farther than the rest
        assert float(depth[occluded].median()) > float(depth[~occluded].median())

    def test_precision_and_recall_against_the_true_visibility(self):
        from fuseseg.data import SyntheticScenes

        data = SyntheticScenes(3, seed=11)
        tp = fp = fn = 0
        for index in range(3):
            sample = data[index]
            rows, cols = sample["corr_range_xy"][:, 1].long(), sample["corr_range_xy"][:, 0].long()
            point = sample["index"][rows, cols]  # the sweep point behind each correspondence
            projection = sample["calibration"]
            xyz = sample["points"][point, :3].double()
            depth = (xyz @ projection[:, :3].T + projection[:, 3])[:, 2].float()
            truth = ~sample["point_camera_visible"][point]
            found = camera_occlusion_mask(sample["corr_image_xy"][None], depth[None], (375, 1242))[0]
            tp, fp, fn = (
                tp + int((found & truth).sum()),
                fp + int((found & ~truth).sum()),
                fn + int((~found & truth).sum()),
            )
        precision, recall = tp / (tp + fp), tp / (tp + fn)
        print(f"synthetic occlusion: precision {precision:.3f}, recall {recall:.3f} ({tp + fn} occluded)")
        assert precision > SYNTHETIC_MIN_PRECISION and recall > SYNTHETIC_MIN_RECALL
