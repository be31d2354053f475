"""SplineWarp: smoke, exceptions, shapes (no correspondences, too few, collinear, ragged batches), values against
grid_sample and hand-derived affine warps, gradients, torch.compile; fit + forward.

References: any spline order reproduces an affine map exactly, and an affine map from the target frame to the
source frame is an affine map between grid_sample's normalised coordinates, so the warp of an affine
correspondence set equals ``F.affine_grid`` + ``F.grid_sample`` (border padding inside the source frame, zero
outside), with the ``theta`` derived by hand below. Gradients: the warp is differentiable with respect to the
features, the source positions and (for a fixed choice of control points) the target positions; the farthest point
sampling that chooses the control points is piecewise constant in the target positions.
"""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch
import torch.nn.functional as F

from fuseseg_geo import SplineWarp

TARGET_FRAME = (16, 24)  # (H, W)
SOURCE_FRAME = (32, 40)
SIZES = {"target_frame_size": TARGET_FRAME, "source_frame_size": SOURCE_FRAME}
HALF = (torch.float16, torch.bfloat16)


def _correspondences(
    batch: int = 2, num: int = 30, seed: int = 0, dtype: torch.dtype = torch.float64
) -> tuple[torch.Tensor, torch.Tensor]:
    """Target positions in the target frame; source positions of a smooth, non-affine warp into the source frame."""
    gen = torch.Generator().manual_seed(seed)
    (height, width), (src_h, src_w) = TARGET_FRAME, SOURCE_FRAME
    target = torch.rand(batch, num, 2, generator=gen, dtype=torch.float64) * torch.tensor([width, height]).double()
    x, y = target.unbind(-1)
    source = torch.stack([x * src_w / width + torch.sin(y / 3), y * src_h / height + 0.5 * torch.cos(x / 4)], -1)
    return target.to(dtype), source.to(dtype)


def _affine(target: torch.Tensor, matrix: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    return target @ matrix.transpose(-1, -2).to(target.dtype) + shift.to(target.dtype)


def _affine_reference(
    image: torch.Tensor, matrix: torch.Tensor, shift: torch.Tensor, target_size: tuple[int, int]
) -> torch.Tensor:
    """grid_sample of ``image`` through the affine warp ``p_s = matrix p_t + shift`` (pixels, corner convention).

    With ``p_t = (u_t + 1) T / 2`` and ``u_s = 2 p_s / S - 1`` per axis (``T``, ``S``: frame widths and heights,
    x first), ``u_s = theta [u_t, 1]`` with ``theta = [diag(2 / S) A diag(T / 2) | diag(2 / S) (A T / 2 + t) - 1]``.
    """
    t_size = torch.tensor(TARGET_FRAME[::-1], dtype=torch.float64)
    s_size = torch.tensor(SOURCE_FRAME[::-1], dtype=torch.float64)
    linear = torch.diag(2 / s_size) @ matrix.double() @ torch.diag(t_size / 2)
    offset = torch.diag(2 / s_size) @ (matrix.double() @ (t_size / 2) + shift.double()) - 1
    theta = torch.cat([linear, offset[:, None]], 1).expand(image.shape[0], -1, -1).to(image.dtype)
    grid = F.affine_grid(theta, (image.shape[0], image.shape[1], *target_size), align_corners=False)
    sampled = F.grid_sample(image, grid, mode="bilinear", padding_mode="border", align_corners=False)
    inside = ((grid >= -1) & (grid < 1)).all(-1)  # inside the source frame: [0, W) x [0, H)
    return sampled * inside[:, None].to(sampled.dtype)


_T, _S = (t.float() for t in _correspondences(batch=1, num=8))
_FEATURES = torch.rand(1, 3, 8, 10)
_NAN_S = _S.clone()
_NAN_S[0, 5, 1] = float("nan")


def _forward(source: torch.Tensor = _FEATURES, **sizes: object) -> torch.Tensor:
    warp = SplineWarp(6)
    return warp(source, warp.fit(_T, _S), **{"target_size": (4, 6), **SIZES, **sizes})


# (what is called, error type, the argument named in the message)
EXCEPTIONS: dict[str, tuple[Callable[[], object], type[Exception], str]] = {
    "num_control_points 0": (lambda: SplineWarp(0), ValueError, "num_control_points"),
    "num_control_points float": (lambda: SplineWarp(6.0), ValueError, "num_control_points"),
    # bool is an int subclass: True must not pass for 1
    "num_control_points bool": (lambda: SplineWarp(True), ValueError, "num_control_points"),
    "order 0": (lambda: SplineWarp(6, order=0), ValueError, "order"),
    "order bool": (lambda: SplineWarp(6, order=True), ValueError, "order"),
    "regularization negative": (lambda: SplineWarp(6, regularization=-1.0), ValueError, "regularization"),
    "sampler unknown": (lambda: SplineWarp(6, sampler="random"), ValueError, "sampler"),
    "occlusion unknown": (lambda: SplineWarp(6, occlusion="hide"), ValueError, "occlusion"),
    "mode unknown": (lambda: SplineWarp(6, mode="exact"), ValueError, "mode"),
    "edge_fraction above 1": (lambda: SplineWarp(6, edge_fraction=1.5), ValueError, "edge_fraction"),
    "jump_m zero": (lambda: SplineWarp(6, jump_m=0.0), ValueError, "jump_m"),
    "occlusion_radius_px negative": (lambda: SplineWarp(6, occlusion_radius_px=-1), ValueError, "occlusion_radius"),
    "target_xy 3 columns": (
        lambda: SplineWarp(6).fit(torch.rand(1, 8, 3), torch.rand(1, 8, 3)),
        ValueError,
        "target_xy",
    ),
    "target_xy integer": (lambda: SplineWarp(6).fit(_T.long(), _S.long()), TypeError, "target_xy"),
    "target_xy non-finite": (lambda: SplineWarp(6).fit(_NAN_S, _S), ValueError, "target_xy holds 1 non-finite"),
    "source_xy other count": (lambda: SplineWarp(6).fit(_T, _S[:, :7]), ValueError, "source_xy"),
    "source_xy other dtype": (lambda: SplineWarp(6).fit(_T, _S.double()), TypeError, "source_xy"),
    "source_xy other device": (lambda: SplineWarp(6).fit(_T, _S.to("meta")), ValueError, "source_xy"),
    # NaN away from any control point: the fit would not see it, the message must still name the argument
    "source_xy non-finite": (lambda: SplineWarp(2).fit(_T, _NAN_S), ValueError, "source_xy holds 1 non-finite"),
    "mask float": (lambda: SplineWarp(6).fit(_T, _S, torch.ones(1, 8)), TypeError, "mask"),
    "mask shape": (lambda: SplineWarp(6).fit(_T, _S, torch.ones(1, 7, dtype=torch.bool)), ValueError, "mask"),
    "drop without depth": (lambda: SplineWarp(6, occlusion="drop").fit(_T, _S), ValueError, "depth"),
    "depth shape": (
        lambda: SplineWarp(6, occlusion="drop").fit(_T, _S, depth=torch.rand(1, 7)),
        ValueError,
        "depth",
    ),
    "edge_aware without target_range": (lambda: SplineWarp(6, sampler="edge_aware").fit(_T, _S), ValueError, "range"),
    "target_range shape": (
        lambda: SplineWarp(6, sampler="edge_aware").fit(_T, _S, target_range=torch.rand(2, 8)),
        ValueError,
        "target_range",
    ),
    "forward without sizes": (lambda: SplineWarp(6)(_FEATURES, SplineWarp(6).fit(_T, _S)), TypeError, "target_size"),
    "forward target_size zero": (lambda: _forward(target_size=(0, 6)), ValueError, "target_size"),
    "forward target_frame_size float": (lambda: _forward(target_frame_size=(16.0, 24)), ValueError, "target_frame"),
    "forward source_frame_size short": (lambda: _forward(source_frame_size=(32,)), ValueError, "source_frame_size"),
    "forward source 3-d": (lambda: _forward(_FEATURES[0]), ValueError, "source"),
    "forward source other batch": (lambda: _forward(_FEATURES.expand(2, -1, -1, -1)), ValueError, "source"),
    # the features are forward's `source`: the functional form's checks must not call them `image`
    "forward source integer": (lambda: _forward(_FEATURES.long()), TypeError, "source must be a floating"),
    "forward source other device": (lambda: _forward(_FEATURES.to("meta")), ValueError, "source is on meta"),
    "forward field kornia tuple": (
        lambda: SplineWarp(6)(_FEATURES, (_T, _S, _S[:, :3]), target_size=(4, 6), **SIZES),
        TypeError,
        "field must be a PolyharmonicSpline",
    ),
    "positions query_xy 3 columns": (
        lambda: SplineWarp(6).positions(SplineWarp(6).fit(_T, _S), torch.rand(1, 4, 3)),
        ValueError,
        "query_xy",
    ),
}


class TestSplineWarp:
    def test_smoke(self, device: torch.device, dtype: torch.dtype) -> None:
        target, source = (t.to(device=device, dtype=dtype) for t in _correspondences(batch=1, num=20))
        warp = SplineWarp(8)
        assert repr(warp) == "SplineWarp(num_control_points=8, order=1, regularization=0.0)"
        field = warp.fit(target, source)
        assert field.num_centers == 8 and field.valid.tolist() == [True]
        assert field.dtype == (torch.float32 if dtype in HALF else dtype)  # half input is fitted in float32
        features = torch.rand(1, 3, 8, 10, device=device).to(dtype)
        out = warp(features, field, target_size=(4, 6), **SIZES)
        assert out.shape == (1, 3, 4, 6) and out.dtype == dtype and out.device.type == device.type
        assert torch.isfinite(out).all()

    @pytest.mark.parametrize("case", list(EXCEPTIONS))
    def test_exception(self, case: str) -> None:
        call, error, name = EXCEPTIONS[case]
        with pytest.raises(error, match=name):
            call()

    @pytest.mark.parametrize(
        ("batch", "num", "controls", "channels", "feature_size", "target_size"),
        [
            (1, 30, 6, 3, (8, 10), (4, 6)),
            (3, 12, 48, 1, (32, 40), (16, 24)),  # more control points than correspondences: masked slots
            (2, 40, 12, 0, (5, 7), (3, 5)),  # no channels
            (2, 30, 3, 2, (1, 1), (1, 1)),
        ],
    )
    def test_cardinality(
        self,
        batch: int,
        num: int,
        controls: int,
        channels: int,
        feature_size: tuple[int, int],
        target_size: tuple[int, int],
        device: torch.device,
    ) -> None:
        target, source = (t.float().to(device) for t in _correspondences(batch=batch, num=num))
        warp = SplineWarp(controls)
        field = warp.fit(target, source)
        assert field.num_centers == controls and field.valid.all()
        out = warp(torch.rand(batch, channels, *feature_size, device=device), field, target_size=target_size, **SIZES)
        assert out.shape == (batch, channels, *target_size)
        assert warp.feature_positions(field, target_size, TARGET_FRAME).shape == (
            batch,
            target_size[0] * target_size[1],
            2,
        )
        assert warp.positions(field, target).shape == (batch, num, 2)

    def test_cardinality_empty_batch(self, device: torch.device) -> None:
        target, source = (t.float().to(device) for t in _correspondences(batch=0, num=10))
        warp = SplineWarp(6)
        out = warp(torch.rand(0, 2, 8, 10, device=device), warp.fit(target, source), target_size=(4, 6), **SIZES)
        assert out.shape == (0, 2, 4, 6)

    @pytest.mark.parametrize(
        "points",
        [
            [],  # no correspondences
            [[3.0, 4.0], [9.0, 2.0]],  # fewer than 3
            [[1.0, 1.0], [5.0, 3.0], [9.0, 5.0], [21.0, 11.0]],  # collinear
            [[4.0, 4.0]] * 5,  # one point five times
        ],
        ids=["none", "two", "collinear", "repeated"],
    )
    def test_cardinality_degenerate_correspondences(self, points: list[list[float]], device: torch.device) -> None:
        # documented: a sample without 3 usable, non-collinear control points gets valid == False and zero features
        target = torch.tensor(points, device=device).reshape(1, -1, 2)
        warp = SplineWarp(6)
        field = warp.fit(target, 1.5 * target + 1.0)
        assert field.valid.tolist() == [False]
        out = warp(torch.rand(1, 2, 8, 10, device=device), field, target_size=(4, 6), **SIZES)
        assert out.shape == (1, 2, 4, 6) and torch.equal(out, torch.zeros_like(out))

    def test_cardinality_ragged_batch_of_real_frames(self, frames: dict[str, object]) -> None:
        # two real frames with different correspondence counts, zero-padded behind a mask: each sample of the
        # batched warp equals the warp of that frame alone
        warp = SplineWarp(48)
        pairs = [(f.target_xy[0], f.source_xy[0]) for f in frames.values()]
        count = max(len(t) for t, _ in pairs)
        target = torch.zeros(len(pairs), count, 2)
        source = torch.zeros(len(pairs), count, 2)
        mask = torch.zeros(len(pairs), count, dtype=torch.bool)
        for b, (t, s) in enumerate(pairs):
            target[b, : len(t)], source[b, : len(s)], mask[b, : len(t)] = t, s, True
        features = torch.rand(len(pairs), 4, 47, 156)
        sizes = {"target_size": (64, 128), "target_frame_size": (64, 512), "source_frame_size": (375, 1242)}
        batched = warp(features, warp.fit(target, source, mask), **sizes)
        for b, (t, s) in enumerate(pairs):
            alone = warp(features[b : b + 1], warp.fit(t[None], s[None]), **sizes)
            torch.testing.assert_close(batched[b : b + 1], alone, rtol=1e-4, atol=1e-5)

    @pytest.mark.parametrize("order", [1, 2])
    @pytest.mark.parametrize("target_size", [(16, 24), (8, 8), (5, 7)])
    def test_feature_affine_warp_against_grid_sample(
        self, order: int, target_size: tuple[int, int], device: torch.device, dtype: torch.dtype, tolerance: object
    ) -> None:
        # Part of the target frame maps outside the source frame (zero there); a shear and anisotropic scales.
        matrix = torch.tensor([[1.9, 0.4], [-0.3, 1.7]])
        shift = torch.tensor([-3.0, 2.5])
        target, _ = _correspondences(batch=2, num=25, seed=1)
        warp = SplineWarp(12, order=order)
        work = torch.promote_types(dtype, torch.float32)  # half precision: half features, float32 positions
        field = warp.fit(target.to(device, work), _affine(target, matrix, shift).to(device, work))
        image = torch.rand(2, 3, 20, 16, dtype=torch.float64)
        out = warp(image.to(device=device, dtype=dtype), field, target_size=target_size, **SIZES)
        expected = _affine_reference(image, matrix, shift, target_size)
        assert (expected == 0).any() and (expected != 0).any()  # both regimes are exercised
        rtol, atol = tolerance(dtype)
        torch.testing.assert_close(out.cpu().double(), expected, rtol=rtol, atol=atol)

    def test_feature_spline_positions_through_grid_sample(self, device: torch.device) -> None:
        # a non-affine warp: forward is grid_sample (border inside the source frame, zero outside) at the spline's
        # values at the feature pixels' centres, written out here by hand
        target, source = (t.to(device) for t in _correspondences(num=40, seed=2))
        warp = SplineWarp(16, order=2)
        field = warp.fit(target, source)
        (height, width), (src_h, src_w) = TARGET_FRAME, SOURCE_FRAME
        rows, cols = 6, 8
        ys, xs = torch.meshgrid(
            (torch.arange(rows, dtype=torch.float64) + 0.5) * height / rows,
            (torch.arange(cols, dtype=torch.float64) + 0.5) * width / cols,
            indexing="ij",
        )
        query = torch.stack([xs, ys], -1).reshape(1, -1, 2).expand(2, -1, -1).to(device)
        positions = field(query)
        grid = (2 * positions / torch.tensor([src_w, src_h], dtype=torch.float64, device=device) - 1).reshape(
            2, rows, cols, 2
        )
        image = torch.rand(2, 2, 9, 11, dtype=torch.float64, device=device)
        expected = F.grid_sample(image, grid, mode="bilinear", padding_mode="border", align_corners=False)
        inside = ((positions >= 0) & (positions < torch.tensor([src_w, src_h], device=device))).all(-1)
        expected = expected * inside.reshape(2, 1, rows, cols)
        out = warp(image, field, target_size=(rows, cols), **SIZES)
        torch.testing.assert_close(out, expected, rtol=1e-12, atol=1e-12)

    def test_gradcheck(self, device: torch.device) -> None:
        # With as many control points as correspondences, farthest point sampling picks all of them whatever their
        # order, so the warp is smooth in the target positions too (a choice of fewer points is piecewise constant
        # in them). Positions stay inside the source frame, away from the zero-outside step.
        target, source = (t.to(device) for t in _correspondences(batch=1, num=7, seed=3))
        features = torch.rand(1, 2, 6, 7, dtype=torch.float64, device=device)
        warp = SplineWarp(7)

        def fn(f: torch.Tensor, t: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
            return warp(f, warp.fit(t, s), target_size=(3, 4), **SIZES)

        inputs = tuple(x.clone().requires_grad_() for x in (features, target, source))
        assert torch.autograd.gradcheck(fn, inputs, fast_mode=True)

    def test_gradcheck_regularized_order_2(self, device: torch.device) -> None:
        target, source = (t.to(device) for t in _correspondences(batch=2, num=6, seed=4))
        features = torch.rand(2, 1, 5, 6, dtype=torch.float64, device=device)
        warp = SplineWarp(6, order=2, regularization=0.05)

        def fn(f: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
            return warp(f, warp.fit(target, s), target_size=(2, 3), **SIZES)

        inputs = tuple(x.clone().requires_grad_() for x in (features, source))
        assert torch.autograd.gradcheck(fn, inputs, fast_mode=True)

    def test_dynamo(self, device: torch.device) -> None:
        # fit + forward in one graph, and one graph for any correspondence count (ragged, masked batches)
        from torch._dynamo.testing import CompileCounterWithBackend

        torch._dynamo.reset()
        counter = CompileCounterWithBackend("aot_eager")
        warp = SplineWarp(6)

        def fit_and_warp(t: torch.Tensor, s: torch.Tensor, m: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
            return warp(f, warp.fit(t, s, m), target_size=(4, 6), **SIZES)

        compiled = torch.compile(fit_and_warp, fullgraph=True, backend=counter)
        features = torch.rand(2, 3, 8, 10, device=device)
        for num in (20, 27):
            target, source = (t.float().to(device) for t in _correspondences(num=num, seed=num))
            mask = torch.ones(2, num, dtype=torch.bool, device=device)
            mask[1, num // 2 :] = False
            for tensor in (target, source, mask):
                torch._dynamo.mark_dynamic(tensor, 1)
            expected = fit_and_warp(target, source, mask, features)
            torch.testing.assert_close(compiled(target, source, mask, features), expected, rtol=1e-5, atol=1e-5)
        assert counter.frame_count == 1

    def test_dynamo_occlusion_drop(self) -> None:
        # the z-buffer is sized by the data: the occlusion test is an opaque op, so fullgraph still traces
        torch._dynamo.reset()
        warp = SplineWarp(6, occlusion="drop")
        target, source = (t.float() for t in _correspondences(num=20))
        depth = torch.rand(2, 20) * 10 + 1

        def fit_and_warp(t: torch.Tensor, s: torch.Tensor, d: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
            return warp(f, warp.fit(t, s, depth=d), target_size=(4, 6), **SIZES)

        features = torch.rand(2, 3, 8, 10)
        compiled = torch.compile(fit_and_warp, fullgraph=True, backend="aot_eager")
        torch.testing.assert_close(
            compiled(target, source, depth, features), fit_and_warp(target, source, depth, features)
        )
