import numpy as np
import pytest
import torch
from scipy.interpolate import RBFInterpolator

from fuseseg_geo import PolyharmonicSpline, SplineWarp, polyharmonic_kernel

SCIPY_KERNEL = {1: "linear", 2: "thin_plate_spline", 3: "cubic"}


def _problem(batch=2, num=40, queries=25, dims=3, seed=0, dtype=torch.float64, smooth=False):
    """Centres and queries in a 512 x 64 range frame; random values, or a smooth warp-like field."""
    gen = torch.Generator().manual_seed(seed)
    centers = torch.rand(batch, num, 2, generator=gen, dtype=dtype) * torch.tensor([512.0, 64.0], dtype=dtype)
    values = torch.randn(batch, num, dims, generator=gen, dtype=dtype) * 100
    if smooth:
        x, y = centers.unbind(-1)
        field = [2.4 * x + 20 * torch.sin(y / 9), 5.9 * y + 8 * torch.cos(x / 40), x * y / 100]
        values = torch.stack(field[:dims], -1)
    query = torch.rand(batch, queries, 2, generator=gen, dtype=dtype) * torch.tensor([512.0, 64.0], dtype=dtype)
    return centers, values, query


class TestAgainstScipy:
    @pytest.mark.parametrize("order", [1, 2, 3])
    def test_rbf_interpolator(self, order):
        centers, values, query = _problem()
        got = PolyharmonicSpline.fit(centers, values, order=order)(query)
        for b in range(2):
            ref = RBFInterpolator(centers[b].numpy(), values[b].numpy(), kernel=SCIPY_KERNEL[order], degree=1)
            np.testing.assert_allclose(got[b].numpy(), ref(query[b].numpy()), rtol=1e-8, atol=1e-8 * 100)

    @pytest.mark.parametrize("order", [1, 2, 3])
    def test_interpolates_the_centres(self, order):
        centers, values, _ = _problem()
        torch.testing.assert_close(PolyharmonicSpline.fit(centers, values, order=order)(centers), values)

    @pytest.mark.parametrize("order", [1, 2])
    def test_float32_fast_path_agrees(self, order):
        centers, values, query = _problem(num=60, queries=3000, smooth=True)
        ref = PolyharmonicSpline.fit(centers, values, order=order)(query)
        got = PolyharmonicSpline.fit(centers.float(), values.float(), order=order)(query.float())
        assert got.dtype == torch.float32
        torch.testing.assert_close(got.double(), ref, rtol=1e-4, atol=2e-2)


class TestTensorFlowAddonsRegression:
    """The hard-coded cases of TF Addons' interpolate_spline_test.py (float64, 10 centres, 4 queries, seed 0)."""

    EXPECTED_1D = {
        (1, 0.0): [6.2647187603, -7.84362604077, -5.63690142322, 1.42928896387],
        (2, 0.0): [8.67110264937, -8.41281390883, -5.80190044693, 1.50155606059],
        (3, 0.0): [9.37691802935, -8.50390141515, -5.80786417426, 1.63467762122],
        (2, 0.01): [6.70797816797, -7.49709587663, -5.28965776238, 1.52284731741],
        (3, 0.01): [4.47106304758, -5.71266128361, -3.92529303296, 1.86755293857],
    }
    EXPECTED_3D = {
        (1, 0.0): [1.06609663962, 1.28894849357, 1.10882405595, 1.63966936885],
        (2, 0.0): [0.627787735064, 1.43802857251, 1.00194632358, 1.91667538215],
        (3, 0.0): [0.350460417862, 1.67223539464, 1.00475331246, 2.31580322491],
        (2, 0.01): [0.730159985046, 1.41702471595, 1.0065827217, 1.85758519312],
        (3, 0.01): [0.624557250556, 1.63138876667, 0.976588193162, 2.12511237866],
    }

    @staticmethod
    def _data(dims):
        np.random.seed(0)
        train = np.random.uniform(size=(1, 10, dims))
        query = np.random.uniform(size=(1, 4, dims))
        if dims == 1:
            f = lambda x: ((x - 0.5) ** 3 - 0.25 * x + 10 * np.sin(x * 10)).mean(-1, keepdims=True)  # noqa: E731
        else:
            f = lambda x: ((x - 0.5) ** 2 + 0.25 * x + np.sin(x * 15)).sum(-1, keepdims=True)  # noqa: E731
        return torch.from_numpy(train), torch.from_numpy(f(train)), torch.from_numpy(query)

    @pytest.mark.parametrize("dims", [1, 3])
    @pytest.mark.parametrize(("order", "reg"), list(EXPECTED_1D))
    def test_case(self, dims, order, reg):
        train, values, query = self._data(dims)
        expected = (self.EXPECTED_1D if dims == 1 else self.EXPECTED_3D)[(order, reg)]
        # TF Addons regularises in the caller's frame; orders 2 and 3 share its +lambda sign (order 1 does not)
        spline = PolyharmonicSpline.fit(train, values, order=order, regularization=reg, normalize=reg == 0)
        # TF's order-1 kernel is sqrt(max(r^2, 1e-10)): phi(0) = 1e-5 instead of 0 puts +1e-5 on the diagonal,
        # which moves its hard-coded values by ~7e-5 relative from the exact interpolant.
        np.testing.assert_allclose(spline(query)[0, :, 0].numpy(), expected, rtol=1e-7 if order > 1 else 2e-4)


class TestKornia:
    def test_kernel_matches_kornia(self):
        from kornia.geometry.transform.thin_plate_spline import _kernel_distance

        squared = torch.rand(100, dtype=torch.float64) * 10
        torch.testing.assert_close(polyharmonic_kernel(squared, 2), _kernel_distance(squared), rtol=1e-12, atol=0)


class TestRealFramePrecision:
    @pytest.mark.parametrize("num", [48, 384])
    def test_order1_float32_within_0p02_px_of_float64(self, frame, num):
        warp = SplineWarp(num, order=1)
        field32 = warp.fit(frame.target_xy, frame.source_xy)
        field64 = warp.fit(frame.target_xy.double(), frame.source_xy.double())
        gap = (field32(frame.target_xy).double() - field64(frame.target_xy.double())).norm(dim=-1).max()
        assert gap < 0.02


class TestMasksAndDegenerateInput:
    @pytest.mark.parametrize("order", [1, 2])
    def test_masked_equals_subset(self, order):
        centers, values, query = _problem(batch=2, num=30)
        mask = torch.ones(2, 30, dtype=torch.bool)
        mask[0, 20:] = False
        mask[1, ::3] = False
        padded = centers.clone()
        padded[~mask] = float("nan")
        batched = PolyharmonicSpline.fit(padded, values, order=order, mask=mask)(query)
        for b in range(2):
            alone = PolyharmonicSpline.fit(centers[b : b + 1, mask[b]], values[b : b + 1, mask[b]], order=order)
            torch.testing.assert_close(batched[b], alone(query[b : b + 1])[0])

    def test_duplicates_keep_the_first(self):
        centers, values, query = _problem(batch=1, num=12)
        dup_c = torch.cat([centers, centers[:, :3]], 1)
        dup_v = torch.cat([values, values[:, :3] + 5.0], 1)
        torch.testing.assert_close(
            PolyharmonicSpline.fit(dup_c, dup_v)(query), PolyharmonicSpline.fit(centers, values)(query)
        )

    def test_duplicates_in_one_sample_of_a_batch(self):
        # One sample repeats a centre, the other has none: each fit equals its own duplicate-free fit.
        centers, values, query = _problem(batch=2, num=12)
        dup_c, dup_v = centers.clone(), values.clone()
        dup_c[1, 7], dup_v[1, 7] = dup_c[1, 2], dup_v[1, 2] + 3.0
        batched = PolyharmonicSpline.fit(dup_c, dup_v)(query)
        torch.testing.assert_close(batched[:1], PolyharmonicSpline.fit(centers[:1], values[:1])(query[:1]))
        keep = [i for i in range(12) if i != 7]
        alone = PolyharmonicSpline.fit(centers[1:, keep], values[1:, keep])(query[1:])
        torch.testing.assert_close(batched[1:], alone)

    @pytest.mark.parametrize(
        "centers",
        [
            [[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [5.0, 5.0]],  # collinear
            [[0.0, 0.0], [1.0, 1.0]],  # fewer than 3
            [[3.0, 3.0], [3.0, 3.0], [3.0, 3.0]],  # one point three times
        ],
    )
    def test_degenerate_samples_evaluate_to_zero(self, centers):
        good, values, query = _problem(batch=1, num=8)
        bad = torch.zeros(1, 8, 2, dtype=torch.float64)
        bad[0, : len(centers)] = torch.tensor(centers, dtype=torch.float64)
        mask = torch.ones(2, 8, dtype=torch.bool)
        mask[0, len(centers) :] = False
        spline = PolyharmonicSpline.fit(torch.cat([bad, good]), torch.cat([values, values]), mask=mask)
        assert spline.valid.tolist() == [False, True]
        out = spline(torch.cat([query, query]))
        assert torch.equal(out[0], torch.zeros_like(out[0])) and torch.isfinite(out).all()

    def test_all_masked(self):
        centers, values, query = _problem(batch=1, num=5)
        spline = PolyharmonicSpline.fit(centers, values, mask=torch.zeros(1, 5, dtype=torch.bool))
        assert not spline.valid.any() and (spline(query) == 0).all()

    @pytest.mark.parametrize("order", [1, 2, 3])
    def test_regularization_smooths_for_every_order(self, order):
        centers, values, _ = _problem(batch=1, num=30, dims=1)
        residuals = []
        for reg in [0.0, 1e-4, 1e-3, 1e-2, 1e-1, 1.0]:
            spline = PolyharmonicSpline.fit(centers, values, order=order, regularization=reg)
            residuals.append(float((spline(centers) - values).norm()))
        assert residuals[0] < 1e-6
        assert all(b > a for a, b in zip(residuals, residuals[1:])), residuals
        assert residuals[-1] < float(values.norm())


class TestAutograd:
    @pytest.mark.parametrize("order", [1, 2, 3])
    def test_gradcheck(self, order):
        centers, values, query = _problem(batch=2, num=8, queries=5, dims=2)
        centers.requires_grad_(True)
        values.requires_grad_(True)
        query.requires_grad_(True)

        def fn(c, v, q):
            return PolyharmonicSpline.fit(c, v, order=order)(q)

        assert torch.autograd.gradcheck(fn, (centers, values, query), fast_mode=True)

    @pytest.mark.parametrize("order", [1, 2, 3])
    def test_gradcheck_with_regularization(self, order):
        # with lambda > 0 the spline depends on the normalisation (lambda acts in the normalised frame), so the
        # gradient must flow through the offset and scale computed from the centres
        centers, values, query = _problem(batch=2, num=8, queries=5, dims=2, seed=3)
        inputs = tuple(t.requires_grad_(True) for t in (centers, values, query))

        def fn(c, v, q):
            return PolyharmonicSpline.fit(c, v, order=order, regularization=0.1)(q)

        assert torch.autograd.gradcheck(fn, inputs)

    def test_gradient_at_a_centre_is_finite(self):
        centers, values, _ = _problem(batch=1, num=8)
        query = centers.clone().requires_grad_(True)
        PolyharmonicSpline.fit(centers, values)(query).sum().backward()
        assert torch.isfinite(query.grad).all()


class TestScale:
    def test_batched_large_systems_do_not_hang(self):
        # torch 2.13's batched linalg.solve hangs here for B >= 2 past ~150 x 150: the fit must not use it
        centers, values, query = _problem(batch=8, num=384, queries=100, dims=2, dtype=torch.float32)
        out = PolyharmonicSpline.fit(centers, values)(query)
        assert out.shape == (8, 100, 2) and torch.isfinite(out).all()

    def test_tiles_do_not_change_the_result(self, monkeypatch):
        import fuseseg_geo.spline as spline_module

        for dtype, tol in ((torch.float64, 1e-10), (torch.float32, 1e-4)):
            centers, values, query = _problem(batch=2, num=20, queries=1000, dtype=dtype, smooth=True)
            spline = PolyharmonicSpline.fit(centers, values)
            whole = spline(query)
            with monkeypatch.context() as patch:
                patch.setattr(spline_module, "QUERY_TILE_ELEMENTS", 2 * 20 * 7)
                torch.testing.assert_close(spline(query), whole, rtol=tol, atol=tol * 100)


class TestStateAndPrecision:
    def test_tensor_layout_round_trip(self):
        centers, values, query = _problem(batch=2, num=12, dims=2)
        spline = PolyharmonicSpline.fit(centers, values, order=2, mask=torch.rand(2, 12) > 0.2)
        tensors = spline.to_tensors()
        assert len(tensors) == len(PolyharmonicSpline.TENSOR_NAMES) and tensors[-1].dtype == torch.bool
        rebuilt = PolyharmonicSpline.from_tensors(*tensors, order=2)
        assert torch.equal(rebuilt(query), spline(query)) and torch.equal(rebuilt.valid, spline.valid)
        with pytest.raises(ValueError, match="affine"):
            PolyharmonicSpline.from_tensors(*tensors[:2], tensors[2][:, :2], *tensors[3:], order=2)

    def test_to_and_detach(self):
        centers, values, query = _problem(batch=2, num=10, dims=2, dtype=torch.float32)
        centers.requires_grad_(True)
        spline = PolyharmonicSpline.fit(centers, values)
        wide = spline.to(dtype=torch.float64)
        assert wide.weights.dtype == wide.offset.dtype == torch.float64 and wide.valid.dtype == torch.bool
        torch.testing.assert_close(wide(query.double()).float(), spline(query), atol=1e-3, rtol=1e-5)
        detached = spline.detach()
        assert spline(query).requires_grad and not detached(query).requires_grad
        # (the detached spline takes the float32 fast path, the tracked one the differentiable expression)
        torch.testing.assert_close(detached(query), spline(query).detach(), rtol=1e-5, atol=2e-3)
        with pytest.raises(TypeError, match="floating"):
            spline.to(dtype=torch.int32)

    @pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
    def test_half_precision_input_is_fitted_in_float32(self, dtype, frames):
        # the correspondences as given (rounded to the half dtype), fitted and stored in float32: the same spline
        # as the float32 fit of those rounded values, to < 0.01 px (a half-precision solve was pixels off)
        frame = frames["000001"]
        ctrl = torch.arange(0, frame.target_xy.shape[1], 400)
        target, source = frame.target_xy[:, ctrl].to(dtype), frame.source_xy[:, ctrl].to(dtype)
        half = PolyharmonicSpline.fit(target, source)
        full = PolyharmonicSpline.fit(target.float(), source.float())
        assert half.weights.dtype == torch.float32
        query = frame.target_xy[:, ::13]
        assert (half(query.to(dtype)) - full(query.to(dtype).float())).norm(dim=-1).max() < 0.01


class TestBadInput:
    def test_shapes(self):
        with pytest.raises(ValueError, match="centers"):
            PolyharmonicSpline.fit(torch.rand(4, 2), torch.rand(4, 1))
        with pytest.raises(ValueError, match="values"):
            PolyharmonicSpline.fit(torch.rand(1, 4, 2), torch.rand(1, 5, 1))
        spline = PolyharmonicSpline.fit(torch.rand(1, 4, 2), torch.rand(1, 4, 1))
        with pytest.raises(ValueError, match="queries"):
            spline(torch.rand(2, 3, 2))
        with pytest.raises(TypeError, match="queries"):
            spline(torch.rand(1, 3, 2, dtype=torch.float64))

    def test_dtypes_and_values(self):
        with pytest.raises(TypeError, match="values"):
            PolyharmonicSpline.fit(torch.rand(1, 4, 2), torch.rand(1, 4, 1, dtype=torch.float64))
        with pytest.raises(TypeError, match="centers"):
            PolyharmonicSpline.fit(torch.ones(1, 4, 2, dtype=torch.int64), torch.rand(1, 4, 1))
        with pytest.raises(ValueError, match="order"):
            PolyharmonicSpline.fit(torch.rand(1, 4, 2), torch.rand(1, 4, 1), order=0)
        with pytest.raises(ValueError, match="regularization"):
            PolyharmonicSpline.fit(torch.rand(1, 4, 2), torch.rand(1, 4, 1), regularization=-1.0)
        bad = torch.rand(1, 4, 2)
        bad[0, 1, 0] = float("inf")
        with pytest.raises(ValueError, match="centers holds 1 non-finite"):
            PolyharmonicSpline.fit(bad, torch.rand(1, 4, 1))
        with pytest.raises(ValueError, match="mask"):
            PolyharmonicSpline.fit(torch.rand(1, 4, 2), torch.rand(1, 4, 1), mask=torch.ones(1, 3, dtype=torch.bool))
