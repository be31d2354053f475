"""camera_occlusion_mask: the documented rule (footprint and bracket) against a brute-force reference, window, span
and tolerance edges, masking, bad input, the real KITTI frames and the synthetic scenes' true visibility."""

from __future__ import annotations

import doctest

import numpy as np
import pytest
import torch

import fuseseg_geo.occlusion
from fuseseg_geo import SplineWarp, camera_occlusion_mask

DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA"))]
# Measured with the defaults on 3 frames of SyntheticScenes(seed=11): precision 0.789, recall 0.805 (the footprint
# test alone, the former default: 0.775 / 0.735); experiments/warp_cross_validation.md has 2 x 8 frames. The test
# guards against regressions; 0.9 for both is not reached, see the module docstring.
SYNTHETIC_MIN_PRECISION = 0.76
SYNTHETIC_MIN_RECALL = 0.77


def reference(xy: np.ndarray, depth: np.ndarray, size, valid, rx, ry, rel, tol, sx=0, sy=0) -> np.ndarray:
    """The rule of the docstring, point pair by point pair (brackets: the nearest point on each side)."""
    height, width = size
    col, row = np.floor(xy[..., 0]), np.floor(xy[..., 1])
    inside = valid & (depth > 0) & (col >= 0) & (col < width) & (row >= 0) & (row < height)
    out = np.zeros(depth.shape, dtype=bool)

    def nearest(b: int, where: np.ndarray) -> float:
        return float(depth[b][where].min()) if where.any() else np.inf

    for b in range(depth.shape[0]):
        for i in np.flatnonzero(inside[b]):
            dx, dy, d = col[b] - col[b, i], row[b] - row[b, i], depth[b, i]
            near = inside[b] & (np.abs(dx) <= rx) & (np.abs(dy) <= ry)
            hidden = bool(np.any(d > depth[b][near] * (1 + rel) + tol))
            sides = []
            if sx > 0:
                band = inside[b] & (np.abs(dy) <= ry)
                sides.append((nearest(b, band & (dx < 0) & (dx >= -sx)), nearest(b, band & (dx > 0) & (dx <= sx))))
            if sy > 0:
                band = inside[b] & (np.abs(dx) <= rx)
                sides.append((nearest(b, band & (dy < 0) & (dy >= -sy)), nearest(b, band & (dy > 0) & (dy <= sy))))
            for one, other in sides:
                lo, hi = min(one, other), max(one, other)
                hidden |= bool(np.isfinite(hi) and d > hi * (1 + rel) + tol and hi <= lo * (1 + rel) + tol)
            out[b, i] = hidden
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
        ("radius", "span", "rel", "tol"),
        [
            ((1, 2), (8, 10), 0.2, 0.3),
            ((1, 4), 0, 0.3, 0.3),
            (0, 0, 0.0, 0.0),
            (0, 3, 0.0, 0.0),
            (2, (5, 0), 0.1, 1.0),
            ((3, 1), (0, 4), 0.5, 0),
        ],
    )
    def test_against_reference(self, radius, span, rel, tol):
        xy, depth, mask = random_points(0)
        got = camera_occlusion_mask(
            xy, depth, (30, 50), mask, radius_px=radius, rel_tolerance=rel, abs_tolerance_m=tol, span_px=span
        )
        rx, ry = (radius, radius) if isinstance(radius, int) else radius
        sx, sy = (span, span) if isinstance(span, int) else span
        expected = reference(xy.numpy(), depth.numpy(), (30, 50), mask.numpy(), rx, ry, rel, tol, sx, sy)
        assert got.any() and np.array_equal(got.numpy(), expected)

    def test_bracket_adds_to_the_footprint(self):
        # sparse points: the brackets must find points that the footprint alone does not
        xy, depth, mask = random_points(5, num=120)
        footprint = camera_occlusion_mask(xy, depth, (30, 50), mask, span_px=0)
        both = camera_occlusion_mask(xy, depth, (30, 50), mask)
        assert bool((footprint <= both).all()) and int(both.sum()) > int(footprint.sum())

    def test_window_edges(self):
        # the nearer point at (10, 10); the far point 1 px right and 2 down occludes, 2 right or 3 down does not
        def hidden(dx: float, dy: float) -> bool:
            xy = torch.tensor([[[10.5, 10.5], [10.5 + dx, 10.5 + dy]]])
            return bool(camera_occlusion_mask(xy, torch.tensor([[4.0, 40.0]]), (32, 32))[0, 1])

        assert hidden(1, 2) and hidden(-1, -2) and not hidden(2, 0) and not hidden(0, 3)
        assert hidden(0.99 - 0.5, 2.49)  # pixels count, not sub-pixel distances: floor(10.99) = 10, floor(12.99) = 12

    @pytest.mark.parametrize("vertical", [False, True])
    def test_bracket_edges(self, vertical):
        # a far point between two near ones of one surface, `gap` px from each, along a row or a column
        def hidden(gap: int, other_depth: float = 5.5, offset: int = 0) -> bool:
            steps = [(-gap, offset), (0, 0), (gap, offset)]
            xy = torch.tensor([[[20.5 + (b if vertical else a), 20.5 + (a if vertical else b)] for a, b in steps]])
            return bool(camera_occlusion_mask(xy, torch.tensor([[5.0, 30.0, other_depth]]), (48, 48))[0, 1])

        reach, band = (10, 1) if vertical else (8, 2)  # DEFAULT_OCCLUSION_SPAN_PX, DEFAULT_OCCLUSION_RADIUS_PX
        assert hidden(reach) and not hidden(reach + 1)
        assert hidden(reach, offset=band) and not hidden(reach, offset=band + 1)  # the band across the span
        assert not hidden(reach, other_depth=15.0)  # two different surfaces: a gap between objects, not a hole
        assert not hidden(reach, other_depth=29.0)  # one side does not hide the point

    def test_tolerances(self):
        xy = torch.tensor([[[5.5, 5.5], [5.5, 6.5]]])
        for far, expected in ((10.0 * 1.2 + 0.3 + 1e-3, True), (10.0 * 1.2 + 0.3 - 1e-3, False)):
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

    @pytest.mark.parametrize("scale", [0.5, 0.25, 2.0])
    def test_pixel_scale_gives_the_reference_resolution_answer(self, scale):
        xy, depth, mask = random_points(6, batch=3, num=400, size=(40, 64))
        expected = camera_occlusion_mask(xy, depth, (40, 64), mask)
        scaled = camera_occlusion_mask(
            xy * scale, depth, (round(40 * scale), round(64 * scale)), mask, pixel_scale=scale
        )
        assert expected.any() and torch.equal(scaled, expected)
        # per sample: the second sample at another scale (one image size: only points inside every frame)
        mask = mask & (xy >= 0).all(-1) & (xy[..., 0] < 64 * min(scale, 1.0)) & (xy[..., 1] < 40 * min(scale, 1.0))
        expected = camera_occlusion_mask(xy, depth, (40, 64), mask)
        per = torch.tensor([scale, 1.0, scale])
        size = (round(40 * max(scale, 1.0)), round(64 * max(scale, 1.0)))
        got = camera_occlusion_mask(xy * per[:, None, None], depth, size, mask, pixel_scale=per)
        assert torch.equal(got, expected)
        # without it, a half-size image gets windows twice as wide in angle: more points hidden
        if scale == 0.5:
            wide = camera_occlusion_mask(xy * scale, depth, (20, 32), mask)
            assert int(wide.sum()) > int(expected.sum())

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
        with pytest.raises(ValueError, match="span_px"):
            camera_occlusion_mask(xy, depth, (4, 4), span_px=(8, -1))
        for bad in (0.0, -1.0, float("nan"), torch.tensor([1.0, 0.5])):
            with pytest.raises(ValueError, match="pixel_scale"):
                camera_occlusion_mask(xy, depth, (4, 4), pixel_scale=bad)
        with pytest.raises(TypeError, match="pixel_scale"):
            camera_occlusion_mask(xy, depth, (4, 4), pixel_scale="half")  # type: ignore[arg-type]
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
        # paper: ~0.3 m camera-LiDAR offset; expect a few hundred to a thousand per frame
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
