"""FuseSeg and FuseSeg R-RGB: shapes and parameter counts on the real KITTI frame, the one fit per batch, squeeze
before warp, gradients through the warp, other widths and sensors, the warp options and what their fit derives from
the inputs, bad input."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from fuseseg.models import FuseSeg, FusionInputs, MobileNetV2, SqueezeSeg, build_model
from fuseseg.models.export import spline_tensors
from fuseseg_geo import (
    HybridField,
    LidarCameraCalibration,
    PolyharmonicSpline,
    RangeProjector,
    SplineWarp,
    read_calibration_file,
    samples,
)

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

        def counting_forward(source, field, *, target_size, target_frame_size, source_frame_size):
            calls["warp"].append(
                (tuple(source.shape[1:]), tuple(target_size), tuple(target_frame_size), tuple(source_frame_size))
            )
            return warp_forward(
                source,
                field,
                target_size=target_size,
                target_frame_size=target_frame_size,
                source_frame_size=source_frame_size,
            )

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
            # The range positions of the correspondences give the visibility; the image positions are not read.
            got = fuseseg(inp["range_image"], inp["mask"], inp["image"], inp["corr_range_xy"], None,
                          inp["corr_mask"], field=field)  # fmt: skip
            unmasked = fuseseg(inp["range_image"], inp["mask"], inp["image"], field=field)
        torch.testing.assert_close(got, ref, rtol=0, atol=0)
        assert not torch.equal(unmasked, ref)  # without the correspondences nothing says where the camera looks
        assert spline_tensors(field)[0].shape == (1, 48, 2)

    def test_batch_mapping(self, fuseseg: FuseSeg, kitti_batch: dict) -> None:
        with torch.no_grad():  # the collated batch holds labels, points, names ...: the model takes its six inputs
            torch.testing.assert_close(fuseseg(kitti_batch), fuseseg(**inputs_of(kitti_batch)))

    def test_padded_batch_equals_single_samples(self, fuseseg: FuseSeg, kitti_samples: list[dict]) -> None:
        from fuseseg.data import collate

        # The same frame twice, once with every other correspondence only: collate pads the second to a common M.
        # (The two bundled frames differ in image size, and a padded image is not the same input.)
        full = kitti_samples[1]
        corr = ("corr_range_xy", "corr_image_xy", "corr_mask", "corr_depth", "corr_range")
        half = {**full, **{k: full[k][::2] for k in corr}}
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
        with pytest.raises(TypeError, match=r"model 'sqseg' got unexpected arguments \['num_control_points'\]"):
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
    range and the camera depth the sample carries for every correspondence, and the defaults are the paper's
    warp, bit for bit."""

    OPTIONS = {"warp_sampler": "edge_aware", "warp_occlusion": "drop", "warp_mode": "hybrid"}

    @pytest.mark.parametrize("name", ["fuseseg", "fuseseg_rrgb"])
    def test_options_reach_the_warp(self, name: str) -> None:
        model = build_model(name, num_control_points=24, **self.OPTIONS)
        assert (model.warp.sampler, model.warp.occlusion, model.warp.mode) == ("edge_aware", "drop", "hybrid")
        assert model.extra_input_keys == ("corr_range", "corr_depth", "focal_px") and not model.needs_calibration
        default = build_model(name)
        assert (default.warp.sampler, default.warp.occlusion, default.warp.mode) == ("fps", "keep", "spline")
        assert default.extra_input_keys == () and default.input_keys == INPUTS

    def test_default_is_the_papers_warp(self, fuseseg: FuseSeg, kitti_batch: dict) -> None:
        inp = inputs_of(kitti_batch)
        paper = SplineWarp(num_control_points=48, order=1, regularization=0.0)
        with torch.no_grad():
            field = paper.fit(inp["corr_range_xy"], inp["corr_image_xy"], inp["corr_mask"])
            expected = fuseseg(inp["range_image"], inp["mask"], inp["image"], inp["corr_range_xy"], None,
                               inp["corr_mask"], field=field)  # fmt: skip
            got = fuseseg(kitti_batch)  # the batch's fusion entries are there, and unused by the paper's warp
        torch.testing.assert_close(got, expected, rtol=0, atol=0)
        assert type(fuseseg.fit(kitti_batch)) is type(field)

    def test_sample_carries_range_depth_and_focal(self, kitti_samples: list[dict]) -> None:
        for sample in kitti_samples:
            ref_range, ref_depth = kitti_reference(sample)
            assert sample["corr_range"].dtype == sample["corr_depth"].dtype == torch.float32
            torch.testing.assert_close(sample["corr_range"].double(), ref_range, rtol=1e-6, atol=1e-5)
            torch.testing.assert_close(sample["corr_depth"].double(), ref_depth, rtol=1e-6, atol=1e-5)
            assert float(ref_depth.min()) > 0 and float(ref_depth.max()) > 30  # real depths, not a degenerate frame
            p2 = read_calibration_file(samples.kitti_object_root() / "training" / "calib" / f"{sample['name']}.txt")
            assert float(sample["focal_px"]) == pytest.approx(float(p2["P2"][0]))  # P2 = K [I | t]: fx first

    def test_depth_and_focal_follow_image_scaling_and_flips(self, kitti_samples: list[dict]) -> None:
        from fuseseg.data.transforms import hflip_sample
        from fuseseg.engine.data import scale_sample_image

        def depth_image(sample: dict) -> torch.Tensor:  # (64, W) depth at each correspondence's range pixel
            width = sample["mask"].shape[1]
            cols, rows = sample["corr_range_xy"].floor().long().unbind(-1)
            out = torch.full((64, width), float("nan"), dtype=torch.float64)
            out[rows, cols] = sample["corr_depth"].double()
            return out

        sample = kitti_samples[1]
        changed = hflip_sample(scale_sample_image(sample, 0.5))
        # The flip mirrors the range columns: pixel by pixel, the same point keeps its depth.
        torch.testing.assert_close(depth_image(changed).flip(-1), depth_image(sample), rtol=0, atol=0, equal_nan=True)
        # fx of the scaled projection, K' = S K: the focal length scales with the image width.
        ratio = changed["image"].shape[-1] / sample["image"].shape[-1]
        assert float(changed["focal_px"]) == pytest.approx(float(sample["focal_px"]) * ratio, rel=1e-6)
        scaled_fx = changed["calibration"][0, 0] - changed["calibration"][0, 2] * changed["calibration"][2, 0]
        assert float(changed["focal_px"]) == pytest.approx(float(sample["focal_px"]) * ratio)
        assert float(scaled_fx) != float(sample["calibration"][0, 0])  # the calibration tensor followed too

    def test_occlusion_follows_image_scaling(self, kitti_samples: list[dict]) -> None:
        from fuseseg.data import collate
        from fuseseg.engine.data import scale_sample_image

        def occluded_pixels(sample: dict) -> set[tuple[int, int]]:
            batch = collate([sample])
            model = build_model("fuseseg", crf=False, warp_occlusion="drop")
            seen: dict = {}
            fit = model.warp.fit
            model.warp.fit = lambda *a, **k: seen.update(k) or fit(*a, **k)  # type: ignore[method-assign]
            model.fit(batch)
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
                model(kitti_batch)  # the batch mapping carries corr_range, corr_depth and focal_px
            for key, value in expected.items():
                if value is None:
                    assert seen.get(key) is None, (options, key)
                else:
                    torch.testing.assert_close(seen[key][0].double(), value, rtol=1e-6, atol=1e-5)

    def test_options_change_the_fit(self, kitti_batch: dict) -> None:
        inp = inputs_of(kitti_batch)
        paper = build_model("fuseseg", crf=False).fit(kitti_batch)
        edge = build_model("fuseseg", crf=False, warp_sampler="edge_aware").fit(kitti_batch)
        drop = build_model("fuseseg", crf=False, warp_occlusion="drop")  # its occlusion test
        hybrid = build_model("fuseseg", crf=False, warp_mode="hybrid").fit(kitti_batch)
        assert not torch.equal(edge.centers, paper.centers)
        occluded = drop.warp.occluded(inp["corr_image_xy"], kitti_batch["corr_depth"], inp["corr_mask"])
        assert 0 < int(occluded.sum()) < 0.2 * inp["corr_mask"].sum()  # the frame has points hidden from the camera

        def on_occluded(field: PolyharmonicSpline) -> int:  # control points at an occluded correspondence
            hidden = inp["corr_range_xy"][occluded]  # (K, 2)
            return int((field.centers[0][:, None] == hidden[None]).all(-1).any(1).sum())

        many = {"num_control_points": 384, "crf": False}
        assert on_occluded(build_model("fuseseg", **many).fit(kitti_batch)) > 0
        assert on_occluded(build_model("fuseseg", warp_occlusion="drop", **many).fit(kitti_batch)) == 0
        assert isinstance(hybrid, HybridField) and torch.equal(hybrid.centers, paper.centers)

    def test_fusion_inputs_of_one_camera_in_a_rig_batch(self, kitti_batch: dict) -> None:
        """A (B, K, M, ...) batch: camera=k reads camera k's entries, the same fit as a one-camera batch."""
        keys = ("corr_range_xy", "corr_image_xy", "corr_mask", "corr_depth", "corr_range", "focal_px")
        rig = {k: torch.stack([torch.zeros_like(kitti_batch[k]), kitti_batch[k]], 1) for k in keys}
        model = build_model("fuseseg", crf=False, warp_occlusion="drop", warp_sampler="edge_aware")
        one, second = FusionInputs.from_batch(kitti_batch), FusionInputs.from_batch(rig, camera=1)
        for name in ("range_xy", "image_xy", "mask", "depth", "range", "focal_px"):
            assert torch.equal(getattr(one, name), getattr(second, name)), name
        torch.testing.assert_close(spline_tensors(model.fit(second)), spline_tensors(model.fit(kitti_batch)))
        assert len(FusionInputs.per_camera(rig)) == 2 and len(FusionInputs.per_camera(kitti_batch)) == 1
        with pytest.raises(ValueError, match="pass camera=k"):
            FusionInputs.from_batch(rig)

    @pytest.mark.parametrize("options", [{"warp_sampler": "edge_aware"}, {"warp_occlusion": "drop"},
                                         {"warp_mode": "hybrid"}])  # fmt: skip
    def test_gradients_reach_the_rgb_branch(self, options: dict) -> None:
        model = build_model("fuseseg", num_control_points=24, dropout=0.0, crf=False, **options)
        inp = small_inputs(width=64, image_hw=(96, 320))
        m = inp["corr_mask"].shape[1]
        extra = {"corr_depth": torch.rand(1, m) * 20 + 5, "corr_range": torch.rand(1, m) * 20 + 5,
                 "focal_px": torch.tensor([707.0])}  # fmt: skip
        model(**inp, **{k: extra[k] for k in model.extra_input_keys}).square().mean().backward()
        assert all(p.grad is not None for p in model.rgb_branch.parameters())
        assert any(bool(p.grad.any()) for p in model.rgb_branch.parameters())

    def test_no_correspondence_with_the_options(self) -> None:
        model = build_model("fuseseg", num_control_points=24, **self.OPTIONS).eval()
        empty = small_inputs(m=0)
        extra = {"corr_depth": torch.zeros(1, 0), "corr_range": torch.zeros(1, 0), "focal_px": torch.zeros(1)}
        with torch.no_grad():
            assert torch.isfinite(model(**empty, **extra)).all()

    def test_errors(self) -> None:
        inp = small_inputs()
        corr = (inp["corr_range_xy"], inp["corr_image_xy"], inp["corr_mask"])
        m = inp["corr_mask"].shape[1]
        for name, value in (("warp_sampler", "random"), ("warp_occlusion", "hide"), ("warp_mode", "exact")):
            with pytest.raises(ValueError, match=rf"{name} must be one of .*Got '{value}'"):
                build_model("fuseseg", **{name: value})
        drop = build_model("fuseseg", warp_occlusion="drop")
        with pytest.raises(ValueError, match=r"warp_occlusion='drop' needs the camera depth .* pass corr_depth"):
            drop(**inp)
        with pytest.raises(ValueError, match=r"warp_occlusion='drop' needs the focal length .* pass focal_px"):
            drop.fit(*corr, corr_depth=torch.ones(1, m))
        with pytest.raises(ValueError, match=r"warp_sampler='edge_aware' needs the LiDAR range .* pass corr_range"):
            build_model("fuseseg", warp_sampler="edge_aware").fit(*corr)
        with pytest.raises(ValueError, match=r"focal_px must be > 0 for samples with correspondences, got \[0.0\]"):
            drop(**inp, corr_depth=torch.ones(1, m), focal_px=torch.zeros(1))  # no camera, but correspondences
        with pytest.raises(TypeError, match=r"unexpected keyword arguments \['calibration'\]"):
            drop(**inp, calibration=torch.zeros(1, 3, 4, dtype=torch.float64))
        with pytest.raises(ValueError, match=r"focal_px has batch size 2, expected 1"):
            drop(**inp, corr_depth=torch.ones(1, m), focal_px=torch.ones(2))
        with pytest.raises(ValueError, match=r"Invalid shape for focal_px, expected a batch axis first \(1, ...\)"):
            drop(**inp, corr_depth=torch.ones(1, m), focal_px=torch.tensor(707.0))
        with pytest.raises(ValueError, match=r"Invalid shape for focal_px, expected \(1,\). Got \(2,\)"):
            drop.fit(*corr, corr_depth=torch.ones(1, m), focal_px=torch.ones(2))
