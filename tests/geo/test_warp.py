import pytest
import torch
import torch.nn.functional as F

from fuseseg_geo import PolyharmonicSpline, SplineWarp, feature_pixel_centres, frame_to_grid

# docs/paper.md "The feature warp": order 1, spline on FPS control points: median image error at the correspondences
PAPER_MEDIAN = {4: 22.0, 24: 9.0, 48: 3.4, 96: 2.0, 192: 1.4, 384: 1.2}


def _identity_field(size: tuple[int, int], batch: int = 1, num: int = 16) -> tuple[SplineWarp, PolyharmonicSpline]:
    h, w = size
    xy = feature_pixel_centres((8, 8), (h, w))[None].expand(batch, -1, -1)
    warp = SplineWarp(num)
    return warp, warp.fit(xy, xy)


class TestRealFrames:
    @pytest.mark.parametrize("num", sorted(PAPER_MEDIAN))
    def test_error_at_the_correspondences_as_facts(self, frame, num):
        warp = SplineWarp(num)
        error = (warp.positions(warp.fit(frame.target_xy, frame.source_xy), frame.target_xy) - frame.source_xy).norm(
            dim=-1
        )
        assert float(error.median()) == pytest.approx(PAPER_MEDIAN[num], rel=0.1)
        if num == 48:
            assert float(error.quantile(0.9)) == pytest.approx(9.0, rel=0.1)

    def test_three_fuseseg_levels_with_one_fit(self, frames):
        batch = [frames["000000"], frames["000001"]]
        num = max(f.target_xy.shape[1] for f in batch)
        target = torch.zeros(2, num, 2)
        source = torch.zeros(2, num, 2)
        mask = torch.zeros(2, num, dtype=torch.bool)
        for b, f in enumerate(batch):
            m = f.target_xy.shape[1]
            target[b, :m], source[b, :m], mask[b, :m] = f.target_xy[0], f.source_xy[0], True
        warp = SplineWarp(48)
        field = warp.fit(target, source, mask)
        for channels, rgb_size, level_size in [
            (32, (47, 156), (64, 128)),
            (96, (24, 78), (64, 64)),
            (1280, (12, 39), (64, 32)),
        ]:
            features = torch.rand(2, channels, *rgb_size)
            out = warp(
                features, field, target_size=level_size, target_frame_size=(64, 512), source_frame_size=(375, 1242)
            )
            assert out.shape == (2, channels, *level_size) and torch.isfinite(out).all()
        # the fit of a padded batch equals each sample's own fit
        for b, f in enumerate(batch):
            alone = warp.fit(f.target_xy, f.source_xy)
            query = f.target_xy[:, :500]
            torch.testing.assert_close(
                warp.positions(field, query.expand(2, -1, -1))[b], alone(query)[0], atol=1e-3, rtol=0
            )

    def test_rgb_image_warped_into_the_range_view_matches_a_direct_lookup(self, frame):
        # an image whose colour encodes its own position: the warp must read back the spline's position
        h, w = 375, 1242
        ys, xs = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
        image = torch.stack([xs, ys])[None]
        warp = SplineWarp(48)
        field = warp.fit(frame.target_xy, frame.source_xy)
        out = warp(image, field, target_size=(64, 512), target_frame_size=(64, 512), source_frame_size=(h, w))
        positions = warp.positions(field, feature_pixel_centres((64, 512), (64, 512))[None]).reshape(64, 512, 2)
        inside = (out[0].abs().sum(0) > 0) & (positions[..., 0] > 1) & (positions[..., 0] < w - 1)
        inside &= (positions[..., 1] > 1) & (positions[..., 1] < h - 1)
        torch.testing.assert_close(out[0].permute(1, 2, 0)[inside], positions[inside], atol=1e-3, rtol=1e-4)


class TestSampling:
    def test_identity_warp_reproduces_the_features(self):
        warp, field = _identity_field((16, 24))
        features = torch.rand(2, 3, 16, 24)
        field = warp.fit(*(feature_pixel_centres((4, 4), (16, 24))[None].expand(2, -1, -1),) * 2)
        torch.testing.assert_close(
            warp(features, field, target_size=(16, 24), target_frame_size=(16, 24), source_frame_size=(16, 24)),
            features,
            atol=1e-5,
            rtol=0,
        )

    def test_scaling_warp_equals_area_sampling_of_the_source(self):
        # target frame (8, 8), source frame (16, 16) = target scaled by 2; source features (16, 16)
        target = feature_pixel_centres((5, 5), (8, 8))[None]
        warp = SplineWarp(25)
        field = warp.fit(target, 2 * target)
        features = torch.rand(1, 2, 16, 16)
        out = warp(features, field, target_size=(8, 8), target_frame_size=(8, 8), source_frame_size=(16, 16))
        # target pixel centre (j + .5, i + .5) -> source (2j + 1, 2i + 1): the corner of 4 source pixels
        expected = F.avg_pool2d(features, 2)
        torch.testing.assert_close(out, expected, atol=1e-5, rtol=0)

    def test_outside_the_source_frame_is_zero(self):
        target = feature_pixel_centres((4, 4), (8, 8))[None]
        warp = SplineWarp(16)
        field = warp.fit(target, target + torch.tensor([6.0, 0.0]))  # shifted right by 6 px
        out = warp(
            torch.ones(1, 1, 8, 8), field, target_size=(8, 8), target_frame_size=(8, 8), source_frame_size=(8, 8)
        )
        assert (out[0, 0, :, :2] == 1).all() and (out[0, 0, :, 2:] == 0).all()

    def test_invalid_field_gives_zeros(self):
        target = torch.tensor([[[1.0, 1.0], [2.0, 2.0], [3.0, 3.0]]]).expand(2, -1, -1).clone()
        target[1] = torch.tensor([[1.0, 1.0], [5.0, 1.0], [1.0, 5.0]])
        warp = SplineWarp(3)
        field = warp.fit(target, target)
        assert field.valid.tolist() == [False, True]
        out = warp(
            torch.ones(2, 4, 8, 8), field, target_size=(8, 8), target_frame_size=(8, 8), source_frame_size=(8, 8)
        )
        assert (out[0] == 0).all() and (out[1] == 1).all()

    def test_no_correspondences(self):
        warp = SplineWarp(8)
        field = warp.fit(torch.zeros(1, 0, 2), torch.zeros(1, 0, 2))
        assert not field.valid.any()
        assert (
            warp(torch.ones(1, 2, 4, 4), field, target_size=(3, 5), target_frame_size=(6, 10), source_frame_size=(4, 4))
            == 0
        ).all()

    def test_reverse_direction_range_features_into_the_image(self, frame):
        warp = SplineWarp(48)
        field = warp.fit(frame.source_xy, frame.target_xy)  # image frame -> range frame
        range_features = torch.ones(1, 8, 64, 128)
        out = warp(
            range_features, field, target_size=(47, 156), target_frame_size=(375, 1242), source_frame_size=(64, 512)
        )
        assert out.shape == (1, 8, 47, 156)
        covered = out[0, 0] > 0
        assert 0.2 < covered.float().mean() < 0.9  # the LiDAR covers the lower part of the image
        assert torch.allclose(out[0][:, covered], torch.ones(()), atol=1e-6)

    def test_1x1_convolution_commutes_with_the_warp(self, frame):
        # bilinear sampling is linear per channel: conv1x1(warp(x)) == warp(conv1x1_without_bias(x)) + bias
        warp = SplineWarp(48)
        field = warp.fit(frame.target_xy, frame.source_xy)
        conv = torch.nn.Conv2d(64, 16, 1)
        features = torch.rand(1, 64, 12, 39)
        after = conv(
            warp(features, field, target_size=(64, 32), target_frame_size=(64, 512), source_frame_size=(375, 1242))
        )
        before = warp(
            F.conv2d(features, conv.weight),
            field,
            target_size=(64, 32),
            target_frame_size=(64, 512),
            source_frame_size=(375, 1242),
        )
        torch.testing.assert_close(after, before + conv.bias[:, None, None], atol=1e-5, rtol=1e-5)

    def test_gradients_reach_the_source_features(self, frame):
        warp = SplineWarp(24)
        field = warp.fit(frame.target_xy, frame.source_xy)
        features = torch.rand(1, 4, 12, 39, requires_grad=True)
        warp(
            features, field, target_size=(64, 32), target_frame_size=(64, 512), source_frame_size=(375, 1242)
        ).sum().backward()
        assert features.grad is not None and features.grad.abs().sum() > 0

    def test_float64_and_non_divisible_sizes(self):
        target = feature_pixel_centres((4, 4), (7, 9), dtype=torch.float64)[None]
        warp = SplineWarp(16)
        field = warp.fit(target, target)
        out = warp(
            torch.rand(1, 2, 7, 9, dtype=torch.float64),
            field,
            target_size=(3, 5),
            target_frame_size=(7, 9),
            source_frame_size=(7, 9),
        )
        assert out.dtype == torch.float64 and out.shape == (1, 2, 3, 5)


class TestConventions:
    def test_feature_pixel_centres(self):
        centres = feature_pixel_centres((2, 4), (64, 512))
        assert centres[:4, 0].tolist() == [64.0, 192.0, 320.0, 448.0] and centres[:4, 1].tolist() == [16.0] * 4

    def test_frame_to_grid_matches_align_corners_false(self):
        grid = frame_to_grid(torch.tensor([[0.0, 0.0], [0.5, 0.5], [10.0, 4.0]]), (4, 10))
        torch.testing.assert_close(grid, torch.tensor([[-1.0, -1.0], [-0.9, -0.75], [1.0, 1.0]]))


class TestBadInput:
    def test_constructor(self):
        for kwargs in ({"num_control_points": 0}, {"order": 0}, {"regularization": -1.0}):
            with pytest.raises(ValueError):
                SplineWarp(**kwargs)

    def test_fit(self):
        warp = SplineWarp(4)
        with pytest.raises(ValueError, match="source_xy"):
            warp.fit(torch.rand(1, 5, 2), torch.rand(1, 4, 2))
        with pytest.raises(TypeError, match="source_xy"):
            warp.fit(torch.rand(1, 5, 2), torch.rand(1, 5, 2, dtype=torch.float64))
        with pytest.raises(ValueError, match="mask"):
            warp.fit(torch.rand(1, 5, 2), torch.rand(1, 5, 2), torch.ones(1, 4, dtype=torch.bool))

    def test_nan_source_positions_are_named_wherever_they_are(self, frame):
        # a NaN image position away from every control point used to pass silently (and poison the hybrid's grid)
        for index in (0, frame.source_xy.shape[1] // 2 + 1):
            source = frame.source_xy.clone()
            source[0, index, 1] = float("nan")
            for mode in ("spline", "hybrid"):
                with pytest.raises(ValueError, match="source_xy holds 1 non-finite"):
                    SplineWarp(48, mode=mode).fit(frame.target_xy, source)
        mask = torch.ones(frame.target_xy.shape[:2], dtype=torch.bool)
        mask[0, 5] = False
        source = frame.source_xy.clone()
        source[0, 5] = float("nan")
        assert SplineWarp(48).fit(frame.target_xy, source, mask).valid.all()  # masked: ignored

    def test_forward(self):
        warp, field = _identity_field((8, 8))
        with pytest.raises(ValueError, match="source"):
            warp(torch.rand(2, 3, 8, 8), field, target_size=(8, 8), target_frame_size=(8, 8), source_frame_size=(8, 8))
        with pytest.raises(ValueError, match="target_size"):
            warp(torch.rand(1, 3, 8, 8), field, target_size=(0, 8), target_frame_size=(8, 8), source_frame_size=(8, 8))
        with pytest.raises(ValueError, match="frame_size"):
            warp(torch.rand(1, 3, 8, 8), field, target_size=(8, 8), target_frame_size=(8,), source_frame_size=(8, 8))
        with pytest.raises(TypeError, match="needs source_frame_size"):
            warp(torch.rand(1, 3, 8, 8), field, target_size=(8, 8), target_frame_size=(8, 8))
        with pytest.raises(TypeError, match="as keywords"):
            warp(torch.rand(1, 3, 8, 8), field, (8, 8), (8, 8), target_frame_size=(8, 8))
        with pytest.raises(ValueError, match="source is on meta"):
            warp(torch.empty(1, 3, 8, 8, device="meta"), field, target_size=(8, 8), target_frame_size=(8, 8),
                 source_frame_size=(8, 8))  # fmt: skip

    def test_positional_sizes_still_work_with_a_warning(self):
        warp, field = _identity_field((8, 8))
        features = torch.rand(1, 3, 8, 8)
        with pytest.warns(FutureWarning, match="as keywords"):
            old = warp(features, field, (4, 4), (8, 8), (8, 8))
        assert torch.equal(old, warp(features, field, target_size=(4, 4), target_frame_size=(8, 8),
                                     source_frame_size=(8, 8)))  # fmt: skip


class TestOptions:
    """sampler / occlusion / mode: the paper's defaults, what each option needs, and its bad input."""

    @staticmethod
    def extras(frame):
        valid = frame.correspondences.valid
        rows, cols = torch.nonzero(frame.range_image.mask, as_tuple=True)
        return frame.correspondences.depth[valid][None], frame.range_image.data[3, rows, cols][valid][None]

    def test_defaults_are_the_paper(self, frame):
        warp = SplineWarp()
        assert (warp.sampler, warp.occlusion, warp.mode, warp.num_control_points) == ("fps", "keep", "spline", 48)
        depth, ranges = self.extras(frame)
        field = warp.fit(frame.target_xy, frame.source_xy)
        assert type(field) is PolyharmonicSpline  # the export path rebuilds exactly this class
        with_extras = warp.fit(frame.target_xy, frame.source_xy, depth=depth, target_range=ranges)
        assert torch.equal(field.centers, with_extras.centers) and torch.equal(field.weights, with_extras.weights)
        assert "sampler" not in repr(warp) and "mode='hybrid'" in repr(SplineWarp(mode="hybrid"))

    @pytest.mark.parametrize("sampler", ["fps", "edge_aware"])
    @pytest.mark.parametrize("occlusion", ["keep", "drop"])
    @pytest.mark.parametrize("mode", ["spline", "hybrid"])
    def test_every_combination_warps_the_three_levels(self, frames, sampler, occlusion, mode):
        frame = frames["000001"]
        depth, ranges = self.extras(frame)
        warp = SplineWarp(48, sampler=sampler, occlusion=occlusion, mode=mode)
        field = warp.fit(frame.target_xy, frame.source_xy, depth=depth, target_range=ranges)
        for rgb_size, level in (((47, 156), (64, 128)), ((24, 78), (64, 64)), ((12, 39), (64, 32))):
            out = warp(
                torch.rand(1, 8, *rgb_size),
                field,
                target_size=level,
                target_frame_size=(64, 512),
                source_frame_size=(375, 1242),
            )
            assert out.shape == (1, 8, *level) and torch.isfinite(out).all() and out.abs().sum() > 0
        positions = warp.positions(field, frame.target_xy)
        error = (positions - frame.source_xy).norm(dim=-1)
        assert float(error.median()) < (0.01 if mode == "hybrid" and occlusion == "keep" else 5.0)

    def test_drop_leaves_the_occluded_out_of_the_control_points(self, frame):
        depth, _ = self.extras(frame)
        warp = SplineWarp(96, occlusion="drop")
        occluded = warp.occluded(frame.source_xy, depth)
        assert occluded.sum() > 100
        field = warp.fit(frame.target_xy, frame.source_xy, depth=depth)
        kept = SplineWarp(96).fit(frame.target_xy, frame.source_xy, ~occluded)
        assert torch.equal(field.centers, kept.centers)
        hybrid = SplineWarp(96, occlusion="drop", mode="hybrid").fit(frame.target_xy, frame.source_xy, depth=depth)
        assert int(hybrid.coverage.sum()) == frame.target_xy.shape[1] - int(occluded.sum())

    def test_all_but_the_nearest_occluded(self):
        # a cluster of far points behind one near point: dropping leaves a single control point, an invalid field
        gen = torch.Generator().manual_seed(0)
        target = torch.rand(1, 30, 2, generator=gen) * 8
        # image pixels (20..21, 22..26) around the near point at (21, 24): all within its (1, 2) footprint
        source = torch.rand(1, 30, 2, generator=gen) * torch.tensor([2.0, 4.5]) + torch.tensor([20.0, 22.2])
        source[0, 7] = torch.tensor([21.5, 24.5])
        depth = torch.full((1, 30), 40.0)
        depth[0, 7] = 5.0
        warp = SplineWarp(8, occlusion="drop", mode="hybrid")
        assert warp.occluded(source, depth).sum() == 29
        field = warp.fit(target, source, depth=depth)
        assert not field.valid.any() and int(field.coverage.sum()) == 1
        assert (
            warp(
                torch.ones(1, 2, 8, 8), field, target_size=(4, 4), target_frame_size=(8, 8), source_frame_size=(32, 32)
            )
            == 0
        ).all()

    def test_edge_aware_without_discontinuities_is_fps(self, frame):
        warp = SplineWarp(48, sampler="edge_aware")
        flat = torch.full(frame.target_xy.shape[:2], 10.0)
        index, _ = warp.select_control_points(frame.target_xy, target_range=flat)
        assert torch.equal(index, SplineWarp(48).select_control_points(frame.target_xy)[0])

    def test_edge_aware_with_more_points_than_correspondences(self):
        target = torch.tensor([[[0.5, 0.5], [1.5, 0.5], [0.5, 1.5], [1.5, 1.5], [3.5, 3.5]]])
        ranges = torch.tensor([[5.0, 20.0, 5.0, 20.0, 20.0]])
        warp = SplineWarp(12, sampler="edge_aware", edge_fraction=0.5)
        index, slot_valid = warp.select_control_points(target, target_range=ranges)
        assert sorted(index[0, :5].tolist()) == [0, 1, 2, 3, 4] and slot_valid[0].sum() == 5
        assert warp.fit(target, 2 * target, target_range=ranges).valid.all()

    def test_no_correspondences_in_every_mode(self):
        for mode in ("spline", "hybrid"):
            warp = SplineWarp(8, sampler="edge_aware", occlusion="drop", mode=mode)
            field = warp.fit(torch.zeros(1, 0, 2), torch.zeros(1, 0, 2), depth=torch.zeros(1, 0),
                             target_range=torch.zeros(1, 0))  # fmt: skip
            assert not field.valid.any()
            assert (
                warp(
                    torch.ones(1, 2, 4, 4),
                    field,
                    target_size=(3, 5),
                    target_frame_size=(6, 10),
                    source_frame_size=(4, 4),
                )
                == 0
            ).all()

    def test_bad_input_names_the_argument(self):
        for kwargs, name in (
            ({"sampler": "random"}, "sampler"),
            ({"occlusion": "mask"}, "occlusion"),
            ({"mode": "exact"}, "mode"),
            ({"edge_fraction": 2.0}, "edge_fraction"),
            ({"jump_m": -1.0}, "jump_m"),
            ({"occlusion_radius_px": (1, 2, 3)}, "occlusion_radius_px"),
        ):
            with pytest.raises(ValueError, match=name):
                SplineWarp(**kwargs)
        target, source = torch.rand(1, 6, 2) * 8, torch.rand(1, 6, 2) * 8
        with pytest.raises(ValueError, match="depth"):
            SplineWarp(4, occlusion="drop").fit(target, source)
        with pytest.raises(ValueError, match="target_range"):
            SplineWarp(4, sampler="edge_aware").fit(target, source)
        with pytest.raises(ValueError, match="depth"):
            SplineWarp(4, occlusion="drop").fit(target, source, depth=torch.rand(1, 5))
        with pytest.raises(TypeError, match="target_range"):
            SplineWarp(4, sampler="edge_aware").fit(target, source, target_range=torch.ones(1, 6, dtype=torch.long))
        with pytest.raises(ValueError, match="target_range"):
            SplineWarp(4, sampler="edge_aware").fit(target, source, target_range=torch.full((1, 6), float("nan")))
        broken = target.clone()
        broken[0, 2, 1] = float("nan")
        for sampler in ("fps", "edge_aware"):
            with pytest.raises(ValueError, match="target_xy holds 1 non-finite"):
                SplineWarp(4, sampler=sampler).fit(broken, source, target_range=torch.ones(1, 6))
        mask = torch.ones(1, 6, dtype=torch.bool)
        mask[0, 2] = False  # masked out: accepted
        assert SplineWarp(4).fit(broken, source, mask).valid.all()
        with pytest.raises(ValueError, match="pixel_scale"):
            SplineWarp(4, occlusion="drop").fit(target, source, depth=torch.ones(1, 6), pixel_scale=0.0)

    def test_target_size_not_dividing_the_frame(self, frame):
        # spline: any size; hybrid: adaptive-pooling footprints (tests/geo/test_hybrid.py checks their values)
        for mode in ("spline", "hybrid"):
            warp = SplineWarp(24, mode=mode)
            field = warp.fit(frame.target_xy, frame.source_xy)
            out = warp(
                torch.rand(1, 3, 12, 39),
                field,
                target_size=(60, 100),
                target_frame_size=(64, 512),
                source_frame_size=(375, 1242),
            )
            assert out.shape == (1, 3, 60, 100) and torch.isfinite(out).all()


class TestVisibility:
    def test_masks_the_extrapolated_range_pixels(self, frame):
        # range pixels whose point is outside the image get features from the spline's extrapolation; the
        # visibility mask is false exactly there (at the full resolution: the in-image correspondences)
        corr = frame.correspondences
        warp = SplineWarp(48)
        field = warp.fit(frame.target_xy, frame.source_xy)
        out = warp(torch.ones(1, 1, 47, 156), field, target_size=(64, 512), target_frame_size=(64, 512),
                   source_frame_size=(375, 1242))[0, 0]  # fmt: skip
        seen = warp.visibility(frame.target_xy, (64, 512), (64, 512))[0]
        has_point = torch.zeros(64, 512, dtype=torch.bool)
        cells = corr.range_xy.long()
        has_point[cells[:, 1], cells[:, 0]] = True
        extrapolated = has_point & ~seen & (out > 0)
        assert extrapolated.sum() > 0.01 * has_point.sum()  # without the mask they would get features
        assert (seen <= has_point).all()
        hybrid = SplineWarp(48, mode="hybrid").fit(frame.target_xy, frame.source_xy)
        assert torch.equal(
            warp.visibility(hybrid, (64, 128), (64, 512)), warp.visibility(frame.target_xy, (64, 128), (64, 512))
        )
        with pytest.raises(TypeError, match="control points"):
            warp.visibility(field, (64, 128), (64, 512))


class TestLevelCache:
    @pytest.mark.parametrize("mode", ["spline", "hybrid"])
    def test_each_distinct_level_is_evaluated_once(self, frame, mode, monkeypatch):
        field = SplineWarp(48, mode=mode).fit(frame.target_xy, frame.source_xy)
        calls = []
        evaluate = type(field)._level_positions

        def counted(self, *args):
            calls.append(args)
            return evaluate(self, *args)

        monkeypatch.setattr(type(field), "_level_positions", counted)
        features = torch.rand(1, 4, 12, 39)
        warp = SplineWarp(48)
        outs = [warp(features, field, target_size=size, target_frame_size=(64, 512), source_frame_size=(375, 1242))
                for size in ((64, 128), (64, 64), (64, 128), (64, 64))]  # fmt: skip
        assert len(calls) == 2 and torch.equal(outs[0], outs[2]) and torch.equal(outs[1], outs[3])
        monkeypatch.undo()
        # the cached levels are the uncached ones (the hybrid pools a coarser level from a finer: float rounding)
        fresh = SplineWarp(48, mode=mode).fit(frame.target_xy, frame.source_xy)
        torch.testing.assert_close(
            fresh.level_positions((64, 64), (64, 512)), field.level_positions((64, 64), (64, 512)), atol=1e-3, rtol=0
        )
        with torch.no_grad():  # another autograd mode is another entry
            field.level_positions((64, 64), (64, 512))
        assert len(field._levels) == 3
