"""kornia 0.9.2 interop: order 2 is kornia's thin-plate spline; to_kornia / from_kornia convert both ways."""

from __future__ import annotations

import warnings

import pytest
import torch
from kornia.geometry.transform import get_tps_transform, warp_points_tps

from fuseseg_geo import PolyharmonicSpline, SplineWarp


def kornia_fit(centers: torch.Tensor, values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)  # 0.9.2's notice on which argument the centres are
        return get_tps_transform(centers, values)


def control_points(frame, num: int, dtype=torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
    index, _ = SplineWarp(num, order=2).select_control_points(frame.target_xy)
    return frame.target_xy[:, index[0]].to(dtype), frame.source_xy[:, index[0]].to(dtype)


def rel_error(got: torch.Tensor, expected: torch.Tensor) -> float:
    return float((got - expected).abs().max() / expected.abs().max())


class TestSameSpline:
    def test_well_conditioned_float64(self):
        gen = torch.Generator().manual_seed(0)
        centers = torch.rand(3, 30, 2, generator=gen, dtype=torch.float64)
        values = torch.randn(3, 30, 2, generator=gen, dtype=torch.float64)
        query = torch.rand(3, 50, 2, generator=gen, dtype=torch.float64)
        expected = warp_points_tps(query, centers, *kornia_fit(centers, values))
        assert rel_error(PolyharmonicSpline.fit(centers, values, order=2)(query), expected) < 1e-8

    @pytest.mark.parametrize("num", [48, 384])
    def test_real_correspondences_float64(self, frame, num):
        ctrl_t, ctrl_s = control_points(frame, num)
        query = frame.target_xy.double()
        expected = warp_points_tps(query, ctrl_t, *kornia_fit(ctrl_t, ctrl_s))
        got = PolyharmonicSpline.fit(ctrl_t, ctrl_s, order=2)(query)
        assert (got - expected).norm(dim=-1).max() < 1e-6  # pixels

    def test_float32_no_worse_than_kornia_on_real_correspondences(self, frames):
        frame = frames["000001"]
        ctrl_t, ctrl_s = control_points(frame, 384)
        query = frame.target_xy.double()
        reference = PolyharmonicSpline.fit(ctrl_t, ctrl_s, order=2)(query)
        # kornia's float32 fit and evaluation, in pixel units (the batched solve is fine at B = 1)
        kornia_32 = warp_points_tps(query.float(), ctrl_t.float(), *kornia_fit(ctrl_t.float(), ctrl_s.float()))
        ours_32 = PolyharmonicSpline.fit(ctrl_t.float(), ctrl_s.float(), order=2)(query.float())
        kornia_error = (kornia_32.double() - reference).norm(dim=-1).max()
        ours_error = (ours_32.double() - reference).norm(dim=-1).max()
        assert ours_error <= kornia_error and ours_error < 0.1


class TestConversion:
    @pytest.mark.parametrize("num", [48, 384])
    def test_to_kornia_float64(self, frame, num):
        ctrl_t, ctrl_s = control_points(frame, num)
        field = PolyharmonicSpline.fit(ctrl_t, ctrl_s, order=2)
        query = frame.target_xy.double()
        assert (warp_points_tps(query, *field.to_kornia()) - field(query)).norm(dim=-1).max() < 1e-6

    @pytest.mark.parametrize("num", [48, 384])
    def test_from_kornia_float64(self, frame, num):
        ctrl_t, ctrl_s = control_points(frame, num)
        kernel_weights, affine_weights = kornia_fit(ctrl_t, ctrl_s)
        field = PolyharmonicSpline.from_kornia(ctrl_t, kernel_weights, affine_weights)
        query = frame.target_xy.double()
        expected = warp_points_tps(query, ctrl_t, kernel_weights, affine_weights)
        assert (field(query) - expected).norm(dim=-1).max() < 1e-6
        # and back: the kornia tensors of the converted field are kornia's own
        centers, weights, affine = field.to_kornia()
        assert torch.equal(centers, ctrl_t)
        torch.testing.assert_close(weights, kernel_weights, rtol=1e-7, atol=1e-12)
        torch.testing.assert_close(affine, affine_weights, rtol=1e-7, atol=1e-9)

    def test_float32_round_trips_no_worse_than_kornias_evaluation(self, frames):
        frame = frames["000001"]
        ctrl_t, ctrl_s = control_points(frame, 48)
        query = frame.target_xy.double()
        field = PolyharmonicSpline.fit(ctrl_t, ctrl_s, order=2)
        reference = field(query)
        kornia_64 = field.to_kornia()
        # kornia evaluating the exact (float64) tensors in float32: its own evaluation error
        kornia_eval = warp_points_tps(query.float(), *(t.float() for t in kornia_64)).double()
        kornia_error = (kornia_eval - reference).norm(dim=-1).max()
        # our float32 field handed to kornia, and kornia's float32 tensors brought back
        handed = warp_points_tps(query.float(), *field.to(dtype=torch.float32).to_kornia()).double()
        back = PolyharmonicSpline.from_kornia(*(t.float() for t in kornia_64))(query.float()).double()
        assert (handed - reference).norm(dim=-1).max() <= 2 * kornia_error
        assert (back - reference).norm(dim=-1).max() <= kornia_error

    def test_masked_padded_and_invalid_samples(self):
        gen = torch.Generator().manual_seed(1)
        centers = torch.rand(2, 12, 2, generator=gen, dtype=torch.float64) * 100
        values = torch.rand(2, 12, 2, generator=gen, dtype=torch.float64) * 100
        mask = torch.ones(2, 12, dtype=torch.bool)
        mask[0, 8:] = False
        centers[0, 8:] = float("nan")  # padding
        mask[1, 2:] = False  # two points: degenerate, evaluates to zero
        field = PolyharmonicSpline.fit(centers, values, order=2, mask=mask)
        assert field.valid.tolist() == [True, False]
        query = torch.rand(2, 20, 2, generator=gen, dtype=torch.float64) * 100
        converted = field.to_kornia()
        assert all(torch.isfinite(t).all() for t in converted)
        torch.testing.assert_close(warp_points_tps(query, *converted), field(query), rtol=1e-9, atol=1e-9)

    def test_order_1_has_no_kornia_counterpart(self):
        field = PolyharmonicSpline.fit(torch.rand(1, 5, 2), torch.rand(1, 5, 2), order=1)
        with pytest.raises(ValueError, match="order 1, which kornia cannot represent"):
            field.to_kornia()

    def test_bad_input(self):
        with pytest.raises(ValueError, match="kernel_weights"):
            PolyharmonicSpline.from_kornia(torch.rand(1, 5, 2), torch.rand(1, 4, 2), torch.rand(1, 3, 2))
        with pytest.raises(ValueError, match="affine_weights"):
            PolyharmonicSpline.from_kornia(torch.rand(1, 5, 2), torch.rand(1, 5, 2), torch.rand(1, 2, 2))
        with pytest.raises(TypeError, match="affine_weights must have the dtype"):
            PolyharmonicSpline.from_kornia(torch.rand(1, 5, 2), torch.rand(1, 5, 2), torch.rand(1, 3, 2).double())

    def test_gradients_pass_through_the_conversion(self):
        gen = torch.Generator().manual_seed(2)
        centers = (torch.rand(1, 8, 2, generator=gen, dtype=torch.float64) * 10).requires_grad_()
        values = torch.rand(1, 8, 2, generator=gen, dtype=torch.float64).requires_grad_()
        query = torch.rand(1, 4, 2, generator=gen, dtype=torch.float64) * 10

        def fn(c, v):
            return warp_points_tps(query, *PolyharmonicSpline.fit(c, v, order=2).to_kornia())

        assert torch.autograd.gradcheck(fn, (centers, values))
