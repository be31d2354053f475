"""frame_to_grid: smoke, exceptions, shapes, values against grid_sample itself, gradients, torch.compile.

The reference is torch's own ``grid_sample`` (``align_corners=False``): sampling an image whose value is a linear
function of the pixel index at the converted positions must give that function at the corner-convention position
(pixel ``(r, c)`` centred at ``(c + 0.5, r + 0.5)``), and nearest sampling at a pixel centre must give that pixel.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from fuseseg_geo import frame_to_grid


def _index_image(height: int, width: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """(1, 2, H, W): channel 0 the column index, channel 1 the row index of each pixel."""
    rows, cols = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=device), torch.arange(width, dtype=dtype, device=device), indexing="ij"
    )
    return torch.stack([cols, rows])[None]


class TestFrameToGrid:
    def test_smoke(self, device: torch.device, dtype: torch.dtype) -> None:
        positions = torch.tensor([[0.0, 0.0], [5.0, 2.0], [10.0, 4.0]], device=device, dtype=dtype)
        out = frame_to_grid(positions, (4, 10))
        assert out.dtype == dtype and out.device.type == device.type
        # Hand-derived: the frame's corners are grid_sample's -1 and +1, its centre 0.
        assert out.tolist() == [[-1.0, -1.0], [0.0, 0.0], [1.0, 1.0]]

    @pytest.mark.parametrize("frame_size", [(0, 4), (4, 0), (-2, 4), (4,), (4, 5, 6), (4.0, 5), (True, 5)])
    def test_exception_frame_size(self, frame_size: object) -> None:
        with pytest.raises((ValueError, TypeError), match="frame_size"):
            frame_to_grid(torch.zeros(3, 2), frame_size)

    def test_exception_frame_size_tensor(self) -> None:
        with pytest.raises(ValueError, match="frame_size"):
            frame_to_grid(torch.zeros(2, 5, 2), torch.tensor([[4, 10], [4, 10], [4, 10]]))  # 3 sizes for 2 samples
        with pytest.raises(ValueError, match="frame_size"):
            frame_to_grid(torch.zeros(2, 5, 2), torch.tensor([4, 10]))

    def test_exception_positions(self) -> None:
        with pytest.raises(ValueError, match="positions"):
            frame_to_grid(torch.zeros(5, 3), (4, 10))

    @pytest.mark.parametrize("shape", [(2,), (0, 2), (7, 2), (3, 5, 2), (2, 3, 4, 2)])
    def test_cardinality(self, shape: tuple[int, ...], device: torch.device) -> None:
        assert frame_to_grid(torch.rand(shape, device=device), (6, 9)).shape == shape

    @pytest.mark.parametrize("shape", [(2, 2), (2, 5, 2), (2, 3, 4, 2)])
    def test_cardinality_per_sample_sizes(self, shape: tuple[int, ...], device: torch.device) -> None:
        sizes = torch.tensor([[6, 9], [3, 12]], device=device)
        assert frame_to_grid(torch.rand(shape, device=device), sizes).shape == shape

    @pytest.mark.parametrize(("height", "width"), [(1, 1), (4, 10), (7, 3), (64, 512)])
    def test_feature_pixel_centres_sample_their_pixel(
        self, height: int, width: int, device: torch.device, dtype: torch.dtype
    ) -> None:
        if dtype in (torch.float16, torch.bfloat16) and width > 128:
            pytest.skip("pixel centres beyond 128 are not representable in half precision")
        image = _index_image(height, width, torch.float64, device)
        rows, cols = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
        centres = torch.stack([cols + 0.5, rows + 0.5], -1).to(device=device, dtype=dtype)  # (H, W, 2)
        grid = frame_to_grid(centres, (height, width)).double()[None]
        sampled = F.grid_sample(image, grid, mode="nearest", align_corners=False)
        assert torch.equal(sampled, image)

    def test_feature_bilinear_matches_the_corner_convention(
        self, device: torch.device, dtype: torch.dtype, tolerance: object
    ) -> None:
        # A linear image a c + b r + d is reproduced exactly by bilinear interpolation between pixel centres, so
        # sampling it at frame position (x, y) gives a (x - 0.5) + b (y - 0.5) + d inside the centres' hull.
        height, width = 12, 20
        g = torch.Generator().manual_seed(0)
        x = torch.rand(300, generator=g, dtype=torch.float64) * (width - 1) + 0.5
        y = torch.rand(300, generator=g, dtype=torch.float64) * (height - 1) + 0.5
        positions = torch.stack([x, y], -1).to(dtype)
        index = _index_image(height, width, torch.float64, device)
        image = 3.0 * index[:, :1] - 2.0 * index[:, 1:] + 7.0
        grid = frame_to_grid(positions.to(device), (height, width)).double()[None, None]
        sampled = F.grid_sample(image, grid, mode="bilinear", align_corners=False)[0, 0, 0].cpu()
        px, py = positions.double().unbind(-1)
        expected = 3.0 * (px - 0.5) - 2.0 * (py - 0.5) + 7.0
        rtol, atol = tolerance(dtype)
        # The grid's rounding in `dtype` moves the sampling point by a few eps * width pixels; the slopes are <= 3.
        torch.testing.assert_close(sampled, expected, rtol=rtol, atol=atol + 10 * width * torch.finfo(dtype).eps)

    def test_feature_per_sample_sizes_equal_separate_calls(self, device: torch.device, dtype: torch.dtype) -> None:
        positions = (torch.rand(3, 4, 5, 2, device=device) * 30).to(dtype)
        sizes = [(4, 10), (30, 31), (1, 600)]
        batched = frame_to_grid(positions, torch.tensor(sizes, device=device))
        separate = torch.stack([frame_to_grid(p, s) for p, s in zip(positions, sizes)])
        torch.testing.assert_close(batched, separate, rtol=0, atol=0)

    def test_gradcheck(self, device: torch.device) -> None:
        positions = torch.rand(2, 5, 2, device=device, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda p: frame_to_grid(p, (6, 9)), (positions,), fast_mode=True)
        sizes = torch.tensor([[6, 9], [3, 12]], device=device)
        assert torch.autograd.gradcheck(lambda p: frame_to_grid(p, sizes), (positions,), fast_mode=True)

    def test_dynamo(self, device: torch.device, dtype: torch.dtype) -> None:
        torch._dynamo.reset()
        compiled = torch.compile(frame_to_grid, fullgraph=True, backend="aot_eager")
        positions = (torch.rand(2, 5, 2, device=device) * 9).to(dtype)
        sizes = torch.tensor([[6, 9], [3, 12]], device=device)
        torch.testing.assert_close(compiled(positions, (6, 9)), frame_to_grid(positions, (6, 9)), rtol=0, atol=0)
        torch.testing.assert_close(compiled(positions, sizes), frame_to_grid(positions, sizes), rtol=0, atol=0)
