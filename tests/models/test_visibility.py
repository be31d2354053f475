"""No image features where no camera looks: the fusion models zero the warped RGB features at the range feature
pixels that hold no correspondence, on a real KITTI frame, and leave them unchanged elsewhere."""

from __future__ import annotations

import warnings

import pytest
import torch

from fuseseg.models import build_model
from fuseseg.models.fusion import pool_visibility
from fuseseg_geo import SplineWarp, visibility_mask

RANGE = (64, 512)
# FuseSeg's fused levels (Fire2, Fire4, Fire7) and the range frame itself.
LEVELS = [(64, 512), (64, 128), (64, 64), (64, 32)]


def _model(name: str = "fuseseg", **options: object) -> torch.nn.Module:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # no ImageNet weights here: random initialisation warns
        return build_model(name, **options).eval()


@pytest.mark.parametrize("level", [*LEVELS, (48, 100), (7, 30)])
def test_pooled_visibility_equals_visibility_mask(kitti_batch: dict, level: tuple[int, int]) -> None:
    xy, mask = kitti_batch["corr_range_xy"], kitti_batch["corr_mask"]
    full = visibility_mask(xy, RANGE, RANGE, mask)
    assert torch.equal(pool_visibility(full, level), SplineWarp.visibility(xy, level, RANGE, mask))


def test_pooled_visibility_rejects_a_flat_mask() -> None:
    with pytest.raises(ValueError, match="visible"):
        pool_visibility(torch.ones(64, 512, dtype=torch.bool), (64, 128))


@pytest.mark.parametrize("level", LEVELS)
def test_warp_features_zero_exactly_where_no_correspondence(kitti_batch: dict, level: tuple[int, int]) -> None:
    model = _model()
    field = model.fit(kitti_batch)
    visible = model.visibility(kitti_batch["corr_range_xy"], kitti_batch["corr_mask"], RANGE)
    features = torch.rand(1, 7, 12, 39) + 0.5  # positive everywhere: a warped zero can only come from the mask
    sizes = {"target_size": level, "target_frame_size": RANGE, "source_frame_size": (375, 1242)}
    plain = model.warp(features, field, **sizes)
    seen = SplineWarp.visibility(kitti_batch["corr_range_xy"], level, RANGE, kitti_batch["corr_mask"])
    # The spline extrapolates: some pixels without a correspondence do receive features without the mask.
    assert bool((plain.abs().sum(1)[~seen] > 0).any())
    model._visible = visible
    try:
        masked = model.warp_features(features, field, **sizes)
    finally:
        model._visible = None
    assert torch.equal(masked[:, :, ~seen[0]], torch.zeros_like(masked[:, :, ~seen[0]]))
    assert torch.equal(masked[:, :, seen[0]], plain[:, :, seen[0]])


def test_fuseseg_output_ignores_features_where_no_camera_looks(kitti_batch: dict) -> None:
    """Changing the image where no correspondence reaches changes nothing in FuseSeg's RGB input to the fusion:
    the fused squeezes see zero there either way, so the logits at range pixels far from any visible pixel match."""
    model = _model(crf=False)
    keys = ("range_image", "mask", "image", "corr_range_xy", "corr_image_xy", "corr_mask")
    inputs = {k: kitti_batch[k] for k in keys}
    recorded: dict[int, torch.Tensor] = {}
    original = model.warp_features

    def record(features: torch.Tensor, field: object, **sizes: object) -> torch.Tensor:
        out = original(features, field, **sizes)
        recorded[out.shape[-1]] = out
        return out

    model.warp_features = record  # type: ignore[method-assign]
    with torch.no_grad():
        model(**inputs)
    for width, warped in recorded.items():
        seen = SplineWarp.visibility(inputs["corr_range_xy"], (64, width), RANGE, inputs["corr_mask"])
        assert bool((warped.abs().sum(1)[seen] > 0).any())
        assert float(warped.abs().sum(1)[~seen].max()) == 0.0


def test_rrgb_masks_its_range_view_image(kitti_batch: dict) -> None:
    model = _model("fuseseg_rrgb", crf=False)
    field = model.fit(kitti_batch)
    visible = model.visibility(kitti_batch["corr_range_xy"], kitti_batch["corr_mask"], RANGE)
    image = kitti_batch["image"]
    captured: list[torch.Tensor] = []
    branch = model.rgb_branch.forward

    def capture(x: torch.Tensor) -> list[torch.Tensor]:
        captured.append(x)
        return branch(x)

    model.rgb_branch.forward = capture  # type: ignore[method-assign]
    with torch.no_grad():
        model.run_fitted(kitti_batch["range_image"], kitti_batch["mask"], image, field, visible)
    (view,) = captured
    assert view.shape == (1, 3, *RANGE)
    plain = model.warp(image, field, target_size=RANGE, target_frame_size=RANGE, source_frame_size=(375, 1242))
    assert float(view[:, :, ~visible[0]].abs().max()) == 0.0
    assert torch.equal(view[:, :, visible[0]], plain[:, :, visible[0]])


def test_fraction_of_range_pixels_that_extrapolated_features(kitti_samples: list[dict]) -> None:
    """On both bundled frames, the pixels the mask zeroes are those that received extrapolated features: a few
    percent of the range image (the points above the image and beside its edges)."""
    model = _model()
    for sample in kitti_samples:
        xy, mask = sample["corr_range_xy"][None], sample["corr_mask"][None]
        field = model.warp.fit(xy, sample["corr_image_xy"][None], mask)
        features = torch.ones(1, 1, 375, 1242)
        for level in LEVELS:
            sizes = {"target_size": level, "target_frame_size": RANGE, "source_frame_size": (375, 1242)}
            got = model.warp(features, field, **sizes)[0, 0] > 0
            seen = SplineWarp.visibility(xy, level, RANGE, mask)[0]
            zeroed = float((got & ~seen).float().mean())
            assert 0.0 < zeroed < 0.25, (level, zeroed)
