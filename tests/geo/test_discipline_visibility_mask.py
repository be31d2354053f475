"""visibility_mask: smoke, exceptions, shapes, values against a summed-area-table reference, torch.compile.

Reference: the frame pixels ``(floor(y), floor(x))`` hit by the valid, finite positions inside ``[0, W) x [0, H)``,
and for every feature pixel the number of hits in its footprint (rows ``floor(i H / h)`` to
``ceil((i + 1) H / h) - 1``, columns likewise) read from a numpy summed-area table: visible iff it is positive.

There is no gradient case beyond a statement: the result is a bool mask, piecewise constant in the positions.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from fuseseg_geo import visibility_mask


def _reference(xy: np.ndarray, mask: np.ndarray, level: tuple[int, int], frame: tuple[int, int]) -> np.ndarray:
    """``(B, h, w)`` bool from float64 positions ``(B, M, 2)`` and a ``(B, M)`` mask."""
    (h, w), (height, width) = level, frame
    out = np.zeros((len(xy), h, w), dtype=bool)
    rows_lo = np.floor(np.arange(h) * height / h).astype(int)
    rows_hi = np.ceil((np.arange(h) + 1) * height / h).astype(int)
    cols_lo = np.floor(np.arange(w) * width / w).astype(int)
    cols_hi = np.ceil((np.arange(w) + 1) * width / w).astype(int)
    for b in range(len(xy)):
        x, y = xy[b, :, 0], xy[b, :, 1]
        with np.errstate(invalid="ignore"):
            keep = mask[b] & np.isfinite(x) & np.isfinite(y) & (x >= 0) & (x < width) & (y >= 0) & (y < height)
        hits = np.zeros((height, width), dtype=np.int64)
        np.add.at(hits, (np.floor(y[keep]).astype(int), np.floor(x[keep]).astype(int)), 1)
        table = np.zeros((height + 1, width + 1), dtype=np.int64)
        table[1:, 1:] = hits.cumsum(0).cumsum(1)
        block = (
            table[np.ix_(rows_hi, cols_hi)]
            - table[np.ix_(rows_lo, cols_hi)]
            - table[np.ix_(rows_hi, cols_lo)]
            + table[np.ix_(rows_lo, cols_lo)]
        )
        out[b] = block > 0
    return out


def _positions(batch: int, num: int, frame: tuple[int, int], seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Positions over the frame and a margin around it (some outside), a few NaN / inf, a random mask."""
    gen = torch.Generator().manual_seed(seed)
    height, width = frame
    xy = torch.rand(batch, num, 2, generator=gen, dtype=torch.float64)
    xy = xy * torch.tensor([width + 4.0, height + 4.0], dtype=torch.float64) - 2.0
    if batch and num:
        xy[0, :: max(num // 3, 1), 0] = math.nan
        xy[-1, -1] = math.inf
    mask = torch.rand(batch, num, generator=gen) > 0.2
    return xy, mask


class TestVisibilityMask:
    def test_smoke(self, device: torch.device, dtype: torch.dtype) -> None:
        xy = torch.tensor([[[0.0, 0.0], [7.9, 3.9]], [[3.0, 1.0], [9.0, 1.0]]], device=device, dtype=dtype)
        out = visibility_mask(xy, (2, 4), (4, 8))
        assert out.dtype == torch.bool and out.shape == (2, 2, 4) and out.device.type == device.type
        # sample 0: frame pixels (0, 0) and (3, 7); sample 1: (1, 3) and x = 9 past the frame's width 8
        assert out.int().tolist() == [[[1, 0, 0, 0], [0, 0, 0, 1]], [[0, 1, 0, 0], [0, 0, 0, 0]]]

    @pytest.mark.parametrize("shape", [(4, 2), (1, 4, 3), (1, 4, 2, 1)])
    def test_exception_target_xy_shape(self, shape: tuple[int, ...]) -> None:
        with pytest.raises(ValueError, match="target_xy"):
            visibility_mask(torch.zeros(shape), (2, 2), (4, 4))

    def test_exception_target_xy_type(self) -> None:
        with pytest.raises(TypeError, match="target_xy"):
            visibility_mask(np.zeros((1, 4, 2)), (2, 2), (4, 4))  # type: ignore[arg-type]

    @pytest.mark.parametrize("size", [(0, 4), (4, -1), (4,), (2, 3, 4), (2.0, 4), (True, 4)])
    def test_exception_sizes(self, size: object) -> None:
        xy = torch.zeros(1, 3, 2)
        with pytest.raises(ValueError, match="level_size"):
            visibility_mask(xy, size, (4, 4))  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="frame_size"):
            visibility_mask(xy, (2, 2), size)  # type: ignore[arg-type]

    @pytest.mark.parametrize(
        ("mask", "error"),
        [
            (torch.ones(1, 4, dtype=torch.bool), ValueError),  # (B, M) is (1, 3)
            (torch.ones(3, dtype=torch.bool), ValueError),
            (torch.ones(1, 3), TypeError),
            (np.ones((1, 3), dtype=bool), TypeError),
        ],
    )
    def test_exception_mask(self, mask: object, error: type[Exception]) -> None:
        with pytest.raises(error, match="mask"):
            visibility_mask(torch.zeros(1, 3, 2), (2, 2), (4, 4), mask)  # type: ignore[arg-type]

    @pytest.mark.parametrize(
        ("batch", "num", "level", "frame"),
        [
            (1, 0, (4, 4), (8, 8)),  # no positions: nothing visible
            (0, 5, (4, 4), (8, 8)),
            (2, 1, (1, 1), (1, 1)),
            (3, 40, (64, 512), (64, 512)),
            (2, 40, (47, 156), (375, 1242)),
            (1, 10, (16, 16), (4, 4)),  # a level finer than its frame
        ],
    )
    def test_cardinality(
        self, batch: int, num: int, level: tuple[int, int], frame: tuple[int, int], device: torch.device
    ) -> None:
        xy, mask = _positions(batch, num, frame, seed=0)
        out = visibility_mask(xy.to(device), level, frame, mask.to(device))
        assert out.shape == (batch, *level) and out.dtype == torch.bool
        if num == 0:
            assert not out.any()
        # all-masked rows see nothing, whatever their positions
        assert not visibility_mask(xy.to(device), level, frame, torch.zeros_like(mask, device=device)).any()

    @pytest.mark.parametrize(
        ("level", "frame"),
        [
            ((8, 12), (8, 12)),
            ((4, 3), (8, 12)),
            ((2, 12), (8, 12)),
            ((3, 5), (8, 12)),
            ((5, 7), (8, 12)),
            ((16, 24), (8, 12)),
        ],
    )
    @pytest.mark.parametrize("seed", range(2))
    def test_feature_against_summed_area_table(
        self, level: tuple[int, int], frame: tuple[int, int], seed: int, device: torch.device, dtype: torch.dtype
    ) -> None:
        xy, mask = _positions(3, 25, frame, seed)
        xy = xy.to(dtype)  # the reference sees the same (rounded) positions
        out = visibility_mask(xy.to(device), level, frame, mask.to(device))
        expected = _reference(xy.double().numpy(), mask.numpy(), level, frame)
        np.testing.assert_array_equal(out.cpu().numpy(), expected)

    def test_feature_frame_borders(self) -> None:
        # [0, W) x [0, H): the left / top edges count, the right / bottom ones and anything just outside do not.
        eps = 1e-6
        xy = torch.tensor(
            [[[0.0, 0.0], [8.0, 1.0], [1.0, 4.0], [-eps, 1.0], [1.0, -eps], [8.0 - eps, 4.0 - eps]]],
            dtype=torch.float64,
        )
        out = visibility_mask(xy, (4, 8), (4, 8))[0]
        assert torch.nonzero(out).tolist() == [[0, 0], [3, 7]]

    def test_feature_real_frame(self, frame: object) -> None:
        # The image positions of the in-image correspondences on a camera feature level that does not divide the
        # 375 x 1242 image (the second level of the RGB branch).
        source = frame.source_xy  # type: ignore[attr-defined]
        out = visibility_mask(source, (47, 156), (375, 1242))
        expected = _reference(source.double().numpy(), np.ones(source.shape[:2], dtype=bool), (47, 156), (375, 1242))
        np.testing.assert_array_equal(out.numpy(), expected)
        assert 0.2 < out.float().mean() < 1.0  # the LiDAR covers the lower part of the image only

    @pytest.mark.parametrize("low", [torch.float16, torch.bfloat16], ids=["float16", "bfloat16"])
    def test_feature_low_precision_positions(self, low: torch.dtype) -> None:
        xy, mask = _positions(2, 200, (375, 1242), seed=5)
        xy = xy.to(low)
        out = visibility_mask(xy, (375, 1242), (375, 1242), mask)
        expected = _reference(xy.double().numpy(), mask.numpy(), (375, 1242), (375, 1242))
        np.testing.assert_array_equal(out.numpy(), expected)

    def test_feature_float32_large_frame(self) -> None:
        out = visibility_mask(torch.tensor([[[4097.5, 4095.5]]]), (4096, 8192), (4096, 8192))
        assert torch.nonzero(out).tolist() == [[0, 4095, 4097]]

    def test_gradcheck_not_differentiable(self) -> None:
        # A bool mask is piecewise constant in the positions: positions that require grad are accepted and the
        # result carries no graph.
        xy, mask = _positions(2, 30, (8, 12), seed=6)
        xy.requires_grad_()
        out = visibility_mask(xy, (4, 6), (8, 12), mask)
        assert out.dtype == torch.bool and not out.requires_grad and out.grad_fn is None
        np.testing.assert_array_equal(out.numpy(), _reference(xy.detach().numpy(), mask.numpy(), (4, 6), (8, 12)))

    @pytest.mark.parametrize("level", [(8, 12), (4, 6), (3, 5)])  # identity, block max, adaptive footprints
    def test_dynamo(self, level: tuple[int, int], device: torch.device) -> None:
        torch._dynamo.reset()
        compiled = torch.compile(visibility_mask, fullgraph=True, backend="aot_eager")
        xy, mask = _positions(2, 30, (8, 12), seed=7)
        xy, mask = xy.to(device), mask.to(device)
        assert torch.equal(compiled(xy, level, (8, 12), mask), visibility_mask(xy, level, (8, 12), mask))
