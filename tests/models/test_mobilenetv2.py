"""MobileNetV2: torchvision's state dict layout, strict loading, initialisation, feature maps, bad weights."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from fuseseg.models import MobileNetV2, RandomInitWarning, SqueezeSeg, WeightsMismatchError
from fuseseg.models.fuseseg import RANGE_VIEW_STRIDES

LAYOUT = Path(__file__).parent / "data" / "torchvision_mobilenet_v2_state_dict.json"


def count(params) -> int:
    return sum(p.numel() for p in params)


@pytest.fixture(scope="module")
def randomised_state(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A torchvision-layout state dict with non-trivial BatchNorm statistics, saved as torch.save does."""
    torch.manual_seed(1)
    net = MobileNetV2()
    with torch.no_grad():
        for name, tensor in net.state_dict().items():
            if name.endswith(("running_mean", "running_var", "bn.weight")) or ".1.weight" in name:
                tensor.copy_(torch.rand_like(tensor) + 0.5)
            elif name.endswith("num_batches_tracked"):
                tensor.fill_(123)
    path = tmp_path_factory.mktemp("weights") / "mobilenet_v2-test.pth"
    torch.save(net.state_dict(), path)
    return path


class TestMobileNetV2:
    def test_state_dict_is_torchvision_layout(self) -> None:
        layout = json.loads(LAYOUT.read_text())
        got = [[name, list(t.shape)] for name, t in MobileNetV2().state_dict().items()]
        assert got == layout  # names, order and shapes
        assert len(layout) == 314

    def test_parameter_counts(self) -> None:
        net = MobileNetV2()
        assert count(net.parameters()) == 3_504_872
        assert count(net.features.parameters()) == 2_223_872
        print(f"\nMobileNetV2 parameters: {count(net.parameters()):,} (features {count(net.features.parameters()):,})")
        assert count(MobileNetV2(include_classifier=False).parameters()) == 2_223_872

    def test_warns_when_randomly_initialised(self) -> None:
        with pytest.warns(RandomInitWarning, match="randomly initialised"):
            MobileNetV2()

    def test_round_trip_is_bit_exact(self, randomised_state: Path) -> None:
        saved = torch.load(randomised_state, weights_only=True)
        net = MobileNetV2(weights=randomised_state).eval()
        loaded = net.state_dict()
        assert list(loaded) == list(saved)
        assert all(torch.equal(loaded[k], saved[k]) for k in saved)
        again = MobileNetV2()
        again.load_state_dict(saved, strict=True)  # what torchvision's load_state_dict(strict=True) does too
        x = torch.rand(1, 3, 64, 64)
        with torch.no_grad():
            assert all(torch.equal(a, b) for a, b in zip(net(x), again.eval()(x)))

    def test_load_without_classifier(self, randomised_state: Path) -> None:
        net = MobileNetV2(weights=randomised_state, include_classifier=False)
        saved = torch.load(randomised_state, weights_only=True)
        assert all(torch.equal(v, saved[k]) for k, v in net.state_dict().items())

    def test_weights_of_another_architecture(self, tmp_path: Path) -> None:
        path = tmp_path / "squeezeseg.pth"
        torch.save(SqueezeSeg().state_dict(), path)
        with pytest.raises(
            WeightsMismatchError, match=r"missing keys: features\.0\.0\.weight.*unexpected keys: input_mean"
        ):
            MobileNetV2(weights=path)
        other = MobileNetV2(num_classes=10).state_dict()
        torch.save(other, path)
        with pytest.raises(WeightsMismatchError, match=r"shape mismatches: classifier\.1\.weight: \(10, 1280\)"):
            MobileNetV2(weights=path)
        with pytest.raises(FileNotFoundError, match="not found"):
            MobileNetV2(weights=tmp_path / "missing.pth")

    @torch.no_grad()
    def test_initialisation_as_torchvision(self) -> None:
        net = MobileNetV2()
        bn = net.features[1].conv[2]
        assert torch.equal(bn.weight, torch.ones_like(bn.weight)) and torch.equal(bn.bias, torch.zeros_like(bn.bias))
        conv = net.features[18][0].weight  # (1280, 320, 1, 1): He fan-out std sqrt(2 / 1280)
        assert math.isclose(float(conv.std()), math.sqrt(2 / 1280), rel_tol=0.02)
        linear = net.classifier[1]
        assert math.isclose(float(linear.weight.std()), 0.01, rel_tol=0.02) and not linear.bias.any()

    def test_tree(self) -> None:
        net = MobileNetV2()
        assert len(net.features) == 19
        assert [i for i, m in enumerate(net.features[1:18], 1) if m.use_res_connect] == [
            3,
            5,
            6,
            8,
            9,
            10,
            12,
            13,
            15,
            16,
        ]
        assert net.out_channels == (32, 96, 1280)

    def test_kitti_feature_maps(self) -> None:
        net = MobileNetV2().eval()
        with torch.no_grad():
            feats = net(torch.rand(1, 3, 375, 1242))
        assert [tuple(f.shape) for f in feats] == [(1, 32, 47, 156), (1, 96, 24, 78), (1, 1280, 12, 39)]

    def test_range_view_strides(self) -> None:
        net = MobileNetV2(strides=RANGE_VIEW_STRIDES).eval()
        with torch.no_grad():
            feats = net(torch.rand(1, 3, 64, 128))
        assert [tuple(f.shape) for f in feats] == [(1, 32, 64, 32), (1, 96, 32, 16), (1, 1280, 16, 8)]

    def test_imagenet_normalisation_inside(self) -> None:
        net = MobileNetV2()
        mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
        assert torch.equal(net.normalize(mean), torch.zeros(1, 3, 1, 1))
        assert "image_mean" not in net.state_dict()

    def test_classify(self) -> None:
        with torch.no_grad():
            assert MobileNetV2().eval().classify(torch.rand(1, 3, 64, 64)).shape == (1, 1000)

    def test_device(self, device: torch.device) -> None:
        net = MobileNetV2().to(device).eval()
        with torch.no_grad():
            assert net(torch.rand(1, 3, 64, 64, device=device))[0].device.type == device.type

    @staticmethod
    def _unfolded(net: MobileNetV2, image: torch.Tensor) -> list[torch.Tensor]:
        """The features with every BatchNorm run as its own module (torch's), for comparison with the fold."""
        from torch import nn

        from fuseseg.models.mobilenetv2 import Conv2dNormActivation, InvertedResidual

        def run(module: nn.Module, x: torch.Tensor) -> torch.Tensor:
            if isinstance(module, Conv2dNormActivation):
                return nn.Sequential.forward(module, x)
            if isinstance(module, InvertedResidual):
                y = x
                for child in module.conv:
                    y = run(child, y)
                return x + y if module.use_res_connect else y
            return module(x)

        x, found = net.normalize(image).contiguous(memory_format=torch.channels_last), {}
        for i, layer in enumerate(net.features):
            x = found[i] = run(layer, x)
        return [found[i] for i in net.return_layers]

    def test_eval_batchnorm_folded_into_the_convolutions(self, randomised_state: Path) -> None:
        net = MobileNetV2(weights=randomised_state).eval()
        image = torch.rand(2, 3, 96, 160, requires_grad=True)
        folded, plain = net(image), self._unfolded(net, image)
        for a, b in zip(folded, plain):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4 * float(b.detach().abs().max()))
        # The fold is differentiable: the same gradients reach the image and the BatchNorm parameters.
        grads = [torch.autograd.grad(sum(f.sum() for f in out), (image, net.features[3].conv[1][1].weight))
                 for out in (folded, plain)]  # fmt: skip
        for a, b in zip(*grads):
            torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-3 * float(b.abs().max()))
        # In training BatchNorm normalises by the batch and updates its statistics, exactly as without the fold.
        net.train()
        trained, reference = MobileNetV2(weights=randomised_state).train(), MobileNetV2(weights=randomised_state)
        reference.train()
        with torch.no_grad():
            out, ref = trained(image), self._unfolded(reference, image)
        for a, b in zip(out, ref):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
        bn, bn_ref = trained.features[5].conv[3], reference.features[5].conv[3]
        torch.testing.assert_close(bn.running_mean, bn_ref.running_mean)
        assert not torch.equal(bn.running_mean, net.features[5].conv[3].running_mean)  # it did update

    def test_batched_fold_equals_batchnorm(self, randomised_state: Path) -> None:
        from fuseseg.models.mobilenetv2 import fold_conv_bn, fold_conv_bns

        net = MobileNetV2(weights=randomised_state).eval()
        pairs = [pair for layer in net.features for pair in layer.conv_bn_pairs()]
        assert len(pairs) == 52
        with torch.no_grad():
            batched = fold_conv_bns(pairs)
            assert batched is not None and len(batched) == len(pairs)
            for (conv, bn), (weight, bias), one in zip(pairs, batched, (fold_conv_bn(c, b) for c, b in pairs)):
                assert torch.equal(weight, one[0]) and torch.equal(bias, one[1])  # the same ops in the same order
                x = torch.randn(1, conv.in_channels, 9, 11)
                ref = bn(conv(x))  # torch's BatchNorm on the convolution's output
                got = torch.nn.functional.conv2d(x, weight, bias, conv.stride, conv.padding, 1, conv.groups)
                torch.testing.assert_close(got, ref, rtol=1e-4, atol=1e-4 * float(ref.abs().max()))
        net.features[4].conv[1][1].train()  # one BatchNorm normalising by the batch: nothing folds
        assert fold_conv_bns(pairs) is None

    @pytest.mark.parametrize(
        ("strides", "size", "return_layers"),
        [
            ((2, 2, 2, 2, 2), (375, 1242), (6, 13, 18)),  # KITTI
            ((2, 2, 2, 2, 2), (97, 131), (6, 13, 18)),  # odd sizes: ceil(n / 2) rows, a last strip shorter
            (RANGE_VIEW_STRIDES, (64, 512), (6, 13, 18)),  # R-RGB: rows kept by the first stages
            ((2, 2, 2, 2, 2), (70, 90), (5, 13)),  # features[5] inside a chain: that chain runs whole
        ],
    )
    def test_row_strips_equal_the_whole_map(
        self, randomised_state: Path, strides: tuple, size: tuple[int, int], return_layers: tuple[int, ...]
    ) -> None:
        from unittest import mock

        from fuseseg.models.mobilenetv2 import ROW_STRIPS, InvertedResidual

        net = MobileNetV2(weights=randomised_state, strides=strides, return_layers=return_layers).eval()
        image = torch.rand(1, 3, *size, requires_grad=True)
        assert net.row_strips == ROW_STRIPS
        with mock.patch.object(
            InvertedResidual, "forward_rows", autospec=True, side_effect=InvertedResidual.forward_rows
        ) as spy:
            strips = net(image)
        assert spy.call_count > 0  # the strips did run
        net.row_strips = ()
        whole, plain = net(image), self._unfolded(net, image)
        for a, b, c in zip(strips, whole, plain):
            assert a.shape == b.shape and a.is_contiguous(memory_format=torch.channels_last)
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5 * float(b.detach().abs().max()))
            torch.testing.assert_close(a, c, rtol=1e-4, atol=1e-4 * float(c.detach().abs().max()))
        grads = [torch.autograd.grad(sum((f * f).sum() for f in out), image)[0] for out in (strips, whole)]
        torch.testing.assert_close(grads[0], grads[1], rtol=1e-4, atol=1e-4 * float(grads[1].abs().max()))

    def test_a_forward_hook_sees_its_layer_run(self, randomised_state: Path) -> None:
        # A hooked layer inside a strip chain makes the call run whole, so the hook sees the whole map once.
        net = MobileNetV2(weights=randomised_state).eval()
        image = torch.rand(1, 3, 96, 160)
        with torch.no_grad():
            plain = net(image)
        seen: list[tuple[int, ...]] = []
        handle = net.features[2].register_forward_hook(lambda module, args, out: seen.append(tuple(out.shape)))
        with torch.no_grad():
            hooked = net(image)
        handle.remove()
        assert seen == [(1, 24, 24, 40)]
        for a, b in zip(hooked, plain):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5 * float(b.abs().max()))
        # a hook on a BatchNorm that eval mode folds into its convolution: the pair runs as modules
        handle = net.features[15].conv[1][1].register_forward_hook(lambda m, args, out: seen.append(tuple(out.shape)))
        with torch.no_grad():
            hooked = net(image)
        handle.remove()
        assert seen[1:] == [(1, 960, 3, 5)]
        for a, b in zip(hooked, plain):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4 * float(b.abs().max()))

    def test_row_strips_only_in_eval_mode(self, randomised_state: Path) -> None:
        from unittest import mock

        from fuseseg.models.mobilenetv2 import InvertedResidual

        net = MobileNetV2(weights=randomised_state).train()  # BatchNorm normalises by the whole map's statistics
        refuse = mock.patch.object(InvertedResidual, "forward_rows", side_effect=AssertionError("strips in training"))
        with refuse, torch.no_grad():
            net(torch.rand(2, 3, 96, 160))

    def test_exceptions(self) -> None:
        net = MobileNetV2()
        with pytest.raises(ValueError, match="too small for MobileNetV2's strides"):
            net(torch.rand(1, 3, 31, 100))
        with pytest.raises(ValueError, match="Bx3xHxW"):
            net(torch.rand(1, 4, 64, 64))
        with pytest.raises(ValueError, match="return_layers"):
            MobileNetV2(return_layers=(19,))
