"""Fire and FireDeconv: shapes, the bilinear initialisation of the transposed convolution, gradients."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from fuseseg.models.fire import Fire, FireDeconv, bilinear_upsampling_kernel


class TestFire:
    def test_shape(self, device: torch.device) -> None:
        fire = Fire(64, 16, 64, 64).to(device)
        assert fire(torch.rand(2, 64, 8, 12, device=device)).shape == (2, 128, 8, 12)

    def test_parameters(self) -> None:
        fire = Fire(64, 16, 64, 64)
        expected = (64 * 16 + 16) + (16 * 64 + 64) + (16 * 64 * 9 + 64)
        assert sum(p.numel() for p in fire.parameters()) == expected

    def test_expand_of_squeeze_is_forward(self) -> None:
        fire = Fire(32, 8, 16, 16)
        x = torch.rand(1, 32, 4, 6)
        torch.testing.assert_close(fire.expand(fire.squeeze(x)), fire(x))

    def test_gradcheck(self) -> None:
        fire = Fire(4, 2, 3, 3).double()
        x = torch.rand(1, 4, 3, 5, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(fire, (x,), fast_mode=True)


class TestFireDeconv:
    def test_shape(self, device: torch.device) -> None:
        up = FireDeconv(512, 64, 128, 128).to(device)
        assert up(torch.rand(1, 512, 64, 32, device=device)).shape == (1, 256, 64, 64)

    def test_kernel(self) -> None:
        assert torch.equal(bilinear_upsampling_kernel(2), torch.tensor([0.25, 0.75, 0.75, 0.25]))

    def test_deconv_starts_as_bilinear_upsampling(self) -> None:
        up = FireDeconv(8, 4, 4, 4)
        x = torch.rand(1, 4, 3, 10)
        got = up.deconv(x)
        ref = F.interpolate(x, scale_factor=(1, 2), mode="bilinear", align_corners=False)
        assert got.shape == (1, 4, 3, 20)
        # Equal away from the two border columns, where the transposed convolution sees zero padding.
        torch.testing.assert_close(got[..., 1:-1], ref[..., 1:-1])

    def test_deconv_is_channelwise(self) -> None:
        up = FireDeconv(8, 4, 4, 4)
        x = torch.zeros(1, 4, 1, 6)
        x[0, 2] = 1.0
        out = up.deconv(x)
        assert torch.count_nonzero(out[0, [0, 1, 3]]) == 0

    def test_gradcheck(self) -> None:
        up = FireDeconv(4, 2, 3, 3).double()
        x = torch.rand(1, 4, 2, 4, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(up, (x,), fast_mode=True)

    @pytest.mark.parametrize(("start", "stop"), [(0, 3), (2, 5), (4, 7), (0, 7)])
    def test_forward_rows_are_the_rows_of_forward(self, start: int, stop: int) -> None:
        # a strip at the top border, one inside, one at the bottom border and the whole map, each from the input
        # rows input_rows names (with their zero padding rows)
        up = FireDeconv(6, 3, 4, 5).double()
        with torch.no_grad():
            up.deconv.weight.normal_()  # not the symmetric bilinear start: a row mix-up would show
        x = torch.randn(1, 6, 7, 5, dtype=torch.float64)
        rows = up.input_rows(start, stop, 7)
        assert rows == (max(start - 1, 0), min(stop + 1, 7), int(start == 0), int(stop == 7))
        got = up.forward_rows(x[:, :, rows[0] : rows[1]], rows, start)
        torch.testing.assert_close(got, up(x)[:, :, start:stop], rtol=0, atol=1e-12)
