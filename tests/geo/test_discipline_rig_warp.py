"""RigWarp (fit / forward / warp_cameras) and RigField: smoke, exceptions, shapes, closed form, gradients, compile.

Reference, in closed form: every camera ``k`` maps the target frame affinely to its image,
``source = A_k target + b_k``. A polyharmonic spline has an affine part and reproduces that map exactly (orders 1
and 2, with any three non-collinear control points); the hybrid does where each footprint of a level is fully
covered by correspondences or holds none (it averages the exact positions of the covered target pixels). The
features of camera ``k`` are a linear ramp of the source position, ``F = alpha_k x + beta_k y + gamma_k`` at the
feature-pixel centres, which bilinear sampling reproduces exactly between them. So each warped camera is the ramp
at ``A_k p + b_k`` for the target feature-pixel centres ``p`` (zero where that leaves the source frame); a camera
sees a target feature pixel when a valid correspondence lies in its block; the merge is the mean over the cameras
that see a pixel, zero where none does.

Gradients reach the features and the source positions (float64 gradcheck, spline and hybrid). The visibility is
piecewise constant in the target positions (a boolean), stated by its own case.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fuseseg_geo import PolyharmonicSpline, RigField, RigWarp, SplineWarp

FRAME = (8, 32)  # target frame (H_t, W_t), e.g. a range image
SOURCE = (48, 80)  # the cameras' image frame (H_s, W_s)
FEATURES = (12, 20)  # feature map over the source frame: 4 x 4 source pixels per feature pixel


def _affine(k: int) -> tuple[np.ndarray, np.ndarray]:
    """Camera ``k``'s map target -> source; it keeps the target frame inside the hull of the feature centres,
    ``[2, 78] x [2, 46]`` of the source frame."""
    a = np.array([[1.5, 0.3], [0.1, 2.5]]) + 0.05 * k * np.array([[1.0, -1.0], [0.5, 0.0]])
    return a, np.array([10.0 + 4.0 * k, 6.0 - k])


def _ramp(k: int, channels: int) -> np.ndarray:
    """``(channels, 3)`` coefficients ``(alpha, beta, gamma)`` of camera ``k``'s feature ramps."""
    rng = np.random.default_rng(100 + k)
    return np.stack(
        [rng.uniform(-0.05, 0.05, channels), rng.uniform(-0.05, 0.05, channels), rng.uniform(-1, 1, channels)], 1
    )


def _features(batch: int, cameras: int, channels: int) -> np.ndarray:
    height, width = FEATURES
    rows, cols = np.mgrid[0:height, 0:width]
    x, y = (cols + 0.5) * SOURCE[1] / width, (rows + 0.5) * SOURCE[0] / height
    out = np.zeros((batch, cameras, channels, height, width))
    for k in range(cameras):
        coefficients = _ramp(k, channels)
        out[:, k] = (
            coefficients[:, 0, None, None] * x + coefficients[:, 1, None, None] * y + coefficients[:, 2, None, None]
        )
    return out


def _correspondences(batch: int, cameras: int, num: int, seed: int = 0, dense: bool = False):
    """Per (sample, camera) ``num`` slots at target-pixel centres; camera ``k`` sees a band of columns (bands of
    neighbouring cameras overlap), a ragged number of them valid. ``dense``: every pixel of the band once, all
    valid (``num`` must be the band's size). Returns numpy target, source, mask."""
    rng = np.random.default_rng(seed)
    height, width = FRAME
    target = np.zeros((batch, cameras, num, 2))
    source = np.zeros_like(target)
    mask = np.zeros((batch, cameras, num), bool)
    for b in range(batch):
        for k in range(cameras):
            lo = (k * width) // (cameras + 1)
            hi = min(width, lo + 2 * width // (cameras + 1))
            if dense:
                assert num == (hi - lo) * height
                cells = rng.permutation(num)
            else:
                cells = rng.choice((hi - lo) * height, num, replace=(hi - lo) * height < num)
            target[b, k] = np.stack([lo + cells % (hi - lo), cells // (hi - lo)], 1) + 0.5
            a, t = _affine(k)
            source[b, k] = target[b, k] @ a.T + t
            mask[b, k] = True if dense else rng.random(num) < 0.8
            mask[b, k, :3] = True
    return target, source, mask


def _centres(level: tuple[int, int]) -> np.ndarray:
    """``(h, w, 2)`` target-frame centres of the pixels of a target feature map ``(h, w)``."""
    r, c = np.mgrid[0 : level[0], 0 : level[1]]
    return np.stack([(c + 0.5) * FRAME[1] / level[1], (r + 0.5) * FRAME[0] / level[0]], -1)


def _expected(target: np.ndarray, mask: np.ndarray, channels: int, level: tuple[int, int], shift: float = 0.0):
    """Closed-form warped cameras ``(B, K, C, h, w)``, visibility ``(B, K, h, w)`` and merge ``(B, C, h, w)``."""
    batch, cameras = mask.shape[:2]
    rows, cols = level
    p = _centres(level)
    warped = np.zeros((batch, cameras, channels, rows, cols))
    visible = np.zeros((batch, cameras, rows, cols), bool)
    for k in range(cameras):
        a, t = _affine(k)
        s = p @ a.T + t + np.array([shift, 0.0])
        inside = (s[..., 0] >= 0) & (s[..., 0] < SOURCE[1]) & (s[..., 1] >= 0) & (s[..., 1] < SOURCE[0])
        coefficients = _ramp(k, channels)
        ramp = coefficients[:, 0, None, None] * s[..., 0] + coefficients[:, 1, None, None] * s[..., 1]
        warped[:, k] = np.where(inside, ramp + coefficients[:, 2, None, None], 0.0)
        for b in range(batch):
            xy = target[b, k][mask[b, k]]
            visible[b, k, (xy[:, 1] * rows / FRAME[0]).astype(int), (xy[:, 0] * cols / FRAME[1]).astype(int)] = True
    seen = visible.sum(1)
    merged = (warped * visible[:, :, None]).sum(1) / np.maximum(seen, 1)[:, None]
    return warped, visible, merged


def _tensors(*arrays: np.ndarray, dtype: torch.dtype = torch.float64, device: torch.device | None = None):
    return tuple(torch.from_numpy(a).to(device, torch.bool if a.dtype == bool else dtype) for a in arrays)


def _sizes(level: tuple[int, int]) -> dict:
    return {"target_size": level, "target_frame_size": FRAME, "source_frame_size": SOURCE}


class TestRigWarp:
    def test_smoke(self, device: torch.device, dtype: torch.dtype) -> None:
        target, source, mask = _tensors(*_correspondences(2, 3, 24), dtype=dtype, device=device)
        rig_warp = RigWarp(num_control_points=8)
        field = rig_warp.fit(target, source, mask)
        assert isinstance(field, RigField) and field.batch_size == 2 and field.num_cameras == 3
        assert field.valid.shape == (2, 3) and bool(field.valid.all())
        features = torch.rand(2, 3, 4, *FEATURES, device=device, dtype=dtype)
        merged, visible = rig_warp(features, field, **_sizes((4, 16)))
        assert merged.shape == (2, 4, 4, 16) and merged.dtype == dtype and merged.device.type == device.type
        assert visible.shape == (2, 3, 4, 16) and visible.dtype == torch.bool
        warped, _ = rig_warp.warp_cameras(features, field, **_sizes((4, 16)))
        assert warped.shape == (2, 3, 4, 4, 16)

    def test_exception_constructor(self) -> None:
        with pytest.raises(TypeError, match="not both"):
            RigWarp(SplineWarp(4), order=2)
        with pytest.raises(TypeError, match="warp"):
            RigWarp("spline")
        with pytest.raises(ValueError, match="num_control_points"):
            RigWarp(num_control_points=0)
        with pytest.raises(ValueError, match="mode"):
            RigWarp(mode="nearest")

    @pytest.mark.parametrize(
        ("change", "name"),
        [
            ({"target_xy": torch.rand(2, 5, 2)}, "target_xy"),
            ({"target_xy": torch.rand(1, 2, 5, 3)}, "target_xy"),
            ({"target_xy": torch.ones(1, 2, 5, 2, dtype=torch.int64)}, "target_xy"),
            ({"source_xy": torch.rand(1, 2, 4, 2)}, "source_xy"),
            ({"source_xy": torch.rand(1, 2, 5, 2, dtype=torch.float64)}, "source_xy"),
            ({"source_xy": torch.full((1, 2, 5, 2), float("nan"))}, "source_xy"),
            ({"mask": torch.ones(1, 2, 4, dtype=torch.bool)}, "mask"),
            ({"mask": torch.ones(1, 5, dtype=torch.bool)}, "mask"),
            ({"depth": torch.ones(1, 2, 4)}, "depth"),
            ({"target_range": torch.ones(2, 5)}, "target_range"),
            ({"pixel_scale": torch.ones(1, 3)}, "pixel_scale"),
        ],
    )
    def test_exception_fit(self, change: dict, name: str) -> None:
        args = {"target_xy": torch.rand(1, 2, 5, 2) * 8, "source_xy": torch.rand(1, 2, 5, 2) * 8, **change}
        with pytest.raises((ValueError, TypeError), match=name):
            RigWarp(num_control_points=4).fit(**args)

    def test_exception_fit_options_need_their_inputs(self) -> None:
        target, source = torch.rand(1, 2, 5, 2) * 8, torch.rand(1, 2, 5, 2) * 8
        with pytest.raises(ValueError, match="depth"):
            RigWarp(num_control_points=4, occlusion="drop").fit(target, source)
        with pytest.raises(ValueError, match="target_range"):
            RigWarp(num_control_points=4, sampler="edge_aware").fit(target, source)

    @pytest.mark.parametrize(
        ("change", "error", "name"),
        [
            ({"features": torch.rand(1, 3, 1, 8, 8)}, ValueError, "features"),
            ({"features": torch.rand(2, 1, 8, 8)}, ValueError, "features"),
            ({"field": "field"}, TypeError, "RigField"),
            ({"target_size": (0, 4)}, ValueError, "target_size"),
            ({"target_frame_size": (8,)}, ValueError, "target_frame_size"),
            ({"source_frame_size": [(8, 8)] * 3}, ValueError, "source_frame_size"),
            ({"source_frame_size": [(8, 8), (8, -1)]}, ValueError, r"source_frame_size\[1\]"),
            ({"source_frame_size": (8, 8.5)}, ValueError, "source_frame_size"),
        ],
    )
    def test_exception_forward(self, change: dict, error: type, name: str) -> None:
        rig_warp = RigWarp(num_control_points=4)
        field = rig_warp.fit(torch.rand(1, 2, 5, 2) * 8, torch.rand(1, 2, 5, 2) * 8)
        sizes = {"target_size": (4, 4), "target_frame_size": (8, 8), "source_frame_size": (8, 8)}
        args = {"features": torch.rand(1, 2, 1, 8, 8), "field": field, **sizes, **change}
        with pytest.raises(error, match=name):
            rig_warp(**args)
        with pytest.raises(error, match=name):
            rig_warp.warp_cameras(**args)

    def test_exception_sizes_are_keywords(self) -> None:
        rig_warp = RigWarp(num_control_points=4)
        field = rig_warp.fit(torch.rand(1, 2, 5, 2) * 8, torch.rand(1, 2, 5, 2) * 8)
        with pytest.raises(TypeError):
            rig_warp(torch.rand(1, 2, 1, 8, 8), field, (4, 4), (8, 8), (8, 8))

    @pytest.mark.parametrize("batch", [1, 2])
    @pytest.mark.parametrize("cameras", [1, 3])
    @pytest.mark.parametrize("num", [3, 20])
    @pytest.mark.parametrize("channels", [1, 4])
    def test_cardinality(self, batch: int, cameras: int, num: int, channels: int, device: torch.device) -> None:
        target, source, mask = _tensors(*_correspondences(batch, cameras, num, seed=num), dtype=torch.float32)
        rig_warp = RigWarp(num_control_points=6)
        field = rig_warp.fit(target.to(device), source.to(device), mask.to(device))
        features = torch.rand(batch, cameras, channels, *FEATURES, device=device)
        for level in ((8, 32), (4, 16), (2, 8)):
            merged, visible = rig_warp(features, field, **_sizes(level))
            assert merged.shape == (batch, channels, *level) and visible.shape == (batch, cameras, *level)
            warped, again = rig_warp.warp_cameras(features, field, **_sizes(level))
            assert warped.shape == (batch, cameras, channels, *level) and torch.equal(visible, again)
        assert field.valid.shape == (batch, cameras) and field.visibility((4, 16), FRAME).shape == (
            batch,
            cameras,
            4,
            16,
        )
        for k in range(cameras):
            spline = field.camera(k)
            assert isinstance(spline, PolyharmonicSpline) and spline.centers.shape[0] == batch

    def test_cardinality_degenerate_cameras(self) -> None:
        # Documented: a camera with fewer than 3 correspondences in a sample is an invalid pair with zero
        # features, visible nowhere (even where its correspondences fall); one with none is visible nowhere. No
        # correspondences at all (M = 0) gives invalid pairs everywhere and a zero merge.
        target, source, mask = _tensors(*_correspondences(2, 3, 10, seed=3), dtype=torch.float32)
        mask[0, 1] = False
        mask[1, 2] = False
        mask[1, 2, :2] = True
        rig_warp = RigWarp(num_control_points=5)
        field = rig_warp.fit(target, source, mask)
        assert field.valid.tolist() == [[True, False, True], [True, True, False]]
        features = torch.rand(2, 3, 2, *FEATURES) + 1.0
        warped, visible = rig_warp.warp_cameras(features, field, **_sizes(FRAME))
        assert (warped[0, 1] == 0).all() and (warped[1, 2] == 0).all() and (warped[0, 0] != 0).any()
        assert not visible[0, 1].any() and not visible[1, 2].any()
        assert (visible[0, 0] | visible[0, 2]).any() and (visible[1, 0] | visible[1, 1]).any()
        merged, _ = rig_warp(features, field, **_sizes(FRAME))
        # the mean over the cameras that see a pixel
        seen = visible.sum(1, keepdim=True)
        mean = (warped * visible[:, :, None]).sum(1) / seen.clamp_min(1)
        torch.testing.assert_close(merged, mean)
        empty = rig_warp.fit(torch.zeros(2, 3, 0, 2), torch.zeros(2, 3, 0, 2))
        assert not empty.valid.any()
        merged, visible = rig_warp(features, empty, **_sizes((4, 16)))
        assert (merged == 0).all() and not visible.any()

    def test_feature_an_invalid_pair_does_not_dilute_the_merge(self) -> None:
        target, source, mask = _tensors(*_correspondences(1, 2, 10, seed=3))
        target[0, 1], source[0, 1] = target[0, 0], source[0, 0]  # camera 1 sees camera 0's pixels ...
        mask[0, 1] = False
        mask[0, 1, :2] = True  # ... but only two of them: no field
        rig_warp = RigWarp(num_control_points=5)
        field = rig_warp.fit(target, source, mask)
        assert field.valid.tolist() == [[True, False]]
        features = torch.ones(1, 2, 1, *FEATURES, dtype=torch.float64)
        merged, visible = rig_warp(features, field, **_sizes(FRAME))
        alone, _ = rig_warp.warp_cameras(features, field, **_sizes(FRAME))
        # camera 1's two correspondences fall on pixels camera 0 sees; without a field, camera 1 sees none of them
        cols, rows = target[0, 1, :2].floor().long().T  # the level is the target frame: one pixel per pixel
        assert visible[0, 0, rows, cols].all() and not visible[0, 1].any()
        seen = visible[0, 0]  # only camera 0 has features to give
        torch.testing.assert_close(merged[0][:, seen], alone[0, 0][:, seen])

    @pytest.mark.parametrize("mode", ["spline", "hybrid"])
    @pytest.mark.parametrize("order", [1, 2])
    @pytest.mark.parametrize("level", [FRAME, (4, 16), (2, 8)])
    def test_feature_closed_form(
        self, mode: str, order: int, level: tuple[int, int], dtype: torch.dtype, tolerance: object
    ) -> None:
        # The hybrid averages the exact positions of the covered target pixels of a footprint: it reproduces the
        # map where every footprint is fully covered or empty (dense bands of whole blocks); the spline anywhere.
        dense = mode == "hybrid"
        target_np, source_np, mask_np = _correspondences(2, 3, 128 if dense else 40, seed=order, dense=dense)
        target, source, mask = _tensors(target_np, source_np, mask_np, dtype=dtype)
        features = _tensors(_features(2, 3, 3), dtype=dtype)[0]
        rig_warp = RigWarp(num_control_points=12, order=order, mode=mode)
        field = rig_warp.fit(target, source, mask)
        warped, visible = rig_warp.warp_cameras(features, field, **_sizes(level))
        merged, merged_visible = rig_warp(features, field, **_sizes(level))
        expected_warped, expected_visible, expected_merged = _expected(target_np, mask_np, 3, level)
        assert expected_visible.any() and not expected_visible.all() and (expected_visible.sum(1) == 2).any()
        np.testing.assert_array_equal(visible.numpy(), expected_visible)
        assert torch.equal(merged_visible, visible)
        rtol, atol = tolerance(dtype)
        # The ramps reach ~5: a float32 fit's positions move them by ~1e-4; half-precision features are rounded
        # on input and output (two roundings at that magnitude).
        scale = float(np.abs(expected_warped).max())
        atol = max(atol, 1e-9 if dtype == torch.float64 else 2e-4, 2 * scale * torch.finfo(dtype).eps)
        torch.testing.assert_close(warped.double(), torch.from_numpy(expected_warped), rtol=rtol, atol=atol)
        torch.testing.assert_close(merged.double(), torch.from_numpy(expected_merged), rtol=rtol, atol=atol)

    def test_feature_positions_leaving_the_source_frame_give_zero(self) -> None:
        shift = 40.0  # moves part of every camera's view past the right edge of its image
        target_np, source_np, mask_np = _correspondences(1, 3, 40, seed=5)
        target, source, mask = _tensors(target_np, source_np + np.array([shift, 0.0]), mask_np)
        features = _tensors(_features(1, 3, 2))[0]
        rig_warp = RigWarp(num_control_points=12)
        warped, _ = rig_warp.warp_cameras(features, rig_warp.fit(target, source, mask), **_sizes((4, 16)))
        expected, _, _ = _expected(target_np, mask_np, 2, (4, 16), shift=shift)
        assert (expected == 0).any() and (expected != 0).any()
        # Between the last feature centre (x = 78) and the edge (80) sampling clamps to the border feature, which
        # the ramp does not model: those pixels are left out.
        x = np.stack([(_centres((4, 16)) @ a.T + t)[..., 0] + shift for a, t in map(_affine, range(3))])
        rim = (x > SOURCE[1] - SOURCE[1] / FEATURES[1] / 2) & (x < SOURCE[1])
        assert rim.any()
        keep = torch.from_numpy(~rim)[None, :, None].expand_as(warped)
        torch.testing.assert_close(warped[keep], torch.from_numpy(expected)[keep], rtol=1e-7, atol=1e-9)

    def test_feature_per_camera_source_sizes(self) -> None:
        # One camera reported at another size: its positions are read in that frame, the others' are unchanged
        # (two samples: the sizes follow the cameras, not the flattened pairs).
        target_np, source_np, mask_np = _correspondences(2, 3, 30, seed=6)
        target, source, mask = _tensors(target_np, source_np, mask_np)
        features = _tensors(_features(2, 3, 1))[0]
        rig_warp = RigWarp(num_control_points=10)
        field = rig_warp.fit(target, source, mask)
        sizes = {"target_size": (4, 16), "target_frame_size": FRAME}
        same, _ = rig_warp.warp_cameras(features, field, source_frame_size=[SOURCE] * 3, **sizes)
        mixed, _ = rig_warp.warp_cameras(features, field, source_frame_size=[SOURCE, SOURCE, (96, 160)], **sizes)
        expected, _, _ = _expected(target_np, mask_np, 1, (4, 16))
        torch.testing.assert_close(same, torch.from_numpy(expected), rtol=1e-7, atol=1e-9)
        assert torch.equal(mixed[:, :2], same[:, :2])
        # in a frame twice as large the same feature map covers twice the extent: the ramp at half the position
        a, t = _affine(2)
        s = _centres((4, 16)) @ a.T + t
        coefficients = _ramp(2, 1)[0]
        half = coefficients[0] * s[..., 0] / 2 + coefficients[1] * s[..., 1] / 2 + coefficients[2]
        for b in range(2):
            torch.testing.assert_close(mixed[b, 2, 0], torch.from_numpy(half), rtol=1e-7, atol=1e-9)

    @pytest.mark.parametrize("option", ["occlusion", "edge_aware"])
    def test_feature_options_equal_single_camera_fits(self, option: str) -> None:
        # With positions off the affine map (so that the fit depends on which points it keeps), every pair's field
        # equals the single-camera warp fitted on that pair alone: depth and a per-camera pixel_scale for
        # occlusion="drop", the range for sampler="edge_aware".
        target_np, source_np, mask_np = _correspondences(2, 3, 60, seed=12)
        rng = np.random.default_rng(13)
        target, source, mask = _tensors(target_np, source_np + rng.normal(0, 2, source_np.shape), mask_np)
        depth = torch.from_numpy(rng.choice([5.0, 20.0], mask_np.shape) + rng.uniform(-0.1, 0.1, mask_np.shape))
        if option == "occlusion":
            options, extras = {"occlusion": "drop"}, {"depth": depth}
            scale = torch.tensor([[0.5, 1.0, 2.0], [1.0, 1.5, 0.7]], dtype=torch.float64)
        else:
            options, extras = {"sampler": "edge_aware"}, {"target_range": depth}
            scale = torch.ones(2, 3, dtype=torch.float64)
        field = RigWarp(num_control_points=10, **options).fit(target, source, mask, pixel_scale=scale, **extras)
        plain = RigWarp(num_control_points=10).fit(target, source, mask)
        query = torch.rand(2, 9, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(2)) * 8
        assert float((field.camera(0)(query) - plain.camera(0)(query)).abs().max()) > 0.1  # the option matters
        for b in range(2):
            for k in range(3):
                m = mask[b, k]
                alone = SplineWarp(10, **options).fit(
                    target[b, k][m][None],
                    source[b, k][m][None],
                    pixel_scale=float(scale[b, k]),
                    **{name: value[b, k][m][None] for name, value in extras.items()},
                )
                torch.testing.assert_close(field.camera(k)(query)[b], alone(query[b : b + 1])[0], rtol=1e-9, atol=1e-9)

    def test_feature_rig_field(self) -> None:
        target_np, source_np, mask_np = _correspondences(2, 3, 30, seed=8)
        target, source, mask = _tensors(target_np, source_np, mask_np)
        field = RigWarp(num_control_points=10, order=2).fit(target, source, mask)
        query = torch.rand(2, 7, 2, dtype=torch.float64) * torch.tensor([FRAME[1], FRAME[0]])
        for k in range(3):
            a, t = _affine(k)
            expected = query.numpy() @ a.T + t
            torch.testing.assert_close(field.camera(k)(query), torch.from_numpy(expected), rtol=1e-9, atol=1e-9)
        flat = SplineWarp.visibility(target.flatten(0, 1), (4, 16), FRAME, mask.flatten(0, 1))
        assert torch.equal(field.visibility((4, 16), FRAME), flat.view(2, 3, 4, 16))

    def test_exception_rig_field(self) -> None:
        field = RigWarp(num_control_points=4).fit(torch.rand(1, 2, 5, 2) * 8, torch.rand(1, 2, 5, 2) * 8)
        spline, target, mask = field.field, field.target_xy, field.mask
        with pytest.raises(ValueError, match="num_cameras"):
            RigField(spline, 3, target, mask)
        with pytest.raises(ValueError, match="num_cameras"):
            RigField(spline, 0, target, mask)
        with pytest.raises(ValueError, match="target_xy"):
            RigField(spline, 2, target[:1], mask)
        with pytest.raises(ValueError, match="mask"):
            RigField(spline, 2, target, mask[:, :3])
        with pytest.raises(IndexError, match="camera index 2"):
            field.camera(2)
        with pytest.raises(ValueError, match="level_size"):
            field.visibility((0, 4), (8, 8))
        with pytest.raises(ValueError, match="frame_size"):
            field.visibility((4, 4), (8,))

    @pytest.mark.parametrize("mode", ["spline", "hybrid"])
    def test_gradcheck(self, mode: str) -> None:
        target_np, source_np, mask_np = _correspondences(1, 2, 6, seed=9)
        target, source, mask = _tensors(target_np, source_np, mask_np)
        source = (source + torch.rand_like(source, generator=torch.Generator().manual_seed(0)) * 0.3).requires_grad_()
        features = torch.rand(1, 2, 2, *FEATURES, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
        features.requires_grad_()
        rig_warp = RigWarp(num_control_points=6, mode=mode)

        def warp(feats: torch.Tensor, src: torch.Tensor) -> torch.Tensor:
            return rig_warp(feats, rig_warp.fit(target, src, mask), **_sizes((4, 16)))[0]

        assert torch.autograd.gradcheck(warp, (features, source), fast_mode=True)

    def test_gradcheck_visibility_is_piecewise_constant(self) -> None:
        target, source, mask = _tensors(*_correspondences(1, 2, 10, seed=10))
        target.requires_grad_()
        rig_warp = RigWarp(num_control_points=6)
        field = rig_warp.fit(target, source, mask)
        merged, visible = rig_warp(torch.rand(1, 2, 1, *FEATURES, dtype=torch.float64), field, **_sizes((4, 16)))
        assert not visible.requires_grad and merged.requires_grad  # the field itself depends on target_xy

    @pytest.mark.parametrize("mode", ["spline", pytest.param("hybrid", marks=pytest.mark.slow)])
    def test_dynamo(self, mode: str, device: torch.device) -> None:
        target, source, mask = _tensors(*_correspondences(2, 3, 30, seed=11), dtype=torch.float32, device=device)
        features = torch.rand(2, 3, 2, *FEATURES, device=device)
        rig_warp = RigWarp(num_control_points=8, mode=mode)

        def fit_and_warp(
            t: torch.Tensor, s: torch.Tensor, m: torch.Tensor, f: torch.Tensor
        ) -> tuple[torch.Tensor, ...]:
            return rig_warp(f, rig_warp.fit(t, s, m), **_sizes((4, 16)))

        torch._dynamo.reset()
        compiled = torch.compile(fit_and_warp, fullgraph=True, backend="aot_eager")
        got, expected = compiled(target, source, mask, features), fit_and_warp(target, source, mask, features)
        torch.testing.assert_close(got[0], expected[0], rtol=1e-5, atol=1e-5)
        assert torch.equal(got[1], expected[1])
