"""warp_image_polyharmonic: smoke, exceptions, shapes (frames defaulted and given, invalid and hybrid fields),
values against kornia's warp_image_tps and hand-derived shifts, gradients, torch.compile.

References: kornia 0.9.2's ``warp_image_tps`` for order 2. Its spline maps normalised output coordinates to
normalised input coordinates; ours maps target-frame pixels to source-frame pixels. For square frames the two
normalisations (``u = 2 x / n - 1``, align_corners=False) are similarities, under which the thin-plate interpolant
is the same function, so a kornia fit on the normalised correspondences warps the image as ours does (kornia with
``padding_mode="border"``, masked to the source frame as ours is). By hand: an integer shift moves every pixel
centre onto a pixel centre, so the output is the image shifted, zero where it leaves the frame.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable

import pytest
import torch
from kornia.geometry import create_meshgrid
from kornia.geometry.transform import get_tps_transform, warp_image_tps, warp_points_tps

from fuseseg_geo import HybridField, PolyharmonicSpline, SplineWarp, warp_image_polyharmonic


def _correspondences(
    batch: int, num: int, frame: int, seed: int = 0, dtype: torch.dtype = torch.float64
) -> tuple[torch.Tensor, torch.Tensor]:
    """Target positions in a square frame and a smooth, non-affine map of them into another frame of that size."""
    gen = torch.Generator().manual_seed(seed)
    target = torch.rand(batch, num, 2, generator=gen, dtype=torch.float64) * frame
    source = 0.8 * target + 1.5 + torch.sin(target.flip(-1) / 2)
    return target.to(dtype), source.to(dtype)


def _kornia_fit(centers: torch.Tensor, values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)  # kornia 0.9.2's notice on which argument holds the centres
        return get_tps_transform(centers, values)


def _field(batch: int = 1) -> PolyharmonicSpline:
    return PolyharmonicSpline.fit(*(t.float() for t in _correspondences(batch, 8, 8)))


_IMAGE = torch.rand(1, 2, 8, 8)

# (what is called, error type, the argument named in the message)
EXCEPTIONS: dict[str, tuple[Callable[[], object], type[Exception], str]] = {
    "image not a tensor": (lambda: warp_image_polyharmonic(_IMAGE.tolist(), _field(), (4, 4)), TypeError, "image"),
    "image 3-d": (lambda: warp_image_polyharmonic(_IMAGE[0], _field(), (4, 4)), ValueError, "image"),
    "image other batch": (lambda: warp_image_polyharmonic(_IMAGE, _field(2), (4, 4)), ValueError, "image"),
    "image integer": (lambda: warp_image_polyharmonic(_IMAGE.long(), _field(), (4, 4)), TypeError, "image"),
    "image other device": (
        lambda: warp_image_polyharmonic(_IMAGE.to("meta"), _field(), (4, 4)),
        ValueError,
        "image is on meta",
    ),
    "output_size zero": (lambda: warp_image_polyharmonic(_IMAGE, _field(), (0, 4)), ValueError, "output_size"),
    "output_size short": (lambda: warp_image_polyharmonic(_IMAGE, _field(), (4,)), ValueError, "output_size"),
    "output_size float": (lambda: warp_image_polyharmonic(_IMAGE, _field(), (4.0, 4)), ValueError, "output_size"),
    "output_size bool": (lambda: warp_image_polyharmonic(_IMAGE, _field(), (True, 4)), ValueError, "output_size"),
    "target_frame_size negative": (
        lambda: warp_image_polyharmonic(_IMAGE, _field(), (4, 4), target_frame_size=(-8, 8)),
        ValueError,
        "target_frame_size",
    ),
    "source_frame_size three": (
        lambda: warp_image_polyharmonic(_IMAGE, _field(), (4, 4), source_frame_size=(8, 8, 3)),
        ValueError,
        "source_frame_size",
    ),
    "frame sizes positional": (
        lambda: warp_image_polyharmonic(_IMAGE, _field(), (4, 4), (8, 8)),  # keyword-only: sizes cannot swap
        TypeError,
        "positional",
    ),
}


class TestWarpImagePolyharmonic:
    def test_smoke(self, device: torch.device, dtype: torch.dtype) -> None:
        field = _field().to(device)
        image = torch.rand(1, 3, 8, 8, device=device).to(dtype)
        out = warp_image_polyharmonic(image, field, (4, 6))
        assert out.shape == (1, 3, 4, 6) and out.dtype == dtype and out.device.type == device.type
        assert torch.isfinite(out).all()

    @pytest.mark.parametrize("case", list(EXCEPTIONS))
    def test_exception(self, case: str) -> None:
        call, error, name = EXCEPTIONS[case]
        with pytest.raises(error, match=name):
            call()

    def test_exception_field_not_a_spline(self) -> None:
        # kornia's (kernel_centers, kernel_weights, affine_weights), what warp_image_tps takes: the error says what
        # field must be and how to convert kornia's triple
        centers, values = _correspondences(1, 8, 8)
        with pytest.raises(TypeError, match=r"field must be a PolyharmonicSpline.*from_kornia"):
            warp_image_polyharmonic(_IMAGE.double(), (centers, *_kornia_fit(centers, values)), (4, 4))

    @pytest.mark.parametrize(
        ("batch", "channels", "image_size", "output_size", "frames"),
        [
            (1, 1, (8, 8), (8, 8), None),
            (3, 5, (7, 13), (9, 4), None),
            (2, 0, (8, 8), (3, 3), None),  # no channels
            (2, 2, (1, 1), (1, 1), None),  # one pixel
            (2, 3, (47, 156), (64, 128), ((64, 512), (375, 1242))),  # a FuseSeg level: frames given
        ],
    )
    def test_cardinality(
        self,
        batch: int,
        channels: int,
        image_size: tuple[int, int],
        output_size: tuple[int, int],
        frames: tuple[tuple[int, int], tuple[int, int]] | None,
        device: torch.device,
    ) -> None:
        field = PolyharmonicSpline.fit(*(t.float().to(device) for t in _correspondences(batch, 9, 8, seed=batch)))
        image = torch.rand(batch, channels, *image_size, device=device)
        sizes = {} if frames is None else {"target_frame_size": frames[0], "source_frame_size": frames[1]}
        out = warp_image_polyharmonic(image, field, output_size, **sizes)
        assert out.shape == (batch, channels, *output_size)

    def test_cardinality_empty_batch(self, device: torch.device) -> None:
        field = PolyharmonicSpline.fit(*(t.float().to(device) for t in _correspondences(0, 9, 8)))
        out = warp_image_polyharmonic(torch.rand(0, 2, 8, 8, device=device), field, (4, 6))
        assert out.shape == (0, 2, 4, 6)

    def test_cardinality_defaults_are_the_output_and_image_frames(self, device: torch.device) -> None:
        field = _field(2).to(device)
        image = torch.rand(2, 2, 10, 12, device=device)
        given = warp_image_polyharmonic(image, field, (5, 6), target_frame_size=(5, 6), source_frame_size=(10, 12))
        assert torch.equal(warp_image_polyharmonic(image, field, (5, 6)), given)
        other = warp_image_polyharmonic(image, field, (5, 6), target_frame_size=(8, 8), source_frame_size=(8, 8))
        assert not torch.equal(other, given)  # the frames are used, not ignored

    def test_cardinality_invalid_and_hybrid_fields(self, device: torch.device) -> None:
        # an invalid sample (collinear correspondences) gives zeros beside a valid one; a HybridField is a field
        target, source = (t.float().to(device) for t in _correspondences(2, 9, 8))
        target[1] = torch.linspace(0.5, 7.5, 9, device=device)[:, None].expand(-1, 2)
        field = PolyharmonicSpline.fit(target, source)
        assert field.valid.tolist() == [True, False]
        image = torch.rand(2, 3, 8, 8, device=device)
        out = warp_image_polyharmonic(image, field, (4, 4))
        assert torch.equal(out[1], torch.zeros_like(out[1])) and out[0].abs().sum() > 0
        hybrid = HybridField(field, target, source)
        assert warp_image_polyharmonic(image, hybrid, (4, 4)).shape == (2, 3, 4, 4)

    @pytest.mark.parametrize("size", [8, 12])
    def test_feature_against_kornia_warp_image_tps(self, size: int, device: torch.device) -> None:
        target, source = (t.to(device) for t in _correspondences(2, 10, size, seed=size))
        source = 1.3 * source - 2.0  # partly outside the source frame
        image = torch.rand(2, 3, size, size, dtype=torch.float64, device=device)
        out = warp_image_polyharmonic(image, PolyharmonicSpline.fit(target, source, order=2), (size, size))
        centers, values = 2 * target / size - 1, 2 * source / size - 1  # grid_sample's align_corners=False frame
        kernel_weights, affine_weights = _kornia_fit(centers, values)
        expected = warp_image_tps(image, centers, kernel_weights, affine_weights, padding_mode="border")
        pixels = create_meshgrid(size, size, True, device, torch.float64, align_corners=False)  # kornia's own
        grid = warp_points_tps(pixels.reshape(1, -1, 2).expand(2, -1, -1), centers, kernel_weights, affine_weights)
        inside = ((grid >= -1) & (grid < 1)).all(-1).reshape(2, 1, size, size)
        assert not inside.all() and inside.float().mean() > 0.5  # both regimes are exercised
        torch.testing.assert_close(out, expected * inside, rtol=1e-9, atol=1e-9)

    @pytest.mark.parametrize("shift", [(0, 0), (2, -1), (-3, 4)])
    def test_feature_integer_shift(
        self, shift: tuple[int, int], device: torch.device, dtype: torch.dtype, tolerance: object
    ) -> None:
        # source = target + (dx, dy) whole pixels: output pixel (i, j) is image pixel (i + dy, j + dx), or 0 where
        # that is outside the image (output_size and image size as the frames)
        dx, dy = shift
        target, _ = _correspondences(1, 12, 10)
        field = PolyharmonicSpline.fit(target, target + torch.tensor([dx, dy], dtype=torch.float64))
        image = torch.rand(1, 2, 10, 10, dtype=torch.float64)
        out = warp_image_polyharmonic(image.to(device=device, dtype=dtype), field.to(device), (10, 10))
        expected = torch.zeros_like(image)
        rows, cols = slice(max(0, -dy), min(10, 10 - dy)), slice(max(0, -dx), min(10, 10 - dx))
        expected[..., rows, cols] = image[..., max(0, dy) : 10 + min(0, dy), max(0, dx) : 10 + min(0, dx)]
        rtol, atol = tolerance(dtype)
        assert out.dtype == dtype
        torch.testing.assert_close(out.cpu().double(), expected.to(dtype).double(), rtol=rtol, atol=atol)

    def test_gradcheck(self, device: torch.device) -> None:
        # w.r.t. the image and the fitted source positions (through the field's positions into grid_sample)
        target, source = (t.to(device) for t in _correspondences(1, 6, 8, seed=1))
        image = torch.rand(1, 2, 6, 7, dtype=torch.float64, device=device)

        def fn(img: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
            return warp_image_polyharmonic(img, PolyharmonicSpline.fit(target, s, order=2), (3, 4))

        inputs = (image.requires_grad_(), source.clone().requires_grad_())
        assert torch.autograd.gradcheck(fn, inputs, fast_mode=True)

    def test_gradcheck_kornia_weights(self, device: torch.device) -> None:
        # a kornia fit brought in with from_kornia: differentiable w.r.t. kornia's weights
        target, source = (t.to(device) for t in _correspondences(1, 6, 8, seed=2))
        image = torch.rand(1, 1, 8, 8, dtype=torch.float64, device=device)

        def fn(w: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
            return warp_image_polyharmonic(image, PolyharmonicSpline.from_kornia(target, w, a), (4, 4))

        inputs = tuple(t.clone().requires_grad_() for t in _kornia_fit(target, source))
        assert torch.autograd.gradcheck(fn, inputs, fast_mode=True)

    def test_dynamo(self, device: torch.device, dtype: torch.dtype, tolerance: object) -> None:
        torch._dynamo.reset()
        field = _field(2).to(device, torch.promote_types(dtype, torch.float32))  # the grid is float32 or better

        def warp(img: torch.Tensor, f: PolyharmonicSpline) -> torch.Tensor:
            return warp_image_polyharmonic(img, f, (6, 5), target_frame_size=(8, 8), source_frame_size=(8, 8))

        compiled = torch.compile(warp, fullgraph=True, backend="aot_eager")
        image = torch.rand(2, 3, 9, 7, device=device).to(dtype)
        rtol, atol = tolerance(dtype)
        torch.testing.assert_close(compiled(image, field), warp(image, field), rtol=rtol, atol=atol)

    @pytest.mark.slow  # a few seconds of compilation
    def test_dynamo_through_the_module(self, device: torch.device) -> None:
        # SplineWarp's fit feeding the functional, one graph (what a model's forward does)
        torch._dynamo.reset()
        warp = SplineWarp(6, order=2)

        def fit_and_warp(t: torch.Tensor, s: torch.Tensor, img: torch.Tensor) -> torch.Tensor:
            return warp_image_polyharmonic(img, warp.fit(t, s), (4, 4))

        target, source = (t.float().to(device) for t in _correspondences(2, 15, 8, seed=3))
        image = torch.rand(2, 2, 8, 8, device=device)
        compiled = torch.compile(fit_and_warp, fullgraph=True, backend="aot_eager")
        torch.testing.assert_close(
            compiled(target, source, image), fit_and_warp(target, source, image), rtol=1e-5, atol=1e-5
        )
