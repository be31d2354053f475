"""warp_image_polyharmonic: SplineWarp's sampling as a function, low-precision features, devices, kornia fits."""

from __future__ import annotations

import doctest
import warnings

import pytest
import torch

import fuseseg_geo.functional
from fuseseg_geo import PolyharmonicSpline, SplineWarp, feature_pixel_centres, frame_to_grid, warp_image_polyharmonic

SIZES = {"target_size": (64, 128), "target_frame_size": (64, 512), "source_frame_size": (375, 1242)}


def test_equals_the_module(frame):
    warp = SplineWarp(48)
    field = warp.fit(frame.target_xy, frame.source_xy)
    features = torch.rand(1, 6, 47, 156)
    got = warp_image_polyharmonic(
        features, field, (64, 128), target_frame_size=(64, 512), source_frame_size=(375, 1242)
    )
    assert torch.equal(got, warp(features, field, **SIZES))


def test_samples_at_the_field_positions(frame):
    # an image whose colour is its own position: the output is the field's position wherever it is inside
    h, w = 375, 1242
    ys, xs = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
    field = SplineWarp(48).fit(frame.target_xy, frame.source_xy)
    out = warp_image_polyharmonic(torch.stack([xs, ys])[None], field, (64, 512))
    positions = field(feature_pixel_centres((64, 512), (64, 512))[None])[0].reshape(64, 512, 2)
    inside = (positions > 1).all(-1) & (positions[..., 0] < w - 1) & (positions[..., 1] < h - 1)
    assert inside.float().mean() > 0.4
    torch.testing.assert_close(out[0].permute(1, 2, 0)[inside], positions[inside], atol=1e-3, rtol=1e-4)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_low_precision_features_sample_on_a_float32_grid(frame, dtype):
    # the output is the float32 sampling of the same (rounded) features, rounded once: so the positions are the
    # float32 ones. A grid in the features' dtype moves bfloat16 positions by up to ~1 px in a 1242-px image.
    warp = SplineWarp(48)
    field = warp.fit(frame.target_xy, frame.source_xy)
    features = torch.rand(1, 4, 47, 156).to(dtype)
    out = warp(features, field, **SIZES)
    assert out.dtype == dtype
    expected = warp(features.float(), field, **SIZES).to(dtype)
    assert torch.equal(out, expected)
    # what a grid in the features' dtype would have cost, in pixels of the source frame
    positions = warp.feature_positions(field, (64, 128), (64, 512))
    rounded = frame_to_grid(positions, (375, 1242)).to(dtype).float()
    moved = ((rounded - frame_to_grid(positions, (375, 1242))) * torch.tensor([1242 / 2, 375 / 2])).norm(dim=-1)
    assert moved.max() > 0.1  # so the equality above is not trivially met


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_low_precision_correspondences_are_fitted_in_float32(frame, dtype):
    warp = SplineWarp(48)
    target, source = frame.target_xy.to(dtype), frame.source_xy.to(dtype)
    field = warp.fit(target, source)
    assert field.weights.dtype == torch.float32
    reference = warp.fit(target.float(), source.float())
    query = feature_pixel_centres((64, 128), (64, 512))[None]
    assert (field(query) - reference(query)).norm(dim=-1).max() < 0.01


def test_features_on_another_device_are_named():
    field = SplineWarp(4).fit(*(feature_pixel_centres((2, 2), (4, 4))[None],) * 2)
    with pytest.raises(ValueError, match="image is on meta but the field on cpu"):
        warp_image_polyharmonic(torch.empty(1, 2, 4, 4, device="meta"), field, (4, 4))


def test_a_kornia_fit_warps_features(frame):
    from kornia.geometry.transform import get_tps_transform

    warp = SplineWarp(48, order=2)
    index, _ = warp.select_control_points(frame.target_xy.double())
    ctrl_t, ctrl_s = frame.target_xy.double()[:, index[0]], frame.source_xy.double()[:, index[0]]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)  # kornia 0.9.2's notice on which centres to pass
        kernel_weights, affine_weights = get_tps_transform(ctrl_t, ctrl_s)
    field = PolyharmonicSpline.from_kornia(ctrl_t, kernel_weights, affine_weights).to(dtype=torch.float32)
    ours = PolyharmonicSpline.fit(ctrl_t, ctrl_s, order=2).to(dtype=torch.float32)
    features = torch.rand(1, 3, 47, 156)
    torch.testing.assert_close(
        warp_image_polyharmonic(features, field, (64, 128), target_frame_size=(64, 512), source_frame_size=(375, 1242)),
        warp_image_polyharmonic(features, ours, (64, 128), target_frame_size=(64, 512), source_frame_size=(375, 1242)),
        atol=1e-4,
        rtol=0,
    )


def test_bad_input():
    field = SplineWarp(4).fit(*(feature_pixel_centres((2, 2), (4, 4))[None],) * 2)
    with pytest.raises(ValueError, match="image"):
        warp_image_polyharmonic(torch.rand(2, 1, 4, 4), field, (4, 4))
    with pytest.raises(TypeError, match="image must be a floating point"):
        warp_image_polyharmonic(torch.ones(1, 1, 4, 4, dtype=torch.int64), field, (4, 4))
    with pytest.raises(ValueError, match="output_size"):
        warp_image_polyharmonic(torch.rand(1, 1, 4, 4), field, (0, 4))


def test_docstrings():
    assert doctest.testmod(fuseseg_geo.functional, raise_on_error=False).failed == 0
