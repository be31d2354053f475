"""PolyharmonicSpline: smoke, exceptions, shapes (degenerate input included), values against scipy and kornia,
gradients, torch.compile; fit / __call__, to_kornia / from_kornia and .to() / .detach().

References: scipy's ``RBFInterpolator`` with ``degree=1`` is the same interpolant (kernel ``"linear"`` is order 1,
``"thin_plate_spline"`` order 2); kornia 0.9.2's ``get_tps_transform`` / ``warp_points_tps`` is the order-2 spline
in pixel units; and by hand: the affine part holds every affine map exactly, so a spline fitted to affine values
reproduces the map everywhere with zero kernel weights, for any order.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable

import numpy as np
import pytest
import torch
from kornia.geometry.transform import get_tps_transform, warp_points_tps
from scipy.interpolate import RBFInterpolator

from fuseseg_geo import PolyharmonicSpline, SplineWarp

SCIPY_KERNEL = {1: "linear", 2: "thin_plate_spline"}
FRAME = (512.0, 64.0)  # (W, H) of a range image: anisotropic, pixel units
HALF = (torch.float16, torch.bfloat16)


def _problem(
    batch: int = 2, num: int = 20, queries: int = 30, seed: int = 0, dtype: torch.dtype = torch.float64
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Centres and queries in a range frame and a smooth, warp-like field at the centres (float64, then cast)."""
    gen = torch.Generator().manual_seed(seed)
    scale = torch.tensor(FRAME, dtype=torch.float64)
    centers = torch.rand(batch, num, 2, generator=gen, dtype=torch.float64) * scale
    x, y = centers.unbind(-1)
    values = torch.stack([2.4 * x + 20 * torch.sin(y / 9), 5.9 * y + 8 * torch.cos(x / 40)], -1)
    query = torch.rand(batch, queries, 2, generator=gen, dtype=torch.float64) * scale
    return centers.to(dtype), values.to(dtype), query.to(dtype)


def _stored(dtype: torch.dtype) -> torch.dtype:
    """The documented storage dtype of a spline fitted on ``dtype`` input."""
    return torch.float32 if dtype in HALF else dtype


def _kornia_fit(centers: torch.Tensor, values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)  # kornia 0.9.2's notice on which argument holds the centres
        return get_tps_transform(centers, values)


def _fitted(order: int = 2) -> PolyharmonicSpline:
    centers, values, _ = _problem(batch=1, num=6, dtype=torch.float32)
    return PolyharmonicSpline.fit(centers, values, order=order)


_C, _V, _Q = (t.float() for t in _problem(batch=1, num=6, queries=4))
_NAN_V = _V.clone()
_NAN_V[0, 3, 1] = float("nan")
_NAN_C = _C.clone()
_NAN_C[0, 2, 0] = float("nan")

# (what is called, error type, the argument named in the message)
EXCEPTIONS: dict[str, tuple[Callable[[], object], type[Exception], str]] = {
    "centers not a tensor": (lambda: PolyharmonicSpline.fit(_C.tolist(), _V), TypeError, "centers"),
    "centers unbatched": (lambda: PolyharmonicSpline.fit(_C[0], _V[0]), ValueError, "centers"),
    "centers integer": (lambda: PolyharmonicSpline.fit(_C.long(), _V.long()), TypeError, "centers"),
    "centers non-finite": (lambda: PolyharmonicSpline.fit(_NAN_C, _V), ValueError, "centers holds 1 non-finite"),
    "values other count": (lambda: PolyharmonicSpline.fit(_C, _V[:, :5]), ValueError, "values"),
    "values unbatched": (lambda: PolyharmonicSpline.fit(_C, _V[0]), ValueError, "values"),
    "values other dtype": (lambda: PolyharmonicSpline.fit(_C, _V.double()), TypeError, "values"),
    "values other device": (lambda: PolyharmonicSpline.fit(_C, _V.to("meta")), ValueError, "values"),
    "values non-finite": (lambda: PolyharmonicSpline.fit(_C, _NAN_V), ValueError, "values holds 1 non-finite"),
    "order 0": (lambda: PolyharmonicSpline.fit(_C, _V, order=0), ValueError, "order"),
    "order float": (lambda: PolyharmonicSpline.fit(_C, _V, order=2.0), ValueError, "order"),
    "order bool": (lambda: PolyharmonicSpline.fit(_C, _V, order=True), ValueError, "order"),
    "regularization negative": (lambda: PolyharmonicSpline.fit(_C, _V, regularization=-0.1), ValueError, "regul"),
    "regularization nan": (lambda: PolyharmonicSpline.fit(_C, _V, regularization=float("nan")), ValueError, "regul"),
    "mask float": (lambda: PolyharmonicSpline.fit(_C, _V, mask=torch.ones(1, 6)), TypeError, "mask"),
    "mask shape": (lambda: PolyharmonicSpline.fit(_C, _V, mask=torch.ones(1, 5, dtype=torch.bool)), ValueError, "mask"),
    "queries other batch": (lambda: _fitted()(_Q.expand(2, -1, -1)), ValueError, "queries"),
    "queries other dims": (lambda: _fitted()(_Q[..., :1]), ValueError, "queries"),
    "queries other dtype": (lambda: _fitted()(_Q.double()), TypeError, "queries"),
    "queries other device": (lambda: _fitted()(_Q.to("meta")), ValueError, "queries"),
    "to integer dtype": (lambda: _fitted().to(dtype=torch.int32), TypeError, "dtype"),
    "to_kornia order 1": (lambda: _fitted(order=1).to_kornia(), ValueError, "order"),
    "to_kornia not planar": (
        lambda: PolyharmonicSpline.fit(torch.rand(1, 6, 3), torch.rand(1, 6, 2), order=2).to_kornia(),
        ValueError,
        "planar",
    ),
    "from_kornia centres 3-d": (
        lambda: PolyharmonicSpline.from_kornia(torch.rand(1, 5, 3), torch.rand(1, 5, 3), torch.rand(1, 3, 2)),
        ValueError,
        "kernel_centers",
    ),
    "from_kornia centres integer": (
        lambda: PolyharmonicSpline.from_kornia(
            torch.ones(1, 5, 2, dtype=torch.long), *(torch.rand(1, n, 2) for n in (5, 3))
        ),
        TypeError,
        "kernel_centers",
    ),
    "from_kornia weights count": (
        lambda: PolyharmonicSpline.from_kornia(torch.rand(1, 5, 2), torch.rand(1, 4, 2), torch.rand(1, 3, 2)),
        ValueError,
        "kernel_weights",
    ),
    "from_kornia affine rows": (
        lambda: PolyharmonicSpline.from_kornia(torch.rand(1, 5, 2), torch.rand(1, 5, 2), torch.rand(1, 2, 2)),
        ValueError,
        "affine_weights",
    ),
    "from_kornia weights dtype": (
        lambda: PolyharmonicSpline.from_kornia(torch.rand(1, 5, 2), torch.rand(1, 5, 2).double(), torch.rand(1, 3, 2)),
        TypeError,
        "kernel_weights",
    ),
    "from_kornia affine device": (
        lambda: PolyharmonicSpline.from_kornia(
            torch.rand(1, 5, 2), torch.rand(1, 5, 2), torch.rand(1, 3, 2).to("meta")
        ),
        ValueError,
        "affine_weights",
    ),
}


class TestPolyharmonicSpline:
    def test_smoke(self, device: torch.device, dtype: torch.dtype, tolerance: object) -> None:
        centers = torch.tensor([[[0.0, 0.0], [8.0, 0.0], [0.0, 8.0], [8.0, 8.0], [3.0, 5.0]]], device=device)
        values = torch.stack([centers[..., 0] + centers[..., 1] ** 2 / 8, centers[..., 1]], -1)
        spline = PolyharmonicSpline.fit(centers.to(dtype), values.to(dtype))
        assert repr(spline) == "PolyharmonicSpline(order=1, batch=1, centers=5, dims=2)"
        assert spline.dtype == _stored(dtype) and spline.device.type == device.type and spline.num_centers == 5
        assert spline.valid.dtype == torch.bool and spline.valid.tolist() == [True]
        out = spline(centers.to(dtype))
        assert out.shape == (1, 5, 2) and out.dtype == _stored(dtype)
        rtol, atol = tolerance(dtype)
        torch.testing.assert_close(out, values.to(dtype).to(out.dtype), rtol=rtol, atol=atol * 8)  # interpolates

    @pytest.mark.parametrize("case", list(EXCEPTIONS))
    def test_exception(self, case: str) -> None:
        call, error, name = EXCEPTIONS[case]
        with pytest.raises(error, match=name):
            call()

    @pytest.mark.parametrize(
        ("batch", "num", "space", "dims", "queries"),
        [(1, 3, 2, 1, 1), (2, 7, 2, 2, 0), (3, 20, 2, 4, 9), (2, 6, 1, 3, 5), (2, 8, 3, 2, 4), (0, 5, 2, 2, 3)],
    )
    @pytest.mark.parametrize("order", [1, 2])
    def test_cardinality(
        self, batch: int, num: int, space: int, dims: int, queries: int, order: int, device: torch.device
    ) -> None:
        gen = torch.Generator().manual_seed(num)
        centers = torch.rand(batch, num, space, generator=gen).to(device)
        spline = PolyharmonicSpline.fit(centers, torch.rand(batch, num, dims, generator=gen).to(device), order=order)
        out = spline(torch.rand(batch, queries, space, generator=gen).to(device))
        assert out.shape == (batch, queries, dims)
        shapes = [tuple(t.shape) for t in spline.to_tensors()]
        expected = [(batch, num, space), (batch, num, dims), (batch, space + 1, dims), (batch, 1, space)]
        assert shapes == [*expected, (batch, 1, 1), (batch,)]
        assert spline.valid.all()  # random points in general position
        if order == 2 and space == 2:
            assert [tuple(t.shape) for t in spline.to_kornia()] == [
                (batch, num, 2),
                (batch, num, dims),
                (batch, 3, dims),
            ]

    def test_cardinality_degenerate_samples_in_one_batch(self, device: torch.device) -> None:
        # The documented degenerate cases side by side with a good sample, padded with NaN behind the mask:
        # collinear centres, fewer than 3, one point three times, all masked. They are flagged invalid and evaluate
        # to exactly 0; a duplicate of a valid centre (with another value) is dropped, the first one kept.
        centers, values, query = _problem(batch=6, num=8)
        mask = torch.ones(6, 8, dtype=torch.bool)
        degenerate = {
            1: [[0.0, 0.0], [1.0, 2.0], [2.0, 4.0], [5.0, 10.0]],
            2: [[3.0, 1.0], [7.0, 9.0]],
            3: [[3.0, 3.0], [3.0, 3.0], [3.0, 3.0]],
            4: [],
        }
        for b, points in degenerate.items():
            centers[b, : len(points)] = torch.tensor(points, dtype=torch.float64).reshape(-1, 2)
            centers[b, len(points) :] = float("nan")
            mask[b, len(points) :] = False
        centers[5, 7], values[5, 7] = centers[5, 2], values[5, 2] + 50.0  # a duplicate with another value
        spline = PolyharmonicSpline.fit(centers.to(device), values.to(device), mask=mask.to(device))
        assert spline.valid.tolist() == [True, False, False, False, False, True]
        out = spline(query.to(device)).cpu()
        assert torch.isfinite(out).all()
        assert torch.equal(out[1:5], torch.zeros_like(out[1:5]))
        for b, keep in ((0, slice(None)), (5, slice(0, 7))):
            alone = PolyharmonicSpline.fit(centers[b : b + 1, keep], values[b : b + 1, keep])
            torch.testing.assert_close(out[b], alone(query[b : b + 1])[0])

    def test_cardinality_no_centres(self, device: torch.device) -> None:
        spline = PolyharmonicSpline.fit(torch.zeros(2, 0, 2, device=device), torch.zeros(2, 0, 3, device=device))
        assert spline.valid.tolist() == [False, False]
        assert torch.equal(spline(torch.rand(2, 4, 2, device=device)), torch.zeros(2, 4, 3, device=device))
        # the grid evaluation too (no kernel entries at all)
        assert torch.equal(spline.level_positions((3, 5), (6, 10)), torch.zeros(2, 15, 3, device=device))

    @pytest.mark.parametrize("order", [1, 2])
    def test_feature_against_scipy(
        self, order: int, device: torch.device, dtype: torch.dtype, tolerance: object
    ) -> None:
        centers, values, query = (t.to(dtype) for t in _problem())  # scipy sees the same rounded input
        out = PolyharmonicSpline.fit(centers.to(device), values.to(device), order=order)(query.to(device))
        assert out.dtype == _stored(dtype)
        expected = np.stack(
            [
                RBFInterpolator(c.double().numpy(), v.double().numpy(), kernel=SCIPY_KERNEL[order], degree=1)(
                    q.double().numpy()
                )
                for c, v, q in zip(centers, values, query)
            ]
        )
        expected = torch.from_numpy(expected)
        rtol, _ = tolerance(_stored(dtype))
        # relative to the field's magnitude (~1e3 px): near-zero values get no relative slack of their own
        torch.testing.assert_close(out.cpu().double(), expected, rtol=rtol, atol=rtol * float(expected.abs().max()))

    @pytest.mark.parametrize("order", [1, 2, 3, 4])
    def test_feature_reproduces_affine_maps(self, order: int, device: torch.device) -> None:
        centers, _, query = _problem(batch=2, num=9)
        matrix = torch.tensor([[[1.5, -0.3, 2.0], [0.2, 0.7, -1.0]], [[-2.0, 0.0, 0.5], [4.0, 1.0, 3.0]]]).double()
        affine = lambda p: p @ matrix[:, :, :2].transpose(1, 2) + matrix[:, None, :, 2]  # noqa: E731
        spline = PolyharmonicSpline.fit(centers.to(device), affine(centers).to(device), order=order)
        torch.testing.assert_close(spline(query.to(device)).cpu(), affine(query), rtol=1e-9, atol=1e-8)
        assert spline.weights.abs().max() < 1e-8

    def test_feature_against_kornia(self, device: torch.device) -> None:
        # order 2 is kornia's thin-plate spline (pixel units, float64): our fit against kornia's fit, ours handed
        # to kornia (to_kornia) and kornia's brought in (from_kornia), all at the same queries
        centers, values, query = (t.to(device) for t in _problem(batch=2, num=15, seed=4))
        ours = PolyharmonicSpline.fit(centers, values, order=2)
        kernel_weights, affine_weights = _kornia_fit(centers, values)
        expected = warp_points_tps(query, centers, kernel_weights, affine_weights)
        scale = float(expected.abs().max())
        torch.testing.assert_close(ours(query), expected, rtol=0, atol=1e-8 * scale)
        torch.testing.assert_close(warp_points_tps(query, *ours.to_kornia()), expected, rtol=0, atol=1e-8 * scale)
        imported = PolyharmonicSpline.from_kornia(centers, kernel_weights, affine_weights)
        torch.testing.assert_close(imported(query), expected, rtol=0, atol=1e-8 * scale)
        assert imported.order == 2 and imported.valid.all()

    def test_feature_kornia_round_trip_on_a_real_frame(self, frame: object) -> None:
        index, _ = SplineWarp(48, order=2).select_control_points(frame.target_xy)
        ctrl_t, ctrl_s = frame.target_xy[:, index[0]].double(), frame.source_xy[:, index[0]].double()
        spline = PolyharmonicSpline.fit(ctrl_t, ctrl_s, order=2)
        back = PolyharmonicSpline.from_kornia(*spline.to_kornia())
        query = frame.target_xy[:, ::7].double()
        assert (back(query) - spline(query)).norm(dim=-1).max() < 1e-6  # pixels

    def test_feature_to_and_detach(self, device: torch.device, dtype: torch.dtype, tolerance: object) -> None:
        centers, values, query = _problem(batch=2, num=10)
        spline = PolyharmonicSpline.fit(centers.requires_grad_(), values, order=2)
        moved = spline.to(device=device, dtype=dtype)
        assert moved is not spline and moved.device.type == device.type
        assert moved.weights.dtype == moved.affine.dtype == moved.offset.dtype == moved.scale.dtype == dtype
        assert moved.valid.dtype == torch.bool and moved.order == 2
        rtol, _ = tolerance(dtype)
        expected = spline(query).detach()
        got = moved(query.to(device=device, dtype=dtype)).cpu().double()
        # relative to the field's magnitude (~1e3 px): a few roundings of dtype there
        torch.testing.assert_close(got, expected, rtol=rtol, atol=rtol * float(expected.abs().max()))
        detached = spline.detach()
        assert spline(query).requires_grad and not detached(query).requires_grad
        assert all(a.data_ptr() == b.data_ptr() for a, b in zip(detached.to_tensors(), spline.to_tensors()))
        torch.testing.assert_close(detached(query), expected, rtol=1e-12, atol=1e-9)  # the no-grad path

    @pytest.mark.parametrize(("order", "regularization"), [(1, 0.0), (2, 0.0), (1, 0.1), (2, 0.1)])
    def test_gradcheck(self, order: int, regularization: float, device: torch.device) -> None:
        # With a masked centre holding junk: the fit equals the fit without it, and so do its derivatives. With
        # regularisation the normalisation (computed from the centres) is part of the graph.
        centers, values, query = (t.to(device) for t in _problem(batch=2, num=7, queries=4, seed=2))
        mask = torch.ones(2, 7, dtype=torch.bool, device=device)
        mask[1, 5:] = False
        centers = centers.masked_fill(~mask[..., None], 1e4)

        def fn(c: torch.Tensor, v: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
            return PolyharmonicSpline.fit(c, v, order=order, regularization=regularization, mask=mask)(q)

        inputs = tuple(t.requires_grad_() for t in (centers, values, query))
        assert torch.autograd.gradcheck(fn, inputs, fast_mode=True)
        fn(*inputs).sum().backward()
        for grad in (centers.grad, values.grad):
            assert torch.equal(grad[1, 5:], torch.zeros_like(grad[1, 5:]))

    def test_gradient_with_regularization_and_nan_padding(self, device: torch.device) -> None:
        # NaN behind the mask is documented padding; the gradients of the valid centres must not see it
        centers, values, query = (t.to(device) for t in _problem(batch=2, num=7, queries=4, seed=2))
        mask = torch.ones(2, 7, dtype=torch.bool, device=device)
        mask[1, 5:] = False
        grads = []
        for pad in (float("nan"), 1e4):
            padded = centers.masked_fill(~mask[..., None], pad).requires_grad_()
            PolyharmonicSpline.fit(padded, values, regularization=0.1, mask=mask)(query).sum().backward()
            grads.append(padded.grad)
        torch.testing.assert_close(grads[0], grads[1])

    def test_gradcheck_to_kornia(self, device: torch.device) -> None:
        # kornia's tensors as functions of the correspondences: the folded normalisation is differentiable
        centers, values, _ = (t.to(device) for t in _problem(batch=2, num=6, seed=6))

        def fn(c: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, ...]:
            return PolyharmonicSpline.fit(c, v, order=2).to_kornia()

        assert torch.autograd.gradcheck(fn, (centers.requires_grad_(), values.requires_grad_()), fast_mode=True)

    def test_gradcheck_from_kornia(self, device: torch.device) -> None:
        centers, values, query = (t.to(device) for t in _problem(batch=1, num=6, queries=4, seed=5))
        kernel_weights, affine_weights = _kornia_fit(centers, values)

        def fn(c: torch.Tensor, w: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
            return PolyharmonicSpline.from_kornia(c, w, a)(query)

        inputs = tuple(t.clone().requires_grad_() for t in (centers, kernel_weights, affine_weights))
        assert torch.autograd.gradcheck(fn, inputs, fast_mode=True)

    def test_dynamo(self, device: torch.device, dtype: torch.dtype, tolerance: object) -> None:
        torch._dynamo.reset()

        def fit_and_call(c: torch.Tensor, v: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
            return PolyharmonicSpline.fit(c, v)(q)

        compiled = torch.compile(fit_and_call, fullgraph=True, backend="aot_eager")
        centers, values, query = (t.to(device=device, dtype=dtype) for t in _problem(num=9, queries=6))
        expected = fit_and_call(centers, values, query)
        rtol, atol = tolerance(_stored(dtype))
        got = compiled(centers, values, query)
        torch.testing.assert_close(got, expected, rtol=rtol, atol=atol * float(expected.abs().max()))

    def test_dynamo_one_graph_for_any_query_count(self, device: torch.device) -> None:
        from torch._dynamo.testing import CompileCounterWithBackend

        torch._dynamo.reset()
        counter = CompileCounterWithBackend("aot_eager")
        centers, values, _ = _problem(num=9, dtype=torch.float32)
        spline = PolyharmonicSpline.fit(centers.to(device), values.to(device), order=2)
        compiled = torch.compile(lambda s, q: s(q), fullgraph=True, backend=counter)
        for count in (5, 11, 17):
            query = torch.rand(2, count, 2, device=device) * 64
            torch._dynamo.mark_dynamic(query, 1)
            torch.testing.assert_close(compiled(spline, query), spline(query), rtol=1e-5, atol=1e-3)
        assert counter.frame_count == 1

    @pytest.mark.slow  # a few seconds of compilation
    def test_dynamo_kornia_conversions(self, device: torch.device) -> None:
        # ours handed to kornia's warp_points_tps, and kornia's fit brought in, each traced as one graph
        torch._dynamo.reset()
        centers, values, query = (t.to(device) for t in _problem(num=9, queries=6, dtype=torch.float32))
        kernel_weights, affine_weights = (t.float() for t in _kornia_fit(centers.double(), values.double()))

        def handed(c: torch.Tensor, v: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
            return warp_points_tps(q, *PolyharmonicSpline.fit(c, v, order=2).to_kornia())

        def brought(c: torch.Tensor, w: torch.Tensor, a: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
            return PolyharmonicSpline.from_kornia(c, w, a)(q)

        for fn, args in (
            (handed, (centers, values, query)),
            (brought, (centers, kernel_weights, affine_weights, query)),
        ):
            compiled = torch.compile(fn, fullgraph=True, backend="aot_eager")
            torch.testing.assert_close(compiled(*args), fn(*args), rtol=1e-5, atol=1e-3)  # ~1e3 px
