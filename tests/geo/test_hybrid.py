"""HybridField / SplineWarp(mode="hybrid"): the documented algorithm against a loop reference, exact where known,
the spline far from data, a seamless fade, the cross-validation targets on a real frame, the models and bad input."""

from __future__ import annotations

import doctest

import numpy as np
import pytest
import torch
from hybrid_loops import level_positions_loops

import fuseseg_geo.hybrid
from fuseseg_geo import HybridField, PolyharmonicSpline, SplineWarp, depth_discontinuities, feature_pixel_centres

DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA"))]


def wavy(frame=(8, 12), fill=0.7, seed=0, dtype=torch.float32):
    """Correspondences on a random subset of a frame's pixel centres; source = affine + a wave no 6-point spline
    can follow, so the hybrid and the spline differ."""
    gen = torch.Generator().manual_seed(seed)
    centres = feature_pixel_centres(frame, frame, dtype=dtype)
    keep = torch.rand(len(centres), generator=gen) < fill
    target = centres[keep][None]
    wave = torch.stack([torch.sin(target[..., 1] * 0.5) * 2, torch.cos(target[..., 0] * 0.4) * 3], -1)
    return target, 3.0 * target + 7.0 + wave


def reference_level(field: HybridField, level, frame) -> np.ndarray:
    """The module docstring's algorithm with loops, float64, on the field's own binning: (h * w, 2)."""
    h, w = level
    H, W = frame
    exact = np.zeros((H, W, 2))
    cover = np.zeros((H, W))
    gh, gw = field.exact.shape[-2:]
    exact[: min(H, gh), : min(W, gw)] = field.exact[0, :, :H, :W].double().numpy().transpose(1, 2, 0)
    cover[: min(H, gh), : min(W, gw)] = field.coverage[0, 0, :H, :W].double().numpy()
    centres = feature_pixel_centres(level, frame, dtype=field.weights.dtype)[None]
    spline = field.spline(centres)[0].double().numpy().reshape(h, w, 2)
    return level_positions_loops(exact, cover, spline).reshape(-1, 2)


class TestAlgorithm:
    @pytest.mark.parametrize(
        ("level", "frame"), [((8, 12), (8, 12)), ((8, 3), (8, 12)), ((3, 5), (8, 12)), ((4, 8), (10, 16))]
    )
    def test_against_loop_reference(self, level, frame):
        target, source = wavy()
        warp = SplineWarp(6, mode="hybrid")
        field = warp.fit(target, source)
        got = warp.feature_positions(field, level, frame)[0].double().numpy()
        np.testing.assert_allclose(got, reference_level(field, level, frame), atol=2e-4, rtol=0)

    @pytest.mark.parametrize(
        ("level", "frame"), [((12, 20), (12, 20)), ((12, 5), (12, 20)), ((3, 10), (12, 20)), ((5, 7), (12, 20))]
    )
    def test_shared_pixels_masks_and_outside_points_against_the_reference(self, level, frame):
        # several correspondences per pixel (their mean counts once), masked NaN padding, negative positions and
        # positions beyond the frame: the levels binned from the correspondences follow the grid algorithm
        gen = torch.Generator().manual_seed(1)
        target = torch.rand(1, 400, 2, generator=gen) * torch.tensor([24.0, 14.0]) - 2.0
        source = 3.0 * target + 7.0 + 2.0 * torch.sin(target)
        mask = torch.rand(1, 400, generator=gen) > 0.15
        nan = torch.tensor(float("nan"))
        warp = SplineWarp(8, mode="hybrid")
        field = warp.fit(torch.where(mask[..., None], target, nan), torch.where(mask[..., None], source, nan), mask)
        cells = target[mask].floor()
        cells = cells[(cells >= 0).all(-1)]
        assert len(cells) > len(torch.unique(cells, dim=0)) + 50  # shared pixels
        assert field.coverage.sum() == len(torch.unique(cells, dim=0))
        got = warp.feature_positions(field, level, frame)[0].double().numpy()
        np.testing.assert_allclose(got, reference_level(field, level, frame), atol=2e-4, rtol=0)

    def test_exact_where_known_on_a_real_frame(self, frame):
        warp = SplineWarp(48, mode="hybrid")
        field = warp.fit(frame.target_xy, frame.source_xy)
        torch.testing.assert_close(warp.positions(field, frame.target_xy), frame.source_xy, atol=2e-3, rtol=0)
        # a fully covered feature pixel of a FuseSeg level gets the mean position of the range pixels it covers
        cell = frame.target_xy[0].floor().long()
        linear = cell[:, 1] * 128 + cell[:, 0] // 4
        total = torch.zeros(64 * 128, 2).index_add_(0, linear, frame.source_xy[0])
        count = torch.zeros(64 * 128).index_add_(0, linear, torch.ones(len(linear)))
        full = count == 4
        level = warp.feature_positions(field, (64, 128), (64, 512))[0]
        assert full.sum() > 2000
        torch.testing.assert_close(level[full], total[full] / 4, atol=2e-3, rtol=0)

    def test_far_from_the_data_it_is_the_spline_and_the_fade_has_no_seam(self):
        target, source = wavy((6, 40), fill=1.0)
        left = target[..., 0] < 20  # correspondences in columns 0..19 only
        warp = SplineWarp(8, mode="hybrid")
        field = warp.fit(target, source, left)
        centres = feature_pixel_centres((6, 40), (6, 40))[None]
        residual = (warp.positions(field, centres) - field.spline(centres)).norm(dim=-1).reshape(6, 40)
        assert (residual[:, 23:] == 0).all()  # beyond the kernel's reach: the spline
        # the correction fades over the two columns after the data instead of stopping at the last one
        fade = residual[:, 19:23].mean(0)
        assert fade[0] >= fade[1] > fade[2] > fade[3] == 0 and fade[2] < 0.7 * fade[0]
        # no seam: every step along the fade is well below the correction itself (a cut would step by all of it)
        assert residual[:, 19:23].diff(dim=1).abs().max() < 0.6 * residual[:, 19].max()

    def test_held_out_pixels_get_their_neighbours_correction(self):
        target, source = wavy((8, 24), fill=1.0)
        held = torch.zeros(target.shape[:2], dtype=torch.bool)
        held[0, 5::7] = True
        warp = SplineWarp(6, mode="hybrid")
        hybrid = warp.positions(warp.fit(target, source, ~held), target[:, held[0]])
        spline = SplineWarp(6).fit(target, source, ~held)(target[:, held[0]])
        truth = source[:, held[0]]
        assert (hybrid - truth).norm(dim=-1).median() < 0.3 * (spline - truth).norm(dim=-1).median()

    def test_cross_validation_targets_on_a_real_frame(self, frames):
        # the accuracy bounds at N = 48 on one 80/20 split of frame 000000 (the full table: experiments/)
        frame = frames["000000"]
        valid = frame.correspondences.valid
        num = frame.target_xy.shape[1]
        held = torch.zeros(num, dtype=torch.bool)
        held[torch.randperm(num, generator=torch.Generator().manual_seed(0))[: num // 5]] = True
        rows, cols = torch.nonzero(frame.range_image.mask, as_tuple=True)
        ranges = frame.range_image.data[3, rows, cols]
        edge = depth_discontinuities(frame.correspondences.range_xy[None], ranges[None])[1][0, valid][held]
        errors = {}
        for mode in ("spline", "hybrid"):
            warp = SplineWarp(48, mode=mode)
            field = warp.fit(frame.target_xy, frame.source_xy, (~held)[None])
            errors[mode] = (warp.positions(field, frame.target_xy[:, held]) - frame.source_xy[:, held]).norm(dim=-1)[0]
        assert float(errors["spline"].median()) == pytest.approx(3.4, rel=0.15)
        assert float(errors["hybrid"].median()) < 1.5
        assert float(errors["hybrid"][edge].quantile(0.9)) < 0.7 * float(errors["spline"][edge].quantile(0.9))


class TestField:
    def test_calling_it_gives_the_hybrid_positions(self, frame):
        hybrid = SplineWarp(24, mode="hybrid").fit(frame.target_xy, frame.source_xy)
        spline = SplineWarp(24).fit(frame.target_xy, frame.source_xy)
        assert isinstance(hybrid, HybridField) and isinstance(hybrid, PolyharmonicSpline)
        assert type(hybrid.spline) is PolyharmonicSpline and "grid=" in repr(hybrid)
        query = frame.target_xy[:, :300]
        # code that takes a spline and calls it gets the exact-where-known positions, not the spline part
        assert torch.equal(hybrid(query), hybrid.positions(query))
        torch.testing.assert_close(hybrid(query), frame.source_xy[:, :300], atol=2e-3, rtol=0)
        assert torch.equal(hybrid.spline(query), spline(query))
        assert not torch.allclose(hybrid(query), spline(query), atol=0.5)

    def test_forward_samples_at_the_level_positions(self, frame):
        h, w = 375, 1242
        ys, xs = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
        image = torch.stack([xs, ys])[None]  # colour = own position
        warp = SplineWarp(48, mode="hybrid")
        field = warp.fit(frame.target_xy, frame.source_xy)
        for level in ((64, 512), (64, 128), (64, 32)):
            out = (
                warp(image, field, target_size=level, target_frame_size=(64, 512), source_frame_size=(h, w))[0]
                .permute(1, 2, 0)
                .reshape(-1, 2)
            )
            positions = warp.feature_positions(field, level, (64, 512))[0]
            inside = (positions > 1).all(-1) & (positions[:, 0] < w - 1) & (positions[:, 1] < h - 1)
            assert inside.sum() > 0.5 * len(inside)
            torch.testing.assert_close(out[inside], positions[inside], atol=1e-3, rtol=1e-4)
            assert (out[~inside.logical_or(out.abs().sum(-1) > 0)] == 0).all()

    def test_padded_batch_equals_single_samples(self, frames):
        batch = [frames["000000"], frames["000001"]]
        num = max(f.target_xy.shape[1] for f in batch)
        target, source = torch.full((2, num, 2), float("nan")), torch.full((2, num, 2), float("nan"))
        mask = torch.zeros(2, num, dtype=torch.bool)
        for b, f in enumerate(batch):
            m = f.target_xy.shape[1]
            target[b, :m], source[b, :m], mask[b, :m] = f.target_xy[0], f.source_xy[0], True
        warp = SplineWarp(24, mode="hybrid")
        together = warp.feature_positions(warp.fit(target, source, mask), (64, 64), (64, 512))
        for b, f in enumerate(batch):
            alone = warp.feature_positions(warp.fit(f.target_xy, f.source_xy), (64, 64), (64, 512))
            torch.testing.assert_close(together[b], alone[0], atol=2e-3, rtol=0)

    def test_one_construction_path(self, frame):
        # SplineWarp(mode="hybrid").fit is the constructor on the fitted spline and the correspondences
        warp = SplineWarp(24)
        field = SplineWarp(24, mode="hybrid").fit(frame.target_xy, frame.source_xy)
        built = HybridField(warp.fit(frame.target_xy, frame.source_xy), frame.target_xy, frame.source_xy)
        for level, size in (((64, 128), (64, 512)), ((60, 100), (64, 512)), ((16, 64), (32, 128))):
            assert torch.equal(built.level_positions(level, size), field.level_positions(level, size))
        assert torch.equal(built(frame.target_xy), field(frame.target_xy))
        assert torch.equal(built.exact, field.exact) and torch.equal(built.coverage, field.coverage)

    def test_to_and_detach_keep_the_hybrid(self, frame):
        source = frame.source_xy.clone().requires_grad_()
        field = SplineWarp(24, mode="hybrid").fit(frame.target_xy, source)
        query = frame.target_xy[:, ::7]
        moved = field.to(dtype=torch.float64)
        assert (
            isinstance(moved, HybridField) and moved.weights.dtype == torch.float64 and moved.valid.dtype == torch.bool
        )
        torch.testing.assert_close(moved(query.double()).float(), field(query), atol=1e-4, rtol=0)
        detached = field.detach()
        assert isinstance(detached, HybridField) and not detached(query).requires_grad and field(query).requires_grad
        torch.testing.assert_close(detached(query), field(query).detach(), rtol=1e-5, atol=2e-3)

    def test_fit_does_not_follow_the_callers_buffers(self, frame):
        # the field bins its correspondences when a level is first read: it must have copied them at fit
        target, source = frame.target_xy.clone(), frame.source_xy.clone()
        warp = SplineWarp(24, mode="hybrid")
        expected = warp.feature_positions(warp.fit(target, source), (64, 128), (64, 512))
        field = warp.fit(target, source)
        source.add_(100.0)
        target.mul_(0.5)
        torch.testing.assert_close(warp.feature_positions(field, (64, 128), (64, 512)), expected, rtol=0, atol=0)

    def test_invalid_samples_give_zeros(self):
        target = torch.tensor([[[1.5, 1.5], [2.5, 2.5], [3.5, 3.5]], [[1.5, 1.5], [5.5, 1.5], [1.5, 5.5]]])
        warp = SplineWarp(3, mode="hybrid")
        field = warp.fit(target, 2 * target)
        assert field.valid.tolist() == [False, True]
        assert (warp.positions(field, target)[0] == 0).all()
        out = warp(
            torch.ones(2, 4, 8, 8), field, target_size=(8, 8), target_frame_size=(8, 8), source_frame_size=(16, 16)
        )
        assert (out[0] == 0).all() and out[1].sum() > 0

    def test_grid_outside_or_smaller_than_the_frame(self):
        target, source = wavy((8, 12))
        shifted = target.clone()
        shifted[0, :5] -= 20.0  # negative positions stay out of the grid
        warp = SplineWarp(6, mode="hybrid")
        field = warp.fit(shifted, source)
        assert field.coverage.sum() == target.shape[1] - 5
        assert warp.feature_positions(field, (10, 20), (10, 20)).shape == (1, 200, 2)  # frame larger than the grid
        assert warp.feature_positions(field, (2, 3), (4, 6)).shape == (1, 6, 2)  # smaller: cropped
        far = warp.positions(field, torch.tensor([[[-50.0, 3.0], [100.0, 2.0]]]))
        torch.testing.assert_close(far, field.spline(torch.tensor([[[-50.0, 3.0], [100.0, 2.0]]])))

    def test_gradients(self, frame):
        warp = SplineWarp(24, mode="hybrid")
        source = frame.source_xy.clone().requires_grad_()
        field = warp.fit(frame.target_xy, source)
        features = torch.rand(1, 4, 12, 39, requires_grad=True)
        warp(
            features, field, target_size=(64, 32), target_frame_size=(64, 512), source_frame_size=(375, 1242)
        ).sum().backward()
        assert features.grad is not None and features.grad.abs().sum() > 0
        assert source.grad is not None and source.grad.abs().sum() > 0

    @pytest.mark.parametrize("device", DEVICES)
    def test_device_and_float64(self, device):
        target, source = wavy(dtype=torch.float64)
        warp = SplineWarp(6, mode="hybrid")
        field = warp.fit(target.to(device), source.to(device))
        out = warp.feature_positions(field, (4, 6), (8, 12))
        assert out.dtype == torch.float64 and out.device.type == device
        expected = warp.feature_positions(warp.fit(target.float(), source.float()), (4, 6), (8, 12))
        torch.testing.assert_close(out.float().cpu(), expected, atol=1e-3, rtol=0)

    def test_bad_input(self):
        target, source = wavy()
        field = SplineWarp(6, mode="hybrid").fit(target, source)
        with pytest.raises(TypeError, match=r"HybridField\(spline, target_xy"):
            HybridField.fit(target, source)
        with pytest.raises(ValueError, match="level_size"):
            field.level_positions((0, 4), (8, 12))
        with pytest.raises(ValueError, match="frame_size"):
            field.level_positions((4, 4), (8,))  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="query_xy"):
            field.positions(torch.rand(2, 3, 2))
        with pytest.raises(ValueError, match="source_xy"):
            HybridField(field.spline, target, source[:, 1:])
        with pytest.raises(ValueError, match="mask"):
            HybridField(field.spline, target, source, torch.ones(1, 3, dtype=torch.bool))
        with pytest.raises(TypeError, match="spline must be a fitted PolyharmonicSpline"):
            HybridField(field, target, source)
        # the exchanged layouts hold a spline: a hybrid refuses them rather than export its spline part silently
        with pytest.raises(TypeError, match=r"field.spline.to_tensors\(\)"):
            field.to_tensors()
        with pytest.raises(TypeError, match="spline part"):
            field.to_kornia()

    def test_docstrings(self):
        assert doctest.testmod(fuseseg_geo.hybrid, raise_on_error=False).failed == 0


class TestModels:
    """The hybrid field goes wherever a spline field goes in fuseseg.models (FuseSeg, R-RGB, the export split)."""

    def small_inputs(self):
        gen = torch.Generator().manual_seed(0)
        range_xy = feature_pixel_centres((64, 32), (64, 32))[None]
        image_xy = range_xy * torch.tensor([160 / 32, 64 / 64]) * 0.8 + 5.0 + torch.rand(1, 2048, 2, generator=gen)
        return {
            "range_image": torch.randn(1, 5, 64, 32, generator=gen) * 3,
            "mask": torch.ones(1, 64, 32, dtype=torch.bool),
            "image": torch.rand(1, 3, 64, 160, generator=gen),
            "corr_range_xy": range_xy,
            "corr_image_xy": image_xy,
            "corr_mask": torch.ones(1, 2048, dtype=torch.bool),
        }

    @pytest.mark.filterwarnings("ignore::UserWarning")
    def test_fuseseg_with_a_hybrid_warp(self):
        from fuseseg.models import build_model
        from fuseseg.models.export import graph_inputs, inference_graph, spline_tensors

        model = build_model("fuseseg", num_control_points=24, dropout=0.0, crf=False).eval()
        model.warp = SplineWarp(24, mode="hybrid")
        inputs = self.small_inputs()
        field = model.fit(inputs["corr_range_xy"], inputs["corr_image_xy"], inputs["corr_mask"])
        assert isinstance(field, HybridField)
        plain = inputs["range_image"], inputs["mask"], inputs["image"]
        with torch.no_grad():
            hybrid = model(*plain, field=field)
            spline = model(*plain, field=field.spline)
        assert hybrid.shape == (1, 4, 64, 32) and torch.isfinite(hybrid).all()
        assert not torch.allclose(hybrid, spline)  # the exact positions change the RGB features
        # an exported graph would rebuild the spline part only, so the hybrid model refuses to export ...
        with pytest.raises(ValueError, match="warp_mode='hybrid'"):
            inference_graph(model)
        # ... and the same weights with the paper's warp export and run the spline part exactly
        model.warp = SplineWarp(24)
        with torch.no_grad():
            visible = graph_inputs(model, **inputs)[-1]  # where the batch's correspondences fall
            graph = inference_graph(model)(*plain, *spline_tensors(field.spline), visible)
            masked_spline = model(**inputs, field=field.spline)  # the same masking in eager mode
        torch.testing.assert_close(graph, masked_spline)

    @pytest.mark.filterwarnings("ignore::UserWarning")
    def test_fuseseg_rrgb_with_a_hybrid_warp(self):
        from fuseseg.models import build_model

        model = build_model("fuseseg_rrgb", num_control_points=24, dropout=0.0, crf=False).eval()
        model.warp = SplineWarp(24, mode="hybrid")  # the image is warped at the range view's full resolution
        with torch.no_grad():
            out = model(**self.small_inputs())
        assert out.shape == (1, 4, 64, 32) and torch.isfinite(out).all()
