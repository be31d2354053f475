"""FuseSeg and FuseSeg R-RGB: shapes and parameter counts on the real KITTI frame, the one fit per batch, squeeze
before warp, gradients through the warp, other widths and sensors, the warp options and what their fit derives from
the inputs, bad input."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from fuseseg.models import FuseSeg, MobileNetV2, SqueezeSeg, build_model
from fuseseg.models.export import spline_tensors
from fuseseg.models.fuseseg import correspondence_depth, correspondence_range
from fuseseg_geo import HybridField, LidarCameraCalibration, PolyharmonicSpline, RangeProjector, SplineWarp, samples

INPUTS = ("range_image", "mask", "image", "corr_range_xy", "corr_image_xy", "corr_mask")
SQUEEZESEG = 906_340
MOBILENET_FEATURES = 2_223_872
FUSION_EXTRA = 16 * 32 + 32 * 96 + 64 * 1280  # the RGB input channels of fire3, fire5 and fire8's squeezes


def count(model: torch.nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def inputs_of(batch: dict, dtype: torch.dtype = torch.float32, device: str | torch.device = "cpu") -> dict:
    out = {k: batch[k].to(device) for k in INPUTS}
    return {k: v.to(dtype) if v.is_floating_point() else v for k, v in out.items()}


def small_inputs(
    width: int = 64, height: int = 64, image_hw: tuple[int, int] = (96, 320), m: int = 600, batch: int = 1
):
    """A synthetic batch: correspondences of an affine-ish map from the range frame into the image."""
    g = torch.Generator().manual_seed(width + m)
    range_xy = torch.rand(batch, m, 2, generator=g) * torch.tensor([width, height])
    image_xy = range_xy * torch.tensor([image_hw[1] / width, image_hw[0] / height]) * 0.8 + 5.0
    x = torch.randn(batch, 5, height, width, generator=g) * 3
    return {
        "range_image": x,
        "mask": torch.rand(batch, height, width, generator=g) > 0.1,
        "image": torch.rand(batch, 3, *image_hw, generator=g),
        "corr_range_xy": range_xy,
        "corr_image_xy": image_xy,
        "corr_mask": torch.rand(batch, m, generator=g) > 0.05,
    }


@pytest.fixture(scope="module")
def fuseseg(kitti_batch: dict, calibrate) -> FuseSeg:
    return calibrate(build_model("fuseseg", dropout=0.0), **inputs_of(kitti_batch))


class TestFuseSeg:
    def test_kitti_frame(self, fuseseg: FuseSeg, kitti_batch: dict) -> None:
        assert tuple(kitti_batch["image"].shape) == (1, 3, 375, 1242)
        with torch.no_grad():
            out = fuseseg(**inputs_of(kitti_batch))
        assert out.shape == (1, 4, 64, 512) and torch.isfinite(out).all()

    def test_parameter_counts(self, fuseseg: FuseSeg) -> None:
        assert count(fuseseg.range_branch) == SQUEEZESEG + FUSION_EXTRA
        assert count(fuseseg.rgb_branch) == MOBILENET_FEATURES
        assert count(fuseseg) == 3_215_716
        rrgb = build_model("fuseseg_rrgb")
        assert count(rrgb) == count(fuseseg)  # paper: "same parameters as FuseSeg"
        print(f"\nFuseSeg parameters: {count(fuseseg):,} (range branch {count(fuseseg.range_branch):,}, "
              f"MobileNetV2 features {count(fuseseg.rgb_branch):,}); R-RGB {count(rrgb):,}")  # fmt: skip

    def test_fused_widths(self, fuseseg: FuseSeg) -> None:
        rb = fuseseg.range_branch
        assert (rb.fire3.in_channels, rb.fire5.in_channels, rb.fire8.in_channels) == (128 + 32, 256 + 96, 384 + 1280)
        assert fuseseg.rgb_branch.return_layers == (6, 13, 18)

    def test_one_fit_per_batch_three_warps(self, fuseseg: FuseSeg, monkeypatch: pytest.MonkeyPatch) -> None:
        calls = {"fit": 0, "warp": []}
        fit, warp_forward = fuseseg.warp.fit, fuseseg.warp.forward

        def counting_fit(*args, **kwargs):
            calls["fit"] += 1
            return fit(*args, **kwargs)

        def counting_forward(source, field, target_size, target_frame, source_frame):
            calls["warp"].append(
                (tuple(source.shape[1:]), tuple(target_size), tuple(target_frame), tuple(source_frame))
            )
            return warp_forward(source, field, target_size, target_frame, source_frame)

        monkeypatch.setattr(fuseseg.warp, "fit", counting_fit)
        monkeypatch.setattr(fuseseg.warp, "forward", counting_forward)
        with torch.no_grad():
            fuseseg(**small_inputs(width=512, image_hw=(375, 1242), batch=2))
        assert calls["fit"] == 1
        # Squeeze before warp: the warped maps have the squeeze widths 16, 32, 64, at 64 x W/4, W/8, W/16.
        assert calls["warp"] == [
            ((16, 47, 156), (64, 128), (64, 512), (375, 1242)),
            ((32, 24, 78), (64, 64), (64, 512), (375, 1242)),
            ((64, 12, 39), (64, 32), (64, 512), (375, 1242)),
        ]

    def test_field_argument(self, fuseseg: FuseSeg) -> None:
        inp = small_inputs()
        with torch.no_grad():
            field = fuseseg.fit(inp["corr_range_xy"], inp["corr_image_xy"], inp["corr_mask"])
            ref = fuseseg(**inp)
            got = fuseseg(inp["range_image"], inp["mask"], inp["image"], field=field)
        torch.testing.assert_close(got, ref, rtol=0, atol=0)
        assert spline_tensors(field)[0].shape == (1, 48, 2)

    def test_batch_mapping(self, fuseseg: FuseSeg, kitti_batch: dict) -> None:
        with torch.no_grad():  # the collated batch holds labels, points, names ...: the model takes its six inputs
            torch.testing.assert_close(fuseseg(kitti_batch), fuseseg(**inputs_of(kitti_batch)))

    def test_padded_batch_equals_single_samples(self, fuseseg: FuseSeg, kitti_samples: list[dict]) -> None:
        from fuseseg.data import collate

        # The same frame twice, once with every other correspondence only: collate pads the second to a common M.
        # (The two bundled frames differ in image size, and a padded image is not the same input.)
        full = kitti_samples[1]
        half = {**full, **{k: full[k][::2] for k in ("corr_range_xy", "corr_image_xy", "corr_mask")}}
        batch = collate([half, full])
        assert not batch["corr_mask"][0].all()
        with torch.no_grad():
            both = fuseseg(**inputs_of(batch))
            single = fuseseg(**inputs_of(collate([half])))  # the padded one
        torch.testing.assert_close(both[:1], single, rtol=1e-4, atol=1e-5)
        assert not torch.allclose(both[0], both[1])  # the two fits differ: the test can see a mix-up

    def test_rgb_moves_the_logits(self, fuseseg: FuseSeg, kitti_batch: dict) -> None:
        inp = inputs_of(kitti_batch)
        with torch.no_grad():
            out = fuseseg(**inp)
            without = fuseseg(**{**inp, "corr_mask": torch.zeros_like(inp["corr_mask"])})  # zero RGB features
        assert (out - without).abs().amax() > 0.05 * out.abs().amax()  # so the tests below can see the RGB path

    def test_squeeze_before_warp_is_exact(self, fuseseg: FuseSeg, kitti_batch: dict) -> None:
        inp = inputs_of(kitti_batch)
        with torch.no_grad():
            fast = fuseseg(**inp)
            fuseseg.squeeze_before_warp = False
            try:
                plain = fuseseg(**inp)
            finally:
                fuseseg.squeeze_before_warp = True
        torch.testing.assert_close(fast, plain, rtol=1e-4, atol=1e-5)

    def test_squeeze_before_warp_is_exact_float64(self, calibrate) -> None:
        model = build_model("fuseseg", num_control_points=24).double()
        inp = {
            k: v.double() if v.is_floating_point() else v for k, v in small_inputs(32, image_hw=(32, 64), m=200).items()
        }
        calibrate(model, **inp)
        with torch.no_grad():
            fast = model(**inp)
            model.squeeze_before_warp = False
            torch.testing.assert_close(fast, model(**inp), rtol=1e-10, atol=1e-10)

    def test_gradients_reach_the_rgb_branch(self) -> None:
        model = build_model("fuseseg", num_control_points=24, dropout=0.0)
        inp = small_inputs(width=64, image_hw=(96, 320))
        image = inp["image"].requires_grad_()
        model(**inp).square().mean().backward()
        params = dict(model.rgb_branch.named_parameters())
        no_grad = [n for n, p in params.items() if p.grad is None or not torch.any(p.grad != 0)]
        assert no_grad == [] and len(params) == 156
        assert image.grad is not None and image.grad.abs().sum() > 0

    def test_no_correspondence_means_no_rgb(self) -> None:
        # The warp is the only path from the image to the output: without a usable correspondence the warp has
        # no valid field, the RGB features are zero and the RGB branch gets no gradient (e.g. SqueezeSeg .npy
        # frames, which carry no camera).
        model = build_model("fuseseg", num_control_points=24, dropout=0.0)
        inp = small_inputs()
        inp["corr_mask"] = torch.zeros_like(inp["corr_mask"])
        model(**inp).square().mean().backward()
        assert all(p.grad is None or not p.grad.any() for p in model.rgb_branch.parameters())
        empty = small_inputs(m=0)
        with torch.no_grad():
            assert torch.isfinite(model.eval()(**empty)).all()

    def test_rgb_weights(self, tmp_path: Path) -> None:
        reference = MobileNetV2()  # a torchvision-layout file, classifier included
        path = tmp_path / "mobilenet_v2.pth"
        torch.save(reference.state_dict(), path)
        model = build_model("fuseseg", rgb_weights=path)
        assert torch.equal(model.rgb_branch.features[18][0].weight, reference.features[18][0].weight)

    def test_32_beam_sensor(self) -> None:
        model = build_model("fuseseg", num_control_points=24).eval()
        with torch.no_grad():
            out = model(**small_inputs(width=512, height=32, image_hw=(375, 1242)))
        assert out.shape == (1, 4, 32, 512)

    def test_full_turn_kitti(self, kitti_samples: list[dict]) -> None:
        # A 2048-wide full-turn range image of the real sweep: only the front quarter sees the camera.
        sample = kitti_samples[1]
        calib = LidarCameraCalibration.from_kitti_object(samples.kitti_object_root() / "training/calib/000001.txt")
        ri = RangeProjector(64, 2048, (-180.0, 180.0), mode="beam")(sample["points"])
        corr = calib.correspondences(ri, image_size=(375, 1242))
        model = build_model("fuseseg").eval()
        with torch.no_grad():
            out = model(ri.data[None], ri.mask[None], sample["image"][None], corr.range_xy[None], corr.image_xy[None],
                        corr.valid[None])  # fmt: skip
        assert out.shape == (1, 4, 64, 2048)

    def test_fused_layers_argument(self) -> None:
        one = build_model("fuseseg", fused_layers=("fire7",))
        assert one.rgb_branch.return_layers == (18,) and one.range_branch.fire3.in_channels == 128
        assert count(one) == SQUEEZESEG + MOBILENET_FEATURES + 64 * 1280
        mapped = build_model("fuseseg", fused_layers={"fire6": 13}).eval()
        assert mapped.range_branch.fire7.in_channels == 384 + 96
        with torch.no_grad():
            assert mapped(**small_inputs()).shape == (1, 4, 64, 64)

    def test_device(self, device: torch.device) -> None:
        model = build_model("fuseseg", num_control_points=24).to(device).eval()
        inp = {k: v.to(device) for k, v in small_inputs().items()}
        with torch.no_grad():
            assert model(**inp).device.type == device.type

    def test_exceptions(self, fuseseg: FuseSeg) -> None:
        inp = small_inputs()
        with pytest.raises(ValueError, match="image is required"):
            fuseseg(inp["range_image"], inp["mask"])
        with pytest.raises(ValueError, match="image is too small for the RGB branch: expected height and width >= 32"):
            fuseseg(**{**inp, "image": inp["image"][..., :31, :]})
        with pytest.raises(ValueError, match="corr_image_xy holds 599 correspondences per sample, expected 600"):
            fuseseg(**{**inp, "corr_image_xy": inp["corr_image_xy"][:, :-1]})
        with pytest.raises(ValueError, match="corr_mask"):
            fuseseg(**{**inp, "corr_mask": inp["corr_mask"][:, :-1]})
        with pytest.raises(ValueError, match="image has batch size 2, expected 1"):
            fuseseg(**{**inp, "image": inp["image"].expand(2, -1, -1, -1)})
        with pytest.raises(TypeError, match=r"corr_range_xy has dtype torch\.float64"):
            fuseseg(**{**inp, "corr_range_xy": inp["corr_range_xy"].double()})
        with pytest.raises(ValueError, match="image is on meta"):
            fuseseg(**{**inp, "image": inp["image"].to("meta")})
        with pytest.raises(ValueError, match="Bx5xHxW"):
            fuseseg(**{**inp, "range_image": inp["range_image"][:, :3]})
        with pytest.raises(ValueError, match="corr_range_xy and corr_image_xy are required"):
            fuseseg(inp["range_image"], inp["mask"], inp["image"])
        with pytest.raises(TypeError, match=r"field must be a fuseseg_geo\.PolyharmonicSpline"):
            fuseseg(inp["range_image"], inp["mask"], inp["image"], field=object())
        with pytest.raises(ValueError, match="no default RGB layer"):
            FuseSeg(fused_layers=("fire3",))
        with pytest.raises(ValueError, match="rgb_input"):
            FuseSeg(rgb_input="depth")  # type: ignore[arg-type]


class TestFuseSegRRGB:
    def test_kitti_frame(self, kitti_batch: dict) -> None:
        model = build_model("fuseseg_rrgb").eval()
        seen = []
        model.rgb_branch.register_forward_hook(lambda m, i, o: seen.append([tuple(t.shape) for t in o]))
        with torch.no_grad():
            out = model(**inputs_of(kitti_batch))
        assert out.shape == (1, 4, 64, 512)
        # Documented stride mapping: the widths of Fire2/4/7; all 64 rows, then 32 and 16 (resized to 64).
        assert seen == [[(1, 32, 64, 128), (1, 96, 32, 64), (1, 1280, 16, 32)]]

    def test_gradients_reach_the_image(self) -> None:
        model = build_model("fuseseg_rrgb", num_control_points=24)
        inp = small_inputs()
        image = inp["image"].requires_grad_()
        model(**inp).sum().backward()
        assert image.grad is not None and image.grad.abs().sum() > 0


class TestFactory:
    def test_names(self) -> None:
        assert isinstance(build_model("sqseg"), SqueezeSeg) and not build_model("sqseg").point_colors
        assert build_model("sqseg_rgb").point_colors
        assert build_model("fuseseg_rrgb").rgb_input == "range_view"
        model = build_model("fuseseg", num_control_points=96, order=2)
        assert (model.warp.num_control_points, model.warp.order) == (96, 2)

    def test_bad_arguments(self) -> None:
        with pytest.raises(ValueError, match="Unknown model 'squeezeseg'"):
            build_model("squeezeseg")
        with pytest.raises(
            TypeError, match=r"build_model\('sqseg'\) got unexpected arguments \['num_control_points'\]"
        ):
            build_model("sqseg", num_control_points=48)
        with pytest.raises(TypeError, match="rgb_input"):
            build_model("fuseseg_rrgb", rgb_input="image")


def kitti_reference(sample: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """Range and camera depth of a sample's correspondences, from the raw sweep and the calibration file.

    Independent of the range image's channels: the point shown in each range pixel (``index``), its distance
    from the sensor, and ``LidarCameraCalibration.project`` of it.
    """
    calib = LidarCameraCalibration.from_kitti_object(
        samples.kitti_object_root() / "training" / "calib" / f"{sample['name']}.txt"
    )
    rows, cols = torch.nonzero(sample["mask"], as_tuple=True)  # row-major, as the correspondences are ordered
    points = sample["points"][sample["index"][rows, cols], :3].double()
    uv, depth = calib.project(points)
    image_xy = uv + 0.5
    size = torch.tensor([sample["image"].shape[2], sample["image"].shape[1]], dtype=torch.float64)
    inside = (depth > 0) & (image_xy >= 0).all(1) & (image_xy < size).all(1)
    # The sample's correspondences are exactly these pixels: then the i-th reference is the i-th correspondence.
    expected_xy = torch.stack([cols, rows], 1)[inside].float() + 0.5
    assert torch.equal(sample["corr_range_xy"], expected_xy)
    return points[inside].norm(dim=1), depth[inside]


class TestWarpOptions:
    """warp_sampler / warp_occlusion / warp_mode (beyond the paper): they reach SplineWarp, the fit gets the
    range and the camera depth of every correspondence, and the defaults are the paper's warp, bit for bit."""

    OPTIONS = {"warp_sampler": "edge_aware", "warp_occlusion": "drop", "warp_mode": "hybrid"}

    @pytest.mark.parametrize("name", ["fuseseg", "fuseseg_rrgb"])
    def test_options_reach_the_warp(self, name: str) -> None:
        model = build_model(name, num_control_points=24, **self.OPTIONS)
        assert (model.warp.sampler, model.warp.occlusion, model.warp.mode) == ("edge_aware", "drop", "hybrid")
        assert model.needs_calibration and model.needs_range_image
        default = build_model(name)
        assert (default.warp.sampler, default.warp.occlusion, default.warp.mode) == ("fps", "keep", "spline")
        assert not default.needs_calibration and not default.needs_range_image

    def test_default_is_the_papers_warp(self, fuseseg: FuseSeg, kitti_batch: dict) -> None:
        inp = inputs_of(kitti_batch)
        paper = SplineWarp(num_control_points=48, order=1, regularization=0.0)
        with torch.no_grad():
            field = paper.fit(inp["corr_range_xy"], inp["corr_image_xy"], inp["corr_mask"])
            expected = fuseseg(inp["range_image"], inp["mask"], inp["image"], field=field)
            got = fuseseg(**inp, calibration=kitti_batch["calibration"])  # an unneeded calibration changes nothing
        torch.testing.assert_close(got, expected, rtol=0, atol=0)
        assert type(fuseseg.fit(inp["corr_range_xy"], inp["corr_image_xy"], inp["corr_mask"])) is type(field)

    def test_derived_range_and_depth_on_kitti(self, kitti_samples: list[dict]) -> None:
        from fuseseg.data import collate

        for sample in kitti_samples:
            ref_range, ref_depth = kitti_reference(sample)
            batch = collate([sample])
            got_range = correspondence_range(batch["range_image"], batch["corr_range_xy"])[0]
            got_depth = correspondence_depth(batch["range_image"], batch["corr_range_xy"], batch["calibration"])[0]
            assert got_range.dtype == got_depth.dtype == torch.float32 and got_depth.shape == ref_depth.shape
            torch.testing.assert_close(got_range.double(), ref_range, rtol=1e-6, atol=1e-5)
            torch.testing.assert_close(got_depth.double(), ref_depth, rtol=1e-6, atol=1e-5)
            assert float(ref_depth.min()) > 0 and float(ref_depth.max()) > 30  # real depths, not a degenerate frame

    def test_depth_follows_image_scaling_and_flips(self, kitti_samples: list[dict]) -> None:
        from fuseseg.data import collate
        from fuseseg.data.transforms import hflip_sample
        from fuseseg.engine.data import scale_sample_image

        def depth(sample: dict) -> torch.Tensor:
            batch = collate([sample])
            return correspondence_depth(batch["range_image"], batch["corr_range_xy"], batch["calibration"])[0]

        def depth_image(sample: dict) -> torch.Tensor:  # (64, W) depth at each correspondence's range pixel
            width = sample["mask"].shape[1]
            cols, rows = sample["corr_range_xy"].floor().long().unbind(-1)
            out = torch.full((64, width), float("nan"), dtype=torch.float64)
            out[rows, cols] = depth(sample).double()
            return out

        sample = kitti_samples[1]
        _, ref_depth = kitti_reference(sample)
        torch.testing.assert_close(depth(sample).double(), ref_depth, rtol=1e-6, atol=1e-5)
        changed = hflip_sample(scale_sample_image(sample, 0.5))  # the calibration tensor follows both
        assert not torch.equal(changed["calibration"], sample["calibration"])
        # The flip mirrors the range columns: pixel by pixel, the same point keeps its depth.
        torch.testing.assert_close(depth_image(changed).flip(-1), depth_image(sample), rtol=1e-6, atol=1e-5,
                                   equal_nan=True)  # fmt: skip

    def test_occlusion_follows_image_scaling(self, kitti_samples: list[dict]) -> None:
        from fuseseg.data import collate
        from fuseseg.engine.data import scale_sample_image

        def occluded_pixels(sample: dict) -> set[tuple[int, int]]:
            batch = collate([sample])
            model = build_model("fuseseg", crf=False, warp_occlusion="drop")
            seen: dict = {}
            fit = model.warp.fit
            model.warp.fit = lambda *a, **k: seen.update(k) or fit(*a, **k)  # type: ignore[method-assign]
            model.fit(batch["corr_range_xy"], batch["corr_image_xy"], batch["corr_mask"],
                      range_image=batch["range_image"], calibration=batch["calibration"])  # fmt: skip
            hidden = model.warp.occluded(batch["corr_image_xy"], seen["depth"], None, seen["pixel_scale"])[0]
            return {tuple(p) for p in batch["corr_range_xy"][0, hidden].floor().long().tolist()}

        full = occluded_pixels(kitti_samples[0])
        half = occluded_pixels(scale_sample_image(kitti_samples[0], 0.5))
        # the windows scale with the image (pixel_scale 0.5): the same points, up to positions on a pixel border
        assert len(full) >= 300 and len(full ^ half) <= 0.02 * len(full)

    def test_fit_receives_what_the_options_need(
        self, kitti_samples: list[dict], kitti_batch: dict, monkeypatch: pytest.MonkeyPatch
    ) -> None:
        ref_range, ref_depth = kitti_reference(kitti_samples[1])  # the frame of kitti_batch
        for options, expected in (
            ({}, {"depth": None, "target_range": None}),
            ({"warp_sampler": "edge_aware"}, {"depth": None, "target_range": ref_range}),
            ({"warp_occlusion": "drop"}, {"depth": ref_depth, "target_range": None}),
            ({"warp_sampler": "edge_aware", "warp_occlusion": "drop"}, {"depth": ref_depth, "target_range": ref_range}),
        ):
            model = build_model("fuseseg", crf=False, **options).eval()
            seen: dict = {}
            fit = model.warp.fit

            def recording_fit(*args, seen=seen, fit=fit, **kwargs):
                seen.update(kwargs)
                return fit(*args, **kwargs)

            monkeypatch.setattr(model.warp, "fit", recording_fit)
            with torch.no_grad():
                model(kitti_batch)  # the batch mapping carries the calibration
            for key, value in expected.items():
                if value is None:
                    assert seen.get(key) is None, (options, key)
                else:
                    torch.testing.assert_close(seen[key][0].double(), value, rtol=1e-6, atol=1e-5)

    def test_options_change_the_fit(self, kitti_batch: dict) -> None:
        inp = inputs_of(kitti_batch)
        corr = (inp["corr_range_xy"], inp["corr_image_xy"], inp["corr_mask"])
        extra = {"range_image": inp["range_image"], "calibration": kitti_batch["calibration"]}
        paper = build_model("fuseseg", crf=False).fit(*corr)
        edge = build_model("fuseseg", crf=False, warp_sampler="edge_aware").fit(*corr, **extra)
        drop = build_model("fuseseg", crf=False, warp_occlusion="drop")  # its occlusion test
        hybrid = build_model("fuseseg", crf=False, warp_mode="hybrid").fit(*corr)
        assert not torch.equal(edge.centers, paper.centers)
        occluded = drop.warp.occluded(inp["corr_image_xy"], correspondence_depth(inp["range_image"],
                                      inp["corr_range_xy"], kitti_batch["calibration"]), inp["corr_mask"])  # fmt: skip
        assert 0 < int(occluded.sum()) < 0.2 * inp["corr_mask"].sum()  # the frame has points hidden from the camera

        def on_occluded(field: PolyharmonicSpline) -> int:  # control points at an occluded correspondence
            hidden = inp["corr_range_xy"][occluded]  # (K, 2)
            return int((field.centers[0][:, None] == hidden[None]).all(-1).any(1).sum())

        many = {"num_control_points": 384, "crf": False}
        assert on_occluded(build_model("fuseseg", **many).fit(*corr)) > 0
        assert on_occluded(build_model("fuseseg", warp_occlusion="drop", **many).fit(*corr, **extra)) == 0
        assert isinstance(hybrid, HybridField) and torch.equal(hybrid.centers, paper.centers)

    @pytest.mark.parametrize("options", [{"warp_sampler": "edge_aware"}, {"warp_occlusion": "drop"},
                                         {"warp_mode": "hybrid"}])  # fmt: skip
    def test_gradients_reach_the_rgb_branch(self, options: dict) -> None:
        model = build_model("fuseseg", num_control_points=24, dropout=0.0, crf=False, **options)
        inp = small_inputs(width=64, image_hw=(96, 320))
        # A calibration whose third row gives every point the depth z + 10 (the synthetic range image's z channel).
        calibration = torch.zeros(1, 3, 4, dtype=torch.float64)
        calibration[:, 2, 2], calibration[:, 2, 3] = 1.0, 10.0
        calibration[:, 0, 0] = calibration[:, 1, 1] = 707.0  # a focal length: the occlusion windows scale with it
        model(**inp, calibration=calibration).square().mean().backward()
        assert all(p.grad is not None for p in model.rgb_branch.parameters())
        assert any(bool(p.grad.any()) for p in model.rgb_branch.parameters())

    def test_no_correspondence_with_the_options(self) -> None:
        model = build_model("fuseseg", num_control_points=24, **self.OPTIONS).eval()
        empty = small_inputs(m=0)
        with torch.no_grad():
            assert torch.isfinite(model(**empty, calibration=torch.zeros(1, 3, 4, dtype=torch.float64))).all()

    def test_errors(self) -> None:
        inp = small_inputs()
        corr = (inp["corr_range_xy"], inp["corr_image_xy"], inp["corr_mask"])
        for name, value in (("warp_sampler", "random"), ("warp_occlusion", "hide"), ("warp_mode", "exact")):
            with pytest.raises(ValueError, match=rf"{name} must be one of .*Got '{value}'"):
                build_model("fuseseg", **{name: value})
        drop = build_model("fuseseg", warp_occlusion="drop")
        with pytest.raises(ValueError, match=r"warp_occlusion='drop' needs the camera depth .* pass calibration"):
            drop(**inp)
        with pytest.raises(ValueError, match=r"warp_occlusion='drop' needs the camera depth"):
            drop.fit(*corr, range_image=inp["range_image"])
        with pytest.raises(ValueError, match=r"warp_occlusion='drop'.* needs range_image"):
            drop.fit(*corr, calibration=torch.zeros(1, 3, 4, dtype=torch.float64))
        with pytest.raises(ValueError, match=r"warp_sampler='edge_aware'.* needs range_image"):
            build_model("fuseseg", warp_sampler="edge_aware").fit(*corr)
        with pytest.raises(ValueError, match=r"Invalid shape for calibration, expected 1x3x4"):
            drop(**inp, calibration=torch.zeros(3, 4, dtype=torch.float64))
        with pytest.raises(TypeError, match="calibration must be a floating point tensor"):
            drop(**inp, calibration=torch.zeros(1, 3, 4, dtype=torch.int64))
        with pytest.raises(ValueError, match=r"calibration must be projections K \[R \| t\] with a focal length > 0"):
            drop(**inp, calibration=torch.zeros(1, 3, 4, dtype=torch.float64))  # no camera, but correspondences
        edge = build_model("fuseseg", warp_sampler="edge_aware")
        with pytest.raises(ValueError, match=r"range_image must hold the raw channels .* got 3"):
            edge.fit(*corr, range_image=inp["range_image"][:, :3])
        with pytest.raises(ValueError, match=r"corr_range_xy holds valid positions outside range_image's 64 x 16"):
            edge.fit(*corr, range_image=inp["range_image"][..., :16])
        with pytest.raises(ValueError, match=r"corr_range_xy holds 1 samples but range_image 2"):
            edge.fit(*corr, range_image=inp["range_image"].expand(2, -1, -1, -1))
