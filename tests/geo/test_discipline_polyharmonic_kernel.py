"""polyharmonic_kernel: smoke, exceptions, shapes, values against the closed form, gradients, torch.compile.

Reference: the polyharmonic radial basis functions written out in numpy float64 from r = sqrt(r^2):
phi(r) = r^k for odd k and r^k log r for even k (order 1 is FuseSeg's warp kernel, order 2 the thin-plate spline).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fuseseg_geo import polyharmonic_kernel

ORDERS = (1, 2, 3, 4, 5)


def _reference(squared: np.ndarray, order: int) -> np.ndarray:
    r = np.sqrt(np.maximum(squared.astype(np.float64), 0.0))
    out = np.zeros_like(r)
    positive = r > 0
    out[positive] = r[positive] ** order if order % 2 else r[positive] ** order * np.log(r[positive])
    return out


class TestPolyharmonicKernel:
    def test_smoke(self, device: torch.device, dtype: torch.dtype) -> None:
        squared = torch.tensor([0.0, 1.0, 4.0], device=device, dtype=dtype)
        out = polyharmonic_kernel(squared, 1)
        assert out.dtype == dtype and out.device.type == device.type
        assert out.tolist() == pytest.approx([0.0, 1.0, 2.0], abs=1e-3)

    @pytest.mark.parametrize("order", [0, -1])
    def test_exception_order(self, order: int) -> None:
        with pytest.raises(ValueError, match="order"):
            polyharmonic_kernel(torch.ones(3), order)

    @pytest.mark.parametrize("shape", [(0,), (7,), (2, 3), (2, 4, 5), (1, 1, 1, 3)])
    @pytest.mark.parametrize("order", [1, 2])
    def test_cardinality(self, shape: tuple[int, ...], order: int, device: torch.device) -> None:
        squared = torch.rand(shape, device=device)
        assert polyharmonic_kernel(squared, order).shape == shape

    @pytest.mark.parametrize("order", ORDERS)
    def test_feature_against_closed_form(
        self, order: int, device: torch.device, dtype: torch.dtype, tolerance: object
    ) -> None:
        g = torch.Generator().manual_seed(order)
        # r in [0.1, 3.2] (log r changes sign at 1), plus r = 0 and a negative round-off "distance".
        squared = torch.cat([torch.tensor([0.0, -1e-3]), torch.rand(200, generator=g, dtype=torch.float64) * 10 + 0.01])
        squared = squared.to(dtype)  # the reference sees the same rounded input
        out = polyharmonic_kernel(squared.to(device), order)
        expected = torch.from_numpy(_reference(squared.double().numpy(), order))
        rtol, atol = tolerance(dtype)
        torch.testing.assert_close(out.cpu().double(), expected, rtol=rtol, atol=atol)

    def test_zero_and_negative_inputs_give_zero(self, device: torch.device, dtype: torch.dtype) -> None:
        # Round-off can make a matrix-product distance slightly negative: it counts as 0, never NaN.
        squared = torch.tensor([0.0, -1e-6, -1.0], device=device, dtype=dtype)
        for order in ORDERS:
            out = polyharmonic_kernel(squared, order)
            assert torch.isfinite(out).all() and out.abs().max() < 1e-6, (order, out)

    @pytest.mark.parametrize("order", ORDERS)
    def test_gradcheck(self, order: int, device: torch.device) -> None:
        squared = (torch.rand(2, 6, device=device, dtype=torch.float64) * 4 + 0.05).requires_grad_()
        assert torch.autograd.gradcheck(lambda s: polyharmonic_kernel(s, order), (squared,), fast_mode=True)

    @pytest.mark.parametrize("order", ORDERS)
    def test_gradient_is_zero_at_zero(self, order: int, device: torch.device) -> None:
        # The documented subgradient at r = 0 (the kernel's derivative in r^2 is unbounded there for order 1).
        squared = torch.zeros(3, device=device, dtype=torch.float64, requires_grad=True)
        (grad,) = torch.autograd.grad(polyharmonic_kernel(squared, order).sum(), squared)
        assert torch.equal(grad, torch.zeros_like(grad))

    @pytest.mark.parametrize("order", [1, 2])
    def test_dynamo(self, order: int, device: torch.device, dtype: torch.dtype, tolerance: object) -> None:
        torch._dynamo.reset()
        compiled = torch.compile(polyharmonic_kernel, fullgraph=True, backend="aot_eager")
        squared = torch.rand(4, 5, device=device, dtype=dtype) * 3
        rtol, atol = tolerance(dtype)
        torch.testing.assert_close(compiled(squared, order), polyharmonic_kernel(squared, order), rtol=rtol, atol=atol)
