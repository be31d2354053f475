"""RecurrentCRF: identity at zero compatibility, a loop reference, two touching objects, masking, gradients."""

from __future__ import annotations

import math

import pytest
import torch

from fuseseg.models.crf import RecurrentCRF, neighbourhood_offsets
from fuseseg.models.squeezeseg import KITTI_MEAN, KITTI_STD

THETA_A = (0.9, 0.9, 0.6, 0.6)
THETA_R = (0.015, 0.015, 0.01, 0.01)


def crf_reference(crf: RecurrentCRF, logits: torch.Tensor, xyz: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean field written out pixel by pixel, neighbour by neighbour (float64)."""
    logits, xyz = logits.double(), xyz.double()
    A = crf.angular_compatibility.detach().double()
    M = crf.bilateral_compatibility.detach().double()
    ta = torch.tensor(THETA_A, dtype=torch.float64)
    tr = torch.tensor(THETA_R, dtype=torch.float64)
    B, C, H, W = logits.shape
    out = logits.clone()
    for _ in range(crf.num_iterations):
        q = torch.softmax(out, dim=1)
        pair = torch.zeros_like(out)
        for b in range(B):
            for i in range(H):
                for j in range(W):
                    if not mask[b, i, j]:
                        continue
                    ma = torch.zeros(C, dtype=torch.float64)
                    mb = torch.zeros(C, dtype=torch.float64)
                    for dy in (-1, 0, 1):
                        for dx in (-2, -1, 0, 1, 2):
                            ii, jj = i + dy, j + dx
                            if (dy, dx) == (0, 0) or not (0 <= ii < H and 0 <= jj < W) or not mask[b, ii, jj]:
                                continue
                            ang = torch.exp(-torch.tensor(float(dy * dy + dx * dx)) / (2 * ta**2))
                            d2 = ((xyz[b, :, i, j] - xyz[b, :, ii, jj]) ** 2).sum()
                            ma += ang * q[b, :, ii, jj]
                            mb += ang * torch.exp(-d2 / (2 * tr**2)) * q[b, :, ii, jj]
                    pair[b, :, i, j] = A.t() @ ma + M.t() @ mb
        out = logits - pair
    return out


def normalised_xyz(depth: torch.Tensor) -> torch.Tensor:
    """Points of a range image of the given per-pixel depth (H, W): 0.4 deg rows, 90/512 deg columns."""
    H, W = depth.shape
    phi = torch.deg2rad((W / 2 - torch.arange(W) - 0.5) * 90 / 512).view(1, W)
    theta = torch.deg2rad(-0.4 * torch.arange(H)).view(H, 1)
    xyz = torch.stack([depth * theta.cos() * phi.cos(), depth * theta.cos() * phi.sin(), depth * theta.sin()])
    mean = torch.tensor(KITTI_MEAN[:3]).view(3, 1, 1)
    std = torch.tensor(KITTI_STD[:3]).view(3, 1, 1)
    return ((xyz - mean) / std).unsqueeze(0).double()


class TestRecurrentCRF:
    def test_smoke_and_shape(self, device: torch.device) -> None:
        crf = RecurrentCRF().to(device)
        out = crf(
            torch.randn(2, 4, 6, 10, device=device),
            torch.randn(2, 3, 6, 10, device=device),
            torch.ones(2, 6, 10, dtype=torch.bool, device=device),
        )
        assert out.shape == (2, 4, 6, 10)
        assert out.device.type == device.type

    def test_offsets(self) -> None:
        offsets = neighbourhood_offsets((3, 5))
        assert len(offsets) == 14 and (0, 0) not in offsets
        with pytest.raises(ValueError, match="odd"):
            neighbourhood_offsets((2, 5))

    def test_initial_compatibility(self) -> None:
        crf = RecurrentCRF()
        off = 1 - torch.eye(4)
        assert torch.equal(crf.angular_compatibility.detach(), off * 0.02)
        assert torch.equal(crf.bilateral_compatibility.detach(), off * 0.1)

    def test_zero_compatibility_is_identity(self, device: torch.device) -> None:
        crf = RecurrentCRF().to(device)
        with torch.no_grad():
            crf.angular_compatibility.zero_()
            crf.bilateral_compatibility.zero_()
        logits = torch.randn(1, 4, 8, 16, device=device)
        out = crf(logits, torch.randn(1, 3, 8, 16, device=device), torch.rand(1, 8, 16, device=device) > 0.3)
        assert torch.equal(out, logits)

    def test_against_loop_reference(self) -> None:
        crf = RecurrentCRF().double()
        with torch.no_grad():  # a non-symmetric matrix checks the (C_in, C_out) orientation
            crf.bilateral_compatibility.copy_(torch.rand(4, 4, dtype=torch.float64))
        depth = 8 + 4 * torch.rand(5, 9)
        xyz = normalised_xyz(depth) + 0.003 * torch.randn(1, 3, 5, 9, dtype=torch.float64)
        logits = torch.randn(1, 4, 5, 9, dtype=torch.float64)
        mask = torch.rand(1, 5, 9) > 0.2
        torch.testing.assert_close(
            crf(logits, xyz, mask), crf_reference(crf, logits, xyz, mask), rtol=1e-10, atol=1e-10
        )

    def _touching_scene(self, depth_b: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        H, W = 5, 24
        depth = torch.full((H, W), 10.0)
        depth[:, 12:] = depth_b  # object B in the right half, touching object A in the image
        logits = torch.zeros(1, 4, H, W, dtype=torch.float64)
        logits[0, 1, :, :12] = 2.0  # A: confidently car
        logits[0, 2, :, 12:] = 2.0  # B: confidently pedestrian ...
        logits[0, :, :, 12] = torch.tensor(
            [[0.0], [1.05], [1.0], [0.0]], dtype=torch.float64
        )  # ... but blurred at the seam
        logits[0, :, 2, 5] = torch.tensor([0.0, 1.0, 1.3, 0.0], dtype=torch.float64)  # a noisy pixel inside A
        return logits, normalised_xyz(depth), torch.ones(1, H, W, dtype=torch.bool)

    def test_two_touching_objects(self) -> None:
        crf = RecurrentCRF().double()
        with torch.no_grad():  # stronger than the initial 0.1 so that one call visibly moves labels
            crf.bilateral_compatibility.copy_((1 - torch.eye(4, dtype=torch.float64)) * 1.0)
        changed_expected = torch.zeros(5, 24, dtype=torch.bool)
        changed_expected[:, 12] = True
        changed_expected[2, 5] = True

        # B 5 m in front of A: the seam column belongs to B in 3D, so the bilateral kernel pulls it to pedestrian;
        # no message crosses the depth jump, so A's car label does not leak into B.
        logits, xyz, mask = self._touching_scene(depth_b=5.0)
        before, after = logits.argmax(1)[0], crf(logits, xyz, mask).argmax(1)[0]
        assert torch.equal(before != after, changed_expected)
        assert int(after[2, 5]) == 1 and bool((after[:, 12] == 2).all())

        # Control: the same logits on one continuous surface. Now the car side's messages reach the seam column
        # too (and car's angular bandwidth is the wider one), so it stays car: only the noisy pixel changes.
        logits, xyz, mask = self._touching_scene(depth_b=10.0)
        before, after = logits.argmax(1)[0], crf(logits, xyz, mask).argmax(1)[0]
        only_noise = torch.zeros(5, 24, dtype=torch.bool)
        only_noise[2, 5] = True
        assert torch.equal(before != after, only_noise)

    def test_invalid_pixels_neither_send_nor_receive(self) -> None:
        crf = RecurrentCRF().double()
        logits = torch.randn(1, 4, 6, 10, dtype=torch.float64)
        xyz = torch.randn(1, 3, 6, 10, dtype=torch.float64) * 0.01
        mask = torch.ones(1, 6, 10, dtype=torch.bool)
        mask[0, 3, 4] = False
        out = crf(logits, xyz, mask)
        assert torch.equal(out[0, :, 3, 4], logits[0, :, 3, 4])
        logits2, xyz2 = logits.clone(), xyz.clone()
        logits2[0, :, 3, 4] += 10.0
        xyz2[0, :, 3, 4] += 5.0
        out2 = crf(logits2, xyz2, mask)
        valid = mask[0]
        torch.testing.assert_close(out2[0][:, valid], out[0][:, valid], rtol=0, atol=0)

    def test_kernel_values(self) -> None:
        crf = RecurrentCRF().double()
        xyz = torch.zeros(1, 3, 3, 5, dtype=torch.float64)
        xyz[0, 0, 1, 3] = 0.015  # the right neighbour of the centre pixel, one theta_r away (car class)
        k_ang, k_bil = crf.kernels(xyz, torch.ones(1, 3, 5, dtype=torch.bool))
        k = crf.offsets.index((0, 1))
        assert math.isclose(float(k_ang[0, k, 1, 1, 2]), math.exp(-1 / (2 * 0.81)), rel_tol=1e-12)
        assert math.isclose(float(k_bil[0, k, 1, 1, 2]), math.exp(-1 / (2 * 0.81) - 0.5), rel_tol=1e-12)

    def test_gradcheck(self) -> None:
        crf = RecurrentCRF(num_iterations=2).double()
        logits = torch.randn(1, 4, 3, 6, dtype=torch.float64, requires_grad=True)
        xyz = (0.01 * torch.randn(1, 3, 3, 6, dtype=torch.float64)).requires_grad_()
        mask = torch.rand(1, 3, 6) > 0.2
        assert torch.autograd.gradcheck(lambda a, b: crf(a, b, mask), (logits, xyz), fast_mode=True)

    def test_compatibility_is_learnable(self) -> None:
        crf = RecurrentCRF()
        crf(
            torch.randn(1, 4, 4, 8), torch.randn(1, 3, 4, 8) * 0.01, torch.ones(1, 4, 8, dtype=torch.bool)
        ).sum().backward()
        assert crf.bilateral_compatibility.grad is not None and crf.bilateral_compatibility.grad.abs().sum() > 0

    def test_exceptions(self) -> None:
        crf = RecurrentCRF()
        mask = torch.ones(1, 4, 8, dtype=torch.bool)
        with pytest.raises(ValueError, match="logits"):
            crf(torch.randn(1, 3, 4, 8), torch.randn(1, 3, 4, 8), mask)
        with pytest.raises(ValueError, match="xyz"):
            crf(torch.randn(1, 4, 4, 8), torch.randn(1, 2, 4, 8), mask)
        with pytest.raises(ValueError, match="mask"):
            crf(torch.randn(1, 4, 4, 8), torch.randn(1, 3, 4, 8), mask[:, :2])
        with pytest.raises(ValueError, match="one value per class"):
            RecurrentCRF(num_classes=3)


@pytest.mark.parametrize(("height", "width", "rows"), [(64, 512, 32), (37, 64, 8), (5, 16, 2)])
def test_strips_equal_the_whole_map(height: int, width: int, rows: int) -> None:
    from unittest import mock

    from fuseseg.models.crf import CRF_STRIP_ROWS

    torch.manual_seed(0)
    crf = RecurrentCRF()
    assert crf.strip_rows == CRF_STRIP_ROWS
    with torch.no_grad():  # strong messages, so that a wrong neighbour anywhere in the halo would show
        crf.angular_compatibility.copy_(torch.rand(4, 4))
        crf.bilateral_compatibility.copy_(torch.rand(4, 4))
    logits = torch.randn(2, 4, height, width) * 3
    xyz = torch.randn(2, 3, height, width) * 0.02  # within the bilateral bandwidth: neighbours exchange messages
    mask = torch.rand(2, height, width) > 0.2
    crf.strip_rows = rows
    spy = mock.patch.object(RecurrentCRF, "_refine", autospec=True, side_effect=RecurrentCRF._refine)
    with spy as refine, torch.no_grad():
        strips = crf(logits, xyz, mask)
    assert refine.call_count == -(-height // rows)  # one refinement per strip
    crf.strip_rows = 0
    with torch.no_grad():
        whole = crf(logits, xyz, mask)
    assert not torch.allclose(whole, logits, atol=1e-3)  # the messages do change the logits
    torch.testing.assert_close(strips, whole, rtol=1e-5, atol=1e-5)
    crf.strip_rows = rows  # with gradients: the whole map, as in training
    with spy as refine:
        crf(logits, xyz, mask)
    assert refine.call_count == 1
