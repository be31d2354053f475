"""farthest_point_sampling: smoke, exceptions, shapes, values against an exact loop, gradients, torch.compile.

Reference: exact farthest point sampling written as a plain loop over scipy's pairwise squared distances with the
documented rules: start at the first valid point, then the valid point whose nearest pick is farthest, the lowest
index on ties (``np.argmax`` returns the first maximum); fewer valid points than ``k``: all of them in sampling
order, then the first pick repeated; no valid point: 0 everywhere. Coordinates on the half-integer lattice of a
range image (pixel centres) have exact squared distances in float32 too, so ties are real ties in every dtype and
the picks must agree index for index.

Gradients: the indices are integers, piecewise constant in the coordinates; the picked points
``points.gather(idx)`` are differentiable, which gradcheck checks in float64 away from ties.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.distance import cdist

from fuseseg_geo import farthest_point_sampling


def _reference(points: np.ndarray, k: int, mask: np.ndarray | None = None) -> list[int]:
    """Exact FPS of one sample ``(M, D)``, the documented start, tie and degenerate rules."""
    valid = np.flatnonzero(np.ones(len(points), dtype=bool) if mask is None else mask)
    if valid.size == 0:
        return [0] * k
    candidates = points[valid].astype(np.float64)
    chosen = [0]
    nearest = cdist(candidates, candidates[:1], "sqeuclidean")[:, 0]
    nearest[0] = -1.0
    while len(chosen) < min(k, valid.size):
        pick = int(np.argmax(nearest))
        chosen.append(pick)
        nearest = np.minimum(nearest, cdist(candidates, candidates[pick : pick + 1], "sqeuclidean")[:, 0])
        nearest[chosen] = -1.0
    picks = valid[chosen].tolist()
    return picks + [picks[0]] * (k - len(picks))


def _lattice(batch: int, num: int, seed: int, size: tuple[int, int] = (64, 512)) -> torch.Tensor:
    """``(B, M, 2)`` random range-pixel centres ``(col + 0.5, row + 0.5)`` of a ``size`` image (repeats allowed)."""
    gen = torch.Generator().manual_seed(seed)
    cols = torch.randint(0, size[1], (batch, num), generator=gen)
    rows = torch.randint(0, size[0], (batch, num), generator=gen)
    return torch.stack([cols, rows], -1).double() + 0.5


class TestFarthestPointSampling:
    def test_smoke(self, device: torch.device, dtype: torch.dtype) -> None:
        # Unit square and its centre: (1, 1) is farthest from (0, 0); then (1, 0) and (0, 1) tie at 1, the lower
        # index wins; then (0, 1) at 1 beats the centre at 1/2.
        square = torch.tensor(
            [[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [0.5, 0.5]]], device=device, dtype=dtype
        )
        out = farthest_point_sampling(square, 4)
        assert out.dtype == torch.int64 and out.device.type == device.type
        assert out.tolist() == [[0, 3, 1, 2]]

    @pytest.mark.parametrize("k", [0, -2, 2.0, True, None, "3"])
    def test_exception_k(self, k: object) -> None:
        with pytest.raises(ValueError, match="k must be a positive int"):
            farthest_point_sampling(torch.rand(1, 5, 2), k)  # type: ignore[arg-type]

    @pytest.mark.parametrize("shape", [(5, 2), (1, 5, 2, 1), (5,)])
    def test_exception_points_shape(self, shape: tuple[int, ...]) -> None:
        with pytest.raises(ValueError, match="points"):
            farthest_point_sampling(torch.rand(shape), 2)

    def test_exception_points_type_and_values(self) -> None:
        with pytest.raises(TypeError, match="points"):
            farthest_point_sampling(np.zeros((1, 5, 2)), 2)  # type: ignore[arg-type]
        with pytest.raises(TypeError, match="points"):
            farthest_point_sampling(torch.ones(1, 5, 2, dtype=torch.int64), 2)
        for bad in (math.nan, math.inf):
            points = torch.rand(2, 5, 2)
            points[1, 3, 0] = bad
            with pytest.raises(ValueError, match="points holds 1 non-finite"):
                farthest_point_sampling(points, 2)

    @pytest.mark.parametrize(
        ("mask", "error"),
        [
            (torch.ones(1, 4, dtype=torch.bool), ValueError),
            (torch.ones(5, dtype=torch.bool), ValueError),
            (torch.ones(1, 5), TypeError),
            (np.ones((1, 5), dtype=bool), TypeError),
        ],
    )
    def test_exception_mask(self, mask: object, error: type[Exception]) -> None:
        with pytest.raises(error, match="mask"):
            farthest_point_sampling(torch.rand(1, 5, 2), 2, mask)  # type: ignore[arg-type]

    @pytest.mark.parametrize(
        ("batch", "num", "dims", "k"),
        [(1, 0, 2, 3), (0, 5, 2, 2), (2, 1, 2, 1), (3, 10, 2, 10), (2, 10, 3, 15), (1, 7, 1, 4), (2, 2500, 2, 48)],
    )
    def test_cardinality(self, batch: int, num: int, dims: int, k: int, device: torch.device) -> None:
        points = torch.rand(batch, num, dims, generator=torch.Generator().manual_seed(0)).to(device)
        out = farthest_point_sampling(points, k)
        assert out.shape == (batch, k) and out.dtype == torch.int64
        if num == 0:  # no points: 0 in every slot
            assert (out == 0).all()
        for row in out.tolist():  # the first min(k, M) slots are distinct, the rest repeat the first pick
            distinct = min(k, num)
            assert len(set(row[:distinct])) == distinct and set(row[distinct:]) <= {row[0]}

    def test_cardinality_masked_rows(self, device: torch.device) -> None:
        points = torch.rand(4, 6, 2, generator=torch.Generator().manual_seed(1)).to(device)
        mask = torch.tensor(
            [[False] * 6, [False, False, True, False, True, False], [True] * 6, [False] * 5 + [True]], device=device
        )
        points[~mask] = math.nan  # masked coordinates are never read
        out = farthest_point_sampling(points, 4, mask)
        assert out[0].tolist() == [0, 0, 0, 0]  # all masked: 0 everywhere
        assert out[1].tolist() == [2, 4, 2, 2]  # two valid points: both (first valid first), then the first again
        assert sorted(out[2].tolist()) == sorted(set(out[2].tolist())) and out[2, 0] == 0
        assert out[3].tolist() == [5, 5, 5, 5]

    @pytest.mark.parametrize("seed", range(3))
    @pytest.mark.parametrize("masked", [False, True], ids=["all-valid", "masked"])
    def test_feature_lattice_against_loop(
        self, seed: int, masked: bool, device: torch.device, dtype: torch.dtype
    ) -> None:
        if dtype in (torch.float16, torch.bfloat16):
            pytest.skip("a 64 x 512 lattice is not exact in half precision (see the float16 case below)")
        points = _lattice(2, 300, seed)  # 300 of 32768 pixels: some repeats, many equal distances
        gen = torch.Generator().manual_seed(seed + 10)
        mask = torch.rand(2, 300, generator=gen) > 0.4 if masked else None
        out = farthest_point_sampling(points.to(device, dtype), 40, None if mask is None else mask.to(device))
        for b in range(2):
            assert out[b].tolist() == _reference(points[b].numpy(), 40, None if mask is None else mask[b].numpy())

    @pytest.mark.parametrize("dims", [1, 2, 3])
    def test_feature_continuous_against_loop(self, dims: int, device: torch.device) -> None:
        points = torch.randn(3, 80, dims, generator=torch.Generator().manual_seed(dims), dtype=torch.float64)
        out = farthest_point_sampling(points.to(device), 20)
        for b in range(3):
            assert out[b].tolist() == _reference(points[b].numpy(), 20)

    def test_feature_large_input_against_loop(self) -> None:
        # k >= 40 and M >= 2048 on a CPU: the grid-accelerated form; the same picks as the plain loop.
        points = _lattice(2, 3000, seed=4).float()
        mask = torch.rand(2, 3000, generator=torch.Generator().manual_seed(5)) > 0.1
        mask[1, :1500] = False  # the first valid point is not index 0
        out = farthest_point_sampling(points, 64, mask)
        for b in range(2):
            assert out[b].tolist() == _reference(points[b].numpy(), 64, mask[b].numpy())

    def test_feature_hand_cases(self) -> None:
        # On a line 0, 1, ..., 8: the far end, then the middle, then the quarter points (lowest index on ties).
        line = torch.arange(9.0)[None, :, None]
        assert farthest_point_sampling(line, 5).tolist() == [[0, 8, 4, 2, 6]]
        # Duplicates are distinct indices, taken only once everything else is.
        twice = torch.tensor([[[0.0, 0.0], [3.0, 4.0], [0.0, 0.0], [3.0, 4.0]]])
        assert farthest_point_sampling(twice, 4).tolist() == [[0, 1, 2, 3]]
        # (3, 4) and (-3, 4) tie at distance 5 from the start: the lower index wins, whichever of the two it holds.
        for x in (3.0, -3.0):
            tie = torch.tensor([[[0.0, 0.0], [x, 4.0], [-x, 4.0], [0.0, 1.0]]])
            assert farthest_point_sampling(tie, 4).tolist() == [[0, 1, 2, 3]]

    def test_feature_real_frame(self, frame: object) -> None:
        # The range-pixel centres of a KITTI frame's in-image correspondences, one pixel in seven masked out.
        target = frame.target_xy  # type: ignore[attr-defined]
        mask = torch.ones(target.shape[:2], dtype=torch.bool)
        mask[0, ::7] = False
        out = farthest_point_sampling(target, 48, mask)
        assert out[0].tolist() == _reference(target[0].numpy(), 48, mask[0].numpy())

    def test_feature_float16_range_frame(self) -> None:
        # squared distances of points ~256 px apart overflow float16 (65504): the picks must still be the farthest
        points = _lattice(1, 300, seed=6)  # pixel centres below 512 are exact in float16
        out = farthest_point_sampling(points.half(), 16)
        assert out[0].tolist() == _reference(points[0].numpy(), 16)

    def test_gradcheck(self) -> None:
        # The indices carry no gradient; the picked points do (the selection is constant near generic input).
        points = torch.rand(2, 12, 2, generator=torch.Generator().manual_seed(7), dtype=torch.float64)
        points.requires_grad_()
        index = farthest_point_sampling(points, 5)
        assert index.dtype == torch.int64 and not index.requires_grad

        def picked(p: torch.Tensor) -> torch.Tensor:
            idx = farthest_point_sampling(p, 5)
            return p.gather(1, idx[..., None].expand(-1, -1, p.shape[-1]))

        assert torch.autograd.gradcheck(picked, (points,))

    def test_dynamo(self, device: torch.device, dtype: torch.dtype) -> None:
        torch._dynamo.reset()
        compiled = torch.compile(farthest_point_sampling, fullgraph=True, backend="aot_eager")
        points = torch.rand(3, 50, 2, generator=torch.Generator().manual_seed(8)).to(device, dtype)
        mask = torch.rand(3, 50, generator=torch.Generator().manual_seed(9)).to(device) > 0.3
        assert torch.equal(compiled(points, 8, mask), farthest_point_sampling(points, 8, mask))

    @pytest.mark.slow
    def test_dynamo_large_input(self) -> None:
        # The grid-accelerated CPU form runs in numpy: it compiles with graph breaks only, to the same picks.
        torch._dynamo.reset()
        compiled = torch.compile(farthest_point_sampling, backend="aot_eager")
        points = _lattice(2, 2500, seed=10).float()
        assert torch.equal(compiled(points, 48), farthest_point_sampling(points, 48))
