"""depth_discontinuities: smoke, exceptions, shapes, values against a per-pixel loop and the real frames.

The reference applies the documented rule pixel by pixel in plain Python: points are binned to the pixel
``(floor(y), floor(x))``, the lowest valid index owns a pixel, a point is on the near side when one of its
4-neighbour pixels holds a point more than ``jump_m`` farther away, its partner is the farthest such neighbour
(ties: right, left, below, above), and a point is an edge when it is on either side of such a jump.

There is no gradient case: partners are indices and edges booleans (piecewise constant in the input), so inputs
that require grad are accepted and the results carry none.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from fuseseg_geo import depth_discontinuities


def _loop_reference(
    xy: np.ndarray, ranges: np.ndarray, mask: np.ndarray | None = None, jump_m: float = 1.0
) -> tuple[list[list[int]], list[list[bool]]]:
    partners, edges = [], []
    for b in range(xy.shape[0]):
        owner: dict[tuple[int, int], int] = {}
        for m in range(xy.shape[1]):
            if mask is None or mask[b, m]:
                owner.setdefault((math.floor(xy[b, m, 1]), math.floor(xy[b, m, 0])), m)
        partner, edge = [-1] * xy.shape[1], [False] * xy.shape[1]
        for (row, col), m in owner.items():
            best, best_jump = -1, jump_m
            for dr, dc in ((0, 1), (0, -1), (1, 0), (-1, 0)):
                q = owner.get((row + dr, col + dc))
                if q is None:
                    continue
                difference = float(ranges[b, q]) - float(ranges[b, m])
                if difference > best_jump:
                    best, best_jump = q, difference
                if abs(difference) > jump_m:
                    edge[m] = True
            partner[m] = best
        partners.append(partner)
        edges.append(edge)
    return partners, edges


def _range_image_points(batch: int, height: int, width: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Row-major pixel centres of a range image with a near box (~5 m) in front of a far wall (~20 m), shuffled
    for sample 1 onward, plus noise that stays far below the default 1 m jump."""
    rng = np.random.default_rng(seed)
    rows, cols = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    xy = np.stack([cols + 0.5, rows + 0.5], -1).reshape(-1, 2)
    box = (cols >= width // 4) & (cols < width // 2) & (rows >= height // 3)
    ranges = np.where(box, 5.0, 20.0).reshape(-1)
    out_xy, out_range = [], []
    for b in range(batch):
        order = np.arange(xy.shape[0]) if b == 0 else rng.permutation(xy.shape[0])
        out_xy.append(xy[order])
        out_range.append(ranges[order] + rng.uniform(-0.2, 0.2, xy.shape[0]))
    return np.stack(out_xy), np.stack(out_range)


class TestDepthDiscontinuities:
    def test_smoke(self, device: torch.device, dtype: torch.dtype) -> None:
        xy = torch.tensor([[[0.5, 0.5], [1.5, 0.5], [2.5, 0.5]]], device=device, dtype=dtype)
        partner, edge = depth_discontinuities(xy, torch.tensor([[5.0, 5.2, 9.0]], device=device, dtype=dtype))
        assert partner.dtype == torch.int64 and edge.dtype == torch.bool and partner.device.type == device.type
        assert partner.tolist() == [[-1, 2, -1]] and edge.tolist() == [[False, True, True]]

    @pytest.mark.parametrize(
        ("kwargs", "name"),
        [
            ({"range_xy": torch.zeros(1, 4, 3)}, "range_xy"),
            ({"range_xy": torch.zeros(4, 2)}, "range_xy"),
            ({"range_xy": torch.zeros(1, 4, 2, dtype=torch.int64)}, "range_xy"),
            ({"range_xy": torch.full((1, 4, 2), float("nan"))}, "range_xy"),
            ({"range_m": torch.ones(1, 5)}, "range_m"),
            ({"range_m": torch.ones(1, 4, dtype=torch.int64)}, "range_m"),
            ({"range_m": torch.tensor([[1.0, float("inf"), 1.0, 1.0]])}, "range_m"),
            ({"mask": torch.ones(1, 3, dtype=torch.bool)}, "mask"),
            ({"jump_m": 0.0}, "jump_m"),
            ({"jump_m": float("nan")}, "jump_m"),
        ],
    )
    def test_exception(self, kwargs: dict, name: str) -> None:
        args = {"range_xy": torch.rand(1, 4, 2) * 3, "range_m": torch.ones(1, 4), **kwargs}
        with pytest.raises((ValueError, TypeError), match=name):
            depth_discontinuities(**args)

    @pytest.mark.parametrize(("batch", "num"), [(1, 0), (2, 0), (1, 1), (3, 40)])
    def test_cardinality(self, batch: int, num: int, device: torch.device) -> None:
        xy = torch.rand(batch, num, 2, device=device) * 6
        partner, edge = depth_discontinuities(xy, torch.rand(batch, num, device=device) * 10)
        assert partner.shape == edge.shape == (batch, num)
        nothing = torch.zeros(batch, num, dtype=torch.bool, device=device)
        partner, edge = depth_discontinuities(xy, torch.rand(batch, num, device=device), mask=nothing)
        assert (partner == -1).all() and not edge.any()

    @pytest.mark.parametrize("seed", range(3))
    @pytest.mark.parametrize("masked", [False, True])
    def test_feature_against_loop(self, seed: int, masked: bool, device: torch.device, dtype: torch.dtype) -> None:
        xy, ranges = _range_image_points(3, 12, 24, seed)
        rng = np.random.default_rng(seed + 100)
        xy = xy + rng.uniform(-0.3, 0.3, xy.shape)  # off the centres, in the same pixel
        xy[2, :40] = xy[2, 40:80]  # pixels shared by two points: the lower index takes part
        mask = rng.random(ranges.shape) > 0.2 if masked else None
        range_xy, range_m = (torch.from_numpy(a).to(device, dtype) for a in (xy, ranges))
        partner, edge = depth_discontinuities(
            range_xy, range_m, None if mask is None else torch.from_numpy(mask).to(device)
        )
        expected_partner, expected_edge = _loop_reference(
            range_xy.cpu().double().numpy(), range_m.cpu().double().numpy(), mask
        )
        assert partner.tolist() == expected_partner and edge.tolist() == expected_edge
        assert edge.any() and (partner >= 0).any() and not edge.all()

    def test_feature_frames_outside_the_first_quadrant(self) -> None:
        # Any frame works: negative cells and a grid that does not start at 0.
        xy, ranges = _range_image_points(1, 6, 10, seed=0)
        xy = xy - np.array([4.0, 3.0])
        partner, edge = depth_discontinuities(torch.from_numpy(xy), torch.from_numpy(ranges), jump_m=2.0)
        assert (partner.tolist(), edge.tolist()) == _loop_reference(xy, ranges, jump_m=2.0)

    def test_feature_real_frames(self, frames: dict) -> None:
        for frame in frames.values():
            c = frame.correspondences
            xy = c.range_xy[c.valid][None]  # (1, M, 2) range-pixel centres
            col, row = xy[0].long().unbind(-1)
            ranges = frame.range_image.data[3][row, col][None]  # (1, M) their range channel
            partner, edge = depth_discontinuities(xy, ranges)
            expected_partner, expected_edge = _loop_reference(xy.double().numpy(), ranges.numpy())
            assert partner.tolist() == expected_partner and edge.tolist() == expected_edge
            assert 0.01 < edge.float().mean() < 0.5

    def test_gradcheck_not_differentiable(self) -> None:
        xy, ranges = _range_image_points(1, 6, 10, seed=1)
        range_xy, range_m = (torch.from_numpy(a).requires_grad_() for a in (xy, ranges))
        partner, edge = depth_discontinuities(range_xy, range_m)
        assert not partner.requires_grad and not edge.requires_grad
        assert (partner.tolist(), edge.tolist()) == _loop_reference(xy, ranges)

    @pytest.mark.slow
    def test_dynamo(self, device: torch.device) -> None:
        # Data-dependent grid sizes: graph breaks are expected, the result must not change.
        torch._dynamo.reset()
        compiled = torch.compile(depth_discontinuities, backend="eager")
        range_xy, range_m = (torch.from_numpy(a).to(device) for a in _range_image_points(2, 8, 16, seed=2))
        for got, expected in zip(compiled(range_xy, range_m), depth_discontinuities(range_xy, range_m)):
            assert torch.equal(got, expected)
