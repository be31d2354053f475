"""HybridField: smoke, exceptions, shapes (no / masked / outside correspondences, levels that do and do not divide
the frame), values against a reference built from the raw correspondences and hand-derived cases, gradients,
torch.compile.

Reference: the algorithm of :mod:`fuseseg_geo.hybrid`'s docstring in numpy float64 loops, binning the raw
correspondences itself (pixel ``(floor(y), floor(x))`` inside the frame, masked ones left out, several in a pixel
averaged), footprints ``floor(i H / h) .. ceil((i + 1) H / h) - 1``, the 3 x 5 fill by explicit sums. By hand: a
frame fully covered with one correspondence per pixel gives back the source positions exactly at the input
resolution, and their block means at a level that divides the frame.

Gradients: the positions are differentiable in the source positions (exact positions and spline alike), in the
spline's tensors and in the query positions; they are piecewise constant in the correspondences' *target*
positions (binned by ``floor``) and in which pixel a query falls, so autograd gives exactly zero there and a move
across a pixel border jumps.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest
import torch
from hybrid_loops import level_positions_loops

from fuseseg_geo import HybridField, PolyharmonicSpline, SplineWarp, feature_pixel_centres
from fuseseg_geo.hybrid import FILL_KERNEL

FRAME = (8, 12)  # (H, W) of the target frame
HALF = (torch.float16, torch.bfloat16)


def _correspondences(
    batch: int = 1, fill: float = 0.7, seed: int = 0, dtype: torch.dtype = torch.float64
) -> tuple[torch.Tensor, torch.Tensor]:
    """Correspondences at jittered positions in a random subset of the frame's pixels, and a source position of
    an affine map plus a wave that a spline on a few of them cannot follow (float64, then cast)."""
    gen = torch.Generator().manual_seed(seed)
    centres = feature_pixel_centres(FRAME, FRAME, dtype=torch.float64)
    keep = torch.rand(len(centres), generator=gen) < fill
    target = centres[keep][None].repeat(batch, 1, 1)
    target = target + (torch.rand(target.shape, generator=gen, dtype=torch.float64) - 0.5) * 0.8  # same pixel
    wave = torch.stack([torch.sin(target[..., 1] * 0.9) * 2, torch.cos(target[..., 0] * 0.7) * 3], -1)
    return target.to(dtype), (3.0 * target + 7.0 + wave).to(dtype)


def _hybrid(
    target: torch.Tensor, source: torch.Tensor, mask: torch.Tensor | None = None, every: int = 5
) -> HybridField:
    """A hybrid field over a spline fitted on every ``every``-th correspondence."""
    return HybridField(PolyharmonicSpline.fit(target[:, ::every], source[:, ::every]), target, source, mask)


def _reference(
    field: HybridField,
    target: torch.Tensor,
    source: torch.Tensor,
    mask: torch.Tensor | None,
    level: tuple[int, int],
    frame: tuple[int, int],
) -> np.ndarray:
    """Level positions ``(B, h * w, 2)`` from the raw correspondences (module docstring), float64."""
    (h, w), (height, width) = level, frame
    centres = feature_pixel_centres(level, frame, dtype=field.dtype)[None].expand(target.shape[0], -1, -1)
    splines = field.spline(centres).detach().double().numpy().reshape(-1, h, w, 2)
    out = []
    for b in range(target.shape[0]):
        sums, counts = np.zeros((height, width, 2)), np.zeros((height, width))
        keeps = [True] * target.shape[1] if mask is None else mask[b].tolist()
        for (x, y), s, keep in zip(target[b].tolist(), source[b].detach().double().numpy(), keeps):
            if keep and 0 <= x < width and 0 <= y < height:
                sums[math.floor(y), math.floor(x)] += s
                counts[math.floor(y), math.floor(x)] += 1
        exact = sums / np.maximum(counts, 1)[..., None]
        cover = (counts > 0).astype(float)
        positions = level_positions_loops(exact, cover, splines[b])
        out.append(positions.reshape(-1, 2) * bool(field.valid[b]))
    return np.stack(out)


_T, _S = (t.float() for t in _correspondences())
_FIELD = _hybrid(_T, _S)

# (what is called, error type, the argument named in the message)
EXCEPTIONS: dict[str, tuple[Callable[[], object], type[Exception], str]] = {
    "spline not a spline": (lambda: HybridField(_T, _T, _S), TypeError, "spline"),
    "spline already hybrid": (lambda: HybridField(_FIELD, _T, _S), TypeError, "spline"),
    "target_xy other batch": (lambda: HybridField(_FIELD.spline, _T.expand(2, -1, -1), _S), ValueError, "target_xy"),
    "target_xy 3 columns": (lambda: HybridField(_FIELD.spline, torch.rand(1, 5, 3), _S), ValueError, "target_xy"),
    "source_xy other count": (lambda: HybridField(_FIELD.spline, _T, _S[:, 1:]), ValueError, "source_xy"),
    "mask other count": (
        lambda: HybridField(_FIELD.spline, _T, _S, torch.ones(1, 3, dtype=torch.bool)),
        ValueError,
        "mask",
    ),
    "query_xy other batch": (lambda: _FIELD.positions(torch.rand(2, 3, 2)), ValueError, "query_xy"),
    "query_xy called 3 columns": (lambda: _FIELD(torch.rand(1, 3, 3)), ValueError, "query_xy"),
    "level_size zero": (lambda: _FIELD.level_positions((0, 4), FRAME), ValueError, "level_size"),
    "frame_size short": (lambda: _FIELD.level_positions((4, 4), (8,)), ValueError, "frame_size"),
    "fit refused": (lambda: HybridField.fit(_T, _S), TypeError, r"HybridField\(spline, target_xy"),
    "from_kornia refused": (lambda: HybridField.from_kornia(_T, _T, torch.rand(1, 3, 2)), TypeError, "kornia"),
    "to_tensors refused": (lambda: _FIELD.to_tensors(), TypeError, r"field\.spline\.to_tensors"),
    "to_kornia refused": (lambda: _FIELD.to_kornia(), TypeError, "spline part"),
    "to integer dtype": (lambda: _FIELD.to(dtype=torch.int32), TypeError, "dtype"),
}


class TestHybridField:
    def test_smoke(self, device: torch.device, dtype: torch.dtype) -> None:
        target, source = (t.to(device=device, dtype=dtype) for t in _correspondences())
        field = _hybrid(target, source)
        stored = torch.float32 if dtype in HALF else dtype
        assert isinstance(field, PolyharmonicSpline) and field.dtype == stored and field.device.type == device.type
        assert repr(field).startswith("HybridField(order=1, batch=1, centers=")
        assert field.exact.shape == (1, 2, *FRAME) and field.coverage.shape == (1, 1, *FRAME)
        positions = field.level_positions((4, 6), FRAME)
        assert positions.shape == (1, 24, 2) and positions.dtype == stored and torch.isfinite(positions).all()
        assert field(target).shape == (1, target.shape[1], 2)

    @pytest.mark.parametrize("case", list(EXCEPTIONS))
    def test_exception(self, case: str) -> None:
        call, error, name = EXCEPTIONS[case]
        with pytest.raises(error, match=name):
            call()

    @pytest.mark.parametrize(
        ("batch", "level", "frame"),
        [
            (1, (8, 12), (8, 12)),
            (2, (4, 3), (8, 12)),
            (3, (3, 5), (8, 12)),
            (2, (1, 1), (8, 12)),
            (1, (5, 7), (10, 16)),
        ],
    )
    def test_cardinality(
        self, batch: int, level: tuple[int, int], frame: tuple[int, int], device: torch.device
    ) -> None:
        target, source = (t.float().to(device) for t in _correspondences(batch=batch, seed=batch))
        field = _hybrid(target, source)
        assert field.level_positions(level, frame).shape == (batch, level[0] * level[1], 2)
        for count in (0, 1, 17):
            assert field(torch.rand(batch, count, 2, device=device) * 12).shape == (batch, count, 2)
        assert field.exact.shape[:2] == (batch, 2) and field.coverage.shape[:2] == (batch, 1)
        target_xy, source_xy, mask = field.correspondences
        assert target_xy.shape == source_xy.shape == target.shape and mask is None

    def test_cardinality_no_usable_correspondences(self, device: torch.device) -> None:
        # none at all, all masked, all outside the frame (negative positions): no exact positions anywhere, so
        # the hybrid is its spline
        target, source = (t.float().to(device) for t in _correspondences())
        spline = PolyharmonicSpline.fit(target[:, ::5], source[:, ::5])
        centres = feature_pixel_centres((4, 6), FRAME, device=device)[None]
        fields = {
            "none": HybridField(spline, target[:, :0], source[:, :0]),
            "masked": HybridField(spline, target, source, torch.zeros(1, target.shape[1], dtype=torch.bool)),
            "outside": HybridField(spline, -1.0 - target, source),
        }
        for name, field in fields.items():
            assert field.coverage.sum() == 0, name
            torch.testing.assert_close(field.level_positions((4, 6), FRAME), spline(centres), msg=name)
            torch.testing.assert_close(field(centres), spline(centres), msg=name)

    def test_cardinality_invalid_spline(self, device: torch.device) -> None:
        # a degenerate spline (collinear control points) makes the sample invalid: zero positions, as the spline
        target, source = (t.float().to(device) for t in _correspondences(batch=2))
        line = target.clone()
        line[1, :, 1] = line[1, :, 0] / 2
        spline = PolyharmonicSpline.fit(line[:, ::5], source[:, ::5])
        assert spline.valid.tolist() == [True, False]
        field = HybridField(spline, target, source)
        positions = field.level_positions((4, 6), FRAME)
        assert torch.equal(positions[1], torch.zeros_like(positions[1])) and positions[0].abs().sum() > 0
        assert torch.equal(field(target)[1], torch.zeros_like(target[1]))

    @pytest.mark.parametrize(
        ("level", "frame"), [((8, 12), (8, 12)), ((4, 6), (8, 12)), ((3, 5), (8, 12)), ((4, 8), (10, 16))]
    )
    def test_feature_against_raw_reference(
        self,
        level: tuple[int, int],
        frame: tuple[int, int],
        device: torch.device,
        dtype: torch.dtype,
        tolerance: object,
    ) -> None:
        # Two samples; shared pixels (a correspondence duplicated at another spot of its pixel, with another source
        # position), masked entries (NaN behind the mask), points outside the frame and a frame larger than the grid.
        target, source = _correspondences(batch=2, seed=3)
        twin = target[:, :6] + 0.05
        target = torch.cat([target, twin, torch.tensor([[[-0.5, 2.0], [30.0, 1.0]]] * 2, dtype=torch.float64)], 1)
        source = torch.cat([source, source[:, :6] + torch.tensor([1.5, -2.0]).double(), source[:, :2] * 2], 1)
        mask = torch.rand(target.shape[:2], generator=torch.Generator().manual_seed(1)) > 0.15
        source = source.masked_fill(~mask[..., None], float("nan"))
        spline_mask = mask[:, ::5]
        spline = PolyharmonicSpline.fit(target[:, ::5], source[:, ::5], mask=spline_mask)
        work = torch.float32 if dtype in HALF else dtype  # a half-precision field works in float32
        target, source = target.to(dtype), source.to(dtype)  # the reference sees the same rounded input
        field = HybridField(spline.to(device, work), target.to(device), source.to(device), mask.to(device))
        got = field.level_positions(level, frame).cpu().double()
        expected = torch.from_numpy(_reference(field.to("cpu"), target.double(), source.double(), mask, level, frame))
        rtol, atol = tolerance(work)
        torch.testing.assert_close(got, expected, rtol=rtol, atol=atol * 100)  # positions ~50 px

    def test_feature_full_coverage_is_exact(self, device: torch.device) -> None:
        # one correspondence in every pixel of the frame: the exact positions come back at the input resolution,
        # their 2 x 3 block means at a level that divides the frame by (2, 3), whatever the spline says
        target, source = (t.to(device) for t in _correspondences(fill=1.1))
        field = _hybrid(target, source, every=9)
        assert field.coverage.all()
        order = (target[0, :, 1].floor() * FRAME[1] + target[0, :, 0].floor()).argsort()
        grid = source[0, order].reshape(*FRAME, 2)  # row-major by pixel
        torch.testing.assert_close(field.level_positions(FRAME, FRAME)[0], grid.reshape(-1, 2), rtol=0, atol=1e-12)
        blocks = grid.reshape(4, 2, 4, 3, 2).mean((1, 3)).reshape(-1, 2)
        torch.testing.assert_close(field.level_positions((4, 4), FRAME)[0], blocks, rtol=0, atol=1e-12)
        centres = feature_pixel_centres(FRAME, FRAME, device=device, dtype=torch.float64)[None]
        torch.testing.assert_close(field(centres)[0], grid.reshape(-1, 2), rtol=0, atol=1e-12)  # exact where known

    def test_feature_positions_are_the_input_resolution_map(self, device: torch.device) -> None:
        # positions(q) = spline(q) + the input-resolution residual of q's pixel (none outside the grid)
        target, source = (t.to(device) for t in _correspondences(seed=5))
        field = _hybrid(target, source)
        height, width = field.exact.shape[-2:]
        grid_size = (height + len(FILL_KERNEL) // 2, width + len(FILL_KERNEL[0]) // 2)
        residual = field.level_positions(grid_size, grid_size) - field.spline(
            feature_pixel_centres(grid_size, grid_size, device=device, dtype=torch.float64)[None]
        )
        gen = torch.Generator().manual_seed(6)
        query = (torch.rand(1, 40, 2, generator=gen, dtype=torch.float64) * 20 - 3).to(device)
        cell = query.floor().long()
        inside = (cell >= 0).all(-1) & (cell[..., 0] < grid_size[1]) & (cell[..., 1] < grid_size[0])
        assert inside.any() and not inside.all()
        picked = residual[0, (cell[..., 1] * grid_size[1] + cell[..., 0]).clamp(0, residual.shape[1] - 1)[0]]
        expected = field.spline(query) + picked[None] * inside[..., None]
        torch.testing.assert_close(field(query), expected, rtol=1e-12, atol=1e-10)

    def test_feature_to_and_detach(self, device: torch.device, dtype: torch.dtype, tolerance: object) -> None:
        target, source = _correspondences()
        field = _hybrid(target, source.requires_grad_())
        moved = field.to(device, dtype)
        assert isinstance(moved, HybridField) and moved.dtype == dtype and moved.device.type == device.type
        assert moved.correspondences[0].dtype == dtype
        rtol, atol = tolerance(dtype)
        expected = field.level_positions((4, 6), FRAME).detach()
        torch.testing.assert_close(
            moved.level_positions((4, 6), FRAME).cpu().double(), expected, rtol=rtol, atol=atol * 100
        )
        detached = field.detach()
        assert isinstance(detached, HybridField) and not detached.level_positions((4, 6), FRAME).requires_grad

    def test_gradcheck(self, device: torch.device) -> None:
        # w.r.t. the source positions (the exact positions and the spline's values) and the spline's centres
        target, source = (t.to(device) for t in _correspondences(fill=0.5, seed=7))
        index = torch.arange(0, target.shape[1], 6)

        def fn(centres: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
            field = HybridField(PolyharmonicSpline.fit(centres, s[:, index]), target, s)
            return field.level_positions((4, 6), FRAME)

        inputs = (target[:, index].clone().requires_grad_(), source.clone().requires_grad_())
        assert torch.autograd.gradcheck(fn, inputs, fast_mode=True)

    def test_gradcheck_queries(self, device: torch.device) -> None:
        # in the query positions the residual is piecewise constant: the derivative is the spline's
        target, source = (t.to(device) for t in _correspondences(seed=8))
        field = _hybrid(target, source)
        query = (feature_pixel_centres((3, 4), FRAME, device=device, dtype=torch.float64)[None] + 0.3).requires_grad_()
        assert torch.autograd.gradcheck(field, (query,), fast_mode=True)
        (grad,) = torch.autograd.grad(field(query).square().sum(), query)
        (expected,) = torch.autograd.grad((field(query).detach() * 2 * field.spline(query)).sum(), query)
        torch.testing.assert_close(grad, expected)

    def test_gradient_is_piecewise_constant_in_target_positions(self, device: torch.device) -> None:
        # documented: correspondences are binned by floor(target): zero gradient, no change within a pixel, a jump
        # across a pixel border
        target, source = (t.to(device) for t in _correspondences(seed=9))
        spline = PolyharmonicSpline.fit(target[:, ::5], source[:, ::5])
        moving, source = target.clone().requires_grad_(), source.clone().requires_grad_()
        positions = HybridField(spline, moving, source).level_positions(FRAME, FRAME)
        grad, source_grad = torch.autograd.grad(positions.sum(), (moving, source), materialize_grads=True)
        assert torch.equal(grad, torch.zeros_like(grad)) and source_grad.abs().sum() > 0
        within = target + (target.floor() + 0.5 - target) * 0.9  # towards the pixel centre
        torch.testing.assert_close(HybridField(spline, within, source).level_positions(FRAME, FRAME), positions)
        across = target.clone()
        across[0, 0, 0] = target[0, 0, 0].floor() - 0.5  # into the pixel on the left
        assert not torch.allclose(HybridField(spline, across, source).level_positions(FRAME, FRAME), positions)

    def test_dynamo(self, device: torch.device) -> None:
        # building the field and its level positions (what SplineWarp.forward calls) trace in one graph
        torch._dynamo.reset()
        target, source = (t.float().to(device) for t in _correspondences(batch=2))
        spline = PolyharmonicSpline.fit(target[:, ::5], source[:, ::5])
        mask = torch.ones(target.shape[:2], dtype=torch.bool, device=device)
        mask[1, ::3] = False

        def levels(t: torch.Tensor, s: torch.Tensor, m: torch.Tensor) -> list[torch.Tensor]:
            field = HybridField(spline, t, s, m)
            return [field.level_positions(level, FRAME) for level in ((4, 6), (3, 5))]

        compiled = torch.compile(levels, fullgraph=True, backend="aot_eager")
        for got, expected in zip(compiled(target, source, mask), levels(target, source, mask)):
            torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-4)

    @pytest.mark.slow  # a few seconds of compilation
    def test_dynamo_positions(self, device: torch.device) -> None:
        # positions at arbitrary points size their residual grid from the data (the extent of the correspondences),
        # a data-dependent shape: they compile with a graph break, not as one graph
        torch._dynamo.reset()
        target, source = (t.float().to(device) for t in _correspondences())
        field = _hybrid(target, source)
        query = torch.rand(1, 30, 2, device=device) * 12
        compiled = torch.compile(lambda f, q: f(q), backend="aot_eager")
        torch.testing.assert_close(compiled(field, query), field(query), rtol=1e-5, atol=1e-4)

    def test_through_the_module(self, device: torch.device) -> None:
        # SplineWarp(mode="hybrid") builds this field from its fit's correspondences
        target, source = (t.float().to(device) for t in _correspondences(batch=2))
        field = SplineWarp(6, mode="hybrid").fit(target, source)
        assert isinstance(field, HybridField)
        rebuilt = HybridField(field.spline, target, source)
        torch.testing.assert_close(field.level_positions((4, 6), FRAME), rebuilt.level_positions((4, 6), FRAME))
