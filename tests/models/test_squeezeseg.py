"""SqueezeSeg and the sqseg_rgb baseline: shapes, parameter counts, normalisation, the CRF switch, bad input."""

from __future__ import annotations

import pytest
import torch

from fuseseg.models import KITTI_MEAN, KITTI_STD, SqueezeSeg, build_model, point_colors


def range_batch(batch: int = 1, height: int = 64, width: int = 64, device: str | torch.device = "cpu"):
    g = torch.Generator().manual_seed(batch * 1000 + width)
    xyz = torch.randn(batch, 3, height, width, generator=g) * torch.tensor([10.0, 7.0, 1.0]).view(1, 3, 1, 1)
    rng = xyz.norm(dim=1, keepdim=True)
    data = torch.cat([xyz, rng, torch.rand(batch, 1, height, width, generator=g)], 1)
    mask = torch.rand(batch, height, width, generator=g) > 0.15
    return (data * mask[:, None]).to(device), mask.to(device)


def fire(i: int, s: int, e1: int, e3: int) -> int:
    return i * s + s + s * e1 + e1 + s * e3 * 9 + e3


def fire_deconv(i: int, s: int, e1: int, e3: int) -> int:
    return fire(i, s, e1, e3) + s * s * 4 + s


def squeezeseg_parameters(in_channels: int = 5, classes: int = 4) -> int:
    """docs/paper.md "SqueezeSeg (range branch)", layer by layer."""
    return (
        in_channels * 64 * 9 + 64  # conv1
        + in_channels * 64 + 64  # conv1_skip
        + fire(64, 16, 64, 64) + fire(128, 16, 64, 64)
        + fire(128, 32, 128, 128) + fire(256, 32, 128, 128)
        + fire(256, 48, 192, 192) + fire(384, 48, 192, 192)
        + fire(384, 64, 256, 256) + fire(512, 64, 256, 256)
        + fire_deconv(512, 64, 128, 128) + fire_deconv(256, 32, 64, 64)
        + fire_deconv(128, 16, 32, 32) + fire_deconv(64, 16, 32, 32)
        + 64 * classes * 9 + classes  # conv14
        + 2 * classes * classes  # the CRF's two compatibility matrices
    )  # fmt: skip


def count(model: torch.nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


class TestSqueezeSeg:
    def test_smoke(self, device: torch.device) -> None:
        model = SqueezeSeg().to(device).eval()
        x, mask = range_batch(2, width=64, device=device)
        out = model(x, mask)
        assert out.shape == (2, 4, 64, 64) and out.device.type == device.type
        assert torch.isfinite(out).all()

    @pytest.mark.parametrize(("height", "width"), [(64, 512), (64, 2048), (32, 512)])
    def test_shapes(self, height: int, width: int) -> None:
        model = SqueezeSeg().eval()
        x, mask = range_batch(1, height, width)
        with torch.no_grad():
            assert model(x, mask).shape == (1, 4, height, width)

    def test_parameter_count(self) -> None:
        model = SqueezeSeg()
        assert count(model) == squeezeseg_parameters() == 906_340
        print(f"\nSqueezeSeg parameters: {count(model):,}")
        assert count(SqueezeSeg(crf=False)) == 906_340 - 32

    def test_intermediate_resolutions(self) -> None:
        model = SqueezeSeg().eval()
        model.tail_rows = 0  # the whole maps, so that fire_deconv13 runs as a module and its hook sees the output
        seen: dict[str, tuple[int, ...]] = {}
        for name in ("conv1", "fire2", "fire3", "fire5", "fire7", "fire9", "fire_deconv10", "fire_deconv13"):
            getattr(model, name).register_forward_hook(lambda m, i, o, n=name: seen.__setitem__(n, tuple(o.shape)))
        with torch.no_grad():
            model(*range_batch(1, 64, 512))
        assert seen == {  # paper: conv1 64x256, fire2-3 64x128, fire4-5 64x64, fire6-9 64x32
            "conv1": (1, 64, 64, 256),
            "fire2": (1, 128, 64, 128),
            "fire3": (1, 128, 64, 128),
            "fire5": (1, 256, 64, 64),
            "fire7": (1, 384, 64, 32),
            "fire9": (1, 512, 64, 32),
            "fire_deconv10": (1, 256, 64, 64),
            "fire_deconv13": (1, 64, 64, 512),
        }

    def test_normalisation_order(self) -> None:
        # docs/paper.md: mean (x, y, z, intensity, range) = (10.88, 0.23, -1.04, 0.21, 12.12); our channel order is
        # x, y, z, range, intensity.
        assert KITTI_MEAN == (10.88, 0.23, -1.04, 12.12, 0.21)
        assert KITTI_STD == (11.47, 6.91, 0.86, 12.32, 0.16)
        model = SqueezeSeg()
        raw = torch.tensor(KITTI_MEAN).view(1, 5, 1, 1) + torch.tensor(KITTI_STD).view(1, 5, 1, 1)
        torch.testing.assert_close(model.normalize(raw), torch.ones(1, 5, 1, 1))
        assert "input_mean" in model.state_dict()

    def test_batch_mapping_equals_keywords(self) -> None:
        model = SqueezeSeg().eval()
        x, mask = range_batch(1)
        with torch.no_grad():
            torch.testing.assert_close(model({"range_image": x, "mask": mask, "labels": mask}), model(x, mask))

    def test_batch_elements_are_independent(self) -> None:
        model = SqueezeSeg().eval()
        x, mask = range_batch(2)
        with torch.no_grad():
            both = model(x, mask)
            torch.testing.assert_close(both[1:], model(x[1:], mask[1:]), rtol=1e-4, atol=1e-5)

    def test_crf_switch(self) -> None:
        with_crf = SqueezeSeg().eval()
        without = SqueezeSeg(crf=False).eval()
        without.load_state_dict({k: v for k, v in with_crf.state_dict().items() if not k.startswith("crf.")})
        x, mask = range_batch(1)
        with torch.no_grad():
            assert not torch.allclose(with_crf(x, mask), without(x, mask))
            with_crf.crf.angular_compatibility.zero_()
            with_crf.crf.bilateral_compatibility.zero_()
            torch.testing.assert_close(with_crf(x, mask), without(x, mask))

    def test_dropout_only_in_training(self) -> None:
        model = SqueezeSeg()
        x, mask = range_batch(1)
        assert not torch.equal(model(x, mask), model(x, mask))
        model.eval()
        assert torch.equal(model(x, mask), model(x, mask))

    @pytest.mark.parametrize(("height", "width"), [(64, 512), (37, 64), (8, 32)])
    def test_tail_strips_equal_the_whole_maps(self, height: int, width: int) -> None:
        from unittest import mock

        from fuseseg.models.squeezeseg import TAIL_ROWS

        torch.manual_seed(0)
        model = SqueezeSeg().eval()
        for p in model.parameters():  # non-zero biases and a non-trivial head, so that every term counts
            p.data.add_(torch.randn_like(p) * 0.05)
        x, mask = range_batch(2, height, width)
        assert model.tail_rows == TAIL_ROWS
        spy = mock.patch.object(SqueezeSeg, "_tail_strips", autospec=True, side_effect=SqueezeSeg._tail_strips)
        with spy as tail, torch.no_grad():
            strips = model(x, mask)
        assert tail.call_count == 1
        model.tail_rows = 0
        with torch.no_grad():
            whole = model(x, mask)
        torch.testing.assert_close(strips, whole, rtol=1e-5, atol=1e-5 * float(whole.abs().max()))
        model.tail_rows = TAIL_ROWS
        model.train()  # dropout active: the whole maps
        with mock.patch.object(SqueezeSeg, "_tail_strips", side_effect=AssertionError("strips in training")):
            model(x, mask)

    def test_a_forward_hook_on_the_tail_sees_it_run(self) -> None:
        model = SqueezeSeg().eval()
        x, mask = range_batch(1, 16, 64)
        seen: list[tuple[int, ...]] = []
        handle = model.conv14.register_forward_hook(lambda module, args, out: seen.append(tuple(out.shape)))
        with torch.no_grad():
            hooked = model(x, mask)
        handle.remove()
        assert seen == [(1, model.conv14.out_channels, 16, 64)]
        with torch.no_grad():
            torch.testing.assert_close(hooked, model(x, mask))

    def test_ignores_rgb_inputs(self) -> None:
        model = SqueezeSeg().eval()
        x, mask = range_batch(1)
        image = torch.rand(1, 3, 40, 60, requires_grad=True)
        out = model(x, mask, image, torch.zeros(1, 3, 2), torch.zeros(1, 7, 2), None)  # not even valid
        out.sum().backward()
        assert image.grad is None
        torch.testing.assert_close(out, model(x, mask))

    def test_gradients_reach_every_parameter(self) -> None:
        model = SqueezeSeg(dropout=0.0)
        x, mask = range_batch(1)
        model(x, mask).square().mean().backward()
        missing = [n for n, p in model.named_parameters() if p.grad is None or not torch.any(p.grad != 0)]
        assert missing == []

    def test_exceptions(self) -> None:
        model = SqueezeSeg()
        x, mask = range_batch(1)
        with pytest.raises(ValueError, match=r"range_image, expected Bx5xHxW"):
            model(x[:, :4], mask)
        with pytest.raises(ValueError, match="multiple of 16"):
            model(x[..., :40], mask[..., :40])
        with pytest.raises(ValueError, match="mask"):
            model(x, mask[..., :32])
        with pytest.raises(ValueError, match=r"Invalid shape for mask, expected \(1, 64, 64\)"):
            model(x, mask.expand(2, -1, -1))
        with pytest.raises(TypeError, match=r"mask must have dtype torch\.bool"):
            model(x, mask.float())
        with pytest.raises(TypeError, match="floating point"):
            model(x.long(), mask)
        with pytest.raises(ValueError, match="is on meta, expected cpu"):
            model(x, mask.to("meta"))
        with pytest.raises(ValueError, match="Cannot fuse after"):
            SqueezeSeg(fusion_channels={"fire3": 8})
        with pytest.raises(KeyError, match="range_image"):
            model({"mask": mask})


def rgb_inputs(width: int = 64, image_hw: tuple[int, int] = (48, 80)):
    x, mask = range_batch(1, 64, width)
    rows, cols = torch.nonzero(mask[0], as_tuple=True)
    range_xy = torch.stack([cols + 0.5, rows + 0.5], -1).float()[None]  # (1, M, 2)
    image_xy = torch.rand(1, range_xy.shape[1], 2) * torch.tensor([image_hw[1] * 1.2, image_hw[0] * 1.0])
    corr_mask = torch.rand(1, range_xy.shape[1]) > 0.2
    return x, mask, torch.rand(1, 3, *image_hw), range_xy, image_xy, corr_mask


class TestPointColors:
    def test_values(self) -> None:
        _, mask, image, range_xy, image_xy, corr_mask = rgb_inputs()
        out = point_colors(image, range_xy, image_xy, corr_mask, (64, 64))
        assert out.shape == (1, 3, 64, 64)
        expected = torch.zeros(1, 3, 64, 64)
        for (c, r), (u, v), ok in zip(range_xy[0].tolist(), image_xy[0].tolist(), corr_mask[0].tolist()):
            if ok and 0 <= u < 80 and 0 <= v < 48:
                expected[0, :, int(r), int(c)] = image[0, :, int(v), int(u)]
        assert torch.equal(out, expected)
        assert (out.sum(1) == 0).sum() > (~mask).sum()  # zero outside the image and for masked correspondences

    def test_pixel_index_is_floor(self) -> None:
        image = torch.arange(12.0).view(1, 1, 3, 4).expand(1, 3, 3, 4)
        out = point_colors(
            image, torch.tensor([[[1.5, 0.5]]]), torch.tensor([[[2.99, 1.0]]]), torch.tensor([[True]]), (1, 2)
        )
        assert out[0, 0, 0, 1] == image[0, 0, 1, 2]

    def test_sqseg_rgb(self) -> None:
        model = build_model("sqseg_rgb").eval()
        assert model.conv1.in_channels == 8 and count(model) == squeezeseg_parameters(in_channels=8) == 908_260
        inputs = rgb_inputs()
        out = model(*inputs)
        assert out.shape == (1, 4, 64, 64)
        image = inputs[2].clone().requires_grad_()
        model(inputs[0], inputs[1], image, *inputs[3:]).sum().backward()
        assert image.grad is not None and image.grad.abs().sum() > 0

    def test_sqseg_rgb_needs_image_and_correspondences(self) -> None:
        model = build_model("sqseg_rgb")
        x, mask, image, range_xy, image_xy, corr_mask = rgb_inputs()
        with pytest.raises(ValueError, match="image is required"):
            model(x, mask)
        with pytest.raises(ValueError, match="corr_range_xy and corr_image_xy are required"):
            model(x, mask, image)
        with pytest.raises(ValueError, match="correspondences per sample"):
            model(x, mask, image, range_xy, image_xy[:, :-1], corr_mask)
        with pytest.raises(TypeError, match=r"dtype torch\.float64, expected torch\.float32"):
            model(x, mask, image.double(), range_xy, image_xy, corr_mask)
