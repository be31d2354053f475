"""``rgb_crop=True``: FuseSeg's RGB branch on the stride-aligned image crop the warp reads, on a real KITTI frame."""

from __future__ import annotations

import warnings

import pytest
import torch

from fuseseg.models import build_model
from fuseseg.models.fuseseg import RGB_CROP_MARGIN, FuseSeg
from fuseseg_geo import SplineWarp

RANGE = (64, 512)
IMAGE = (375, 1242)
KEYS = ("range_image", "mask", "image", "corr_range_xy", "corr_image_xy", "corr_mask")


def _model(**options: object) -> FuseSeg:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # no ImageNet weights here: random initialisation warns
        return build_model("fuseseg", **options).eval()  # type: ignore[return-value]


def _box(model: FuseSeg, batch: dict, range_size=RANGE, image_size=IMAGE) -> tuple[int, int, int, int] | None:
    field = model.fit(batch)
    model._visible = model.visibility(batch["corr_range_xy"], batch["corr_mask"], range_size)
    try:
        return model.rgb_crop_box(field, range_size, image_size)
    finally:
        model._visible = None


def test_crop_is_stride_aligned_and_covers_what_the_warp_reads(kitti_batch: dict) -> None:
    model = _model(rgb_crop=True)
    box = _box(model, kitti_batch)
    assert box is not None
    top, left, bottom, right = box
    stride = max(model.rgb_branch.total_stride)
    assert stride == 32 and top % stride == 0 and left % stride == 0
    assert (bottom - top) % stride == 0 or bottom == IMAGE[0]
    assert (right - left) % stride == 0 or right == IMAGE[1]
    assert 0 < top < bottom <= IMAGE[0]  # the top of the image lies above every beam
    field = model.fit(kitti_batch)
    for layer, width_stride in (("fire2", 4), ("fire4", 8), ("fire7", 16)):
        level = (64, 512 // width_stride)
        positions = field.level_positions(level, RANGE)[0]
        seen = SplineWarp.visibility(kitti_batch["corr_range_xy"], level, RANGE, kitti_batch["corr_mask"])[0]
        x, y = positions[seen.flatten()].unbind(-1)
        assert float(y.min()) - RGB_CROP_MARGIN >= top and float(y.max()) <= bottom, layer
        assert float(x.min()) - RGB_CROP_MARGIN >= left or left == 0, layer


def test_margin_widens_the_box_by_whole_strides(kitti_batch: dict) -> None:
    boxes = {m: _box(_model(rgb_crop=True, rgb_crop_margin=m), kitti_batch) for m in (0, 32, 64, 200)}
    field = _model().fit(kitti_batch)
    tops = []  # the highest image row the warp samples at a visible pixel, over the three fused levels
    for width_stride in (4, 8, 16):
        level = (64, 512 // width_stride)
        seen = SplineWarp.visibility(kitti_batch["corr_range_xy"], level, RANGE, kitti_batch["corr_mask"])[0]
        tops.append(float(field.level_positions(level, RANGE)[0][seen.flatten()][:, 1].min()))
    y_top = min(tops)
    for margin, box in boxes.items():
        if margin == 200:
            assert box is None  # the margin reaches the whole image
            continue
        assert box is not None
        top = box[0]
        # The origin is the stride-32 row at or above the highest position less the margin, never lower.
        assert top % 32 == 0 and top <= max(0.0, y_top - margin) < top + 32 + 1e-6, (margin, top, y_top)
    assert boxes[0][0] >= boxes[32][0] >= boxes[64][0]


@pytest.mark.parametrize("margin", [-1, 1.5, True, "64"])
def test_margin_must_be_a_non_negative_int(margin: object) -> None:
    with pytest.raises(ValueError, match="rgb_crop_margin must be an int >= 0"):
        _model(rgb_crop=True, rgb_crop_margin=margin)


def test_crop_off_or_whole_image_gives_no_crop(kitti_batch: dict) -> None:
    assert _box(_model(), kitti_batch) is None  # the switch is off by default
    # Correspondences that reach the whole image: a 64 x 64 range frame onto a 64 x 64 image, one to one.
    rows, cols = torch.meshgrid(torch.arange(64.0), torch.arange(64.0), indexing="ij")
    xy = torch.stack([cols, rows], -1).reshape(1, -1, 2) + 0.5
    batch = {"corr_range_xy": xy, "corr_image_xy": xy.clone(), "corr_mask": torch.ones(1, xy.shape[1], dtype=bool)}
    model = _model(rgb_crop=True, num_control_points=8)
    assert _box(model, batch, (64, 64), (64, 64)) is None
    inputs = {"range_image": torch.rand(1, 5, 64, 64), "mask": None, "image": torch.rand(1, 3, 64, 64), **batch}
    with torch.no_grad():
        cropped = model(**inputs)
        model.rgb_crop = False
        torch.testing.assert_close(cropped, model(**inputs), rtol=0, atol=0)


def test_rgb_crop_needs_the_image_input() -> None:
    with pytest.raises(ValueError, match="rgb_input='image'"):
        _model(rgb_crop=True, rgb_input="range_view")
    with pytest.raises(TypeError, match="rgb_crop must be a bool"):
        _model(rgb_crop="yes")


def test_cropped_features_match_the_uncropped_at_visible_pixels(kitti_batch: dict, calibrate) -> None:
    """The warp samples the crop's features at the same positions; only MobileNetV2's zero padding at the crop
    border differs. It does not reach features[6] (stride 8) at all, barely features[13] (stride 16); features[18]
    (stride 32, a receptive field larger than the image) differs noticeably, which is why the switch is off."""
    inputs = {k: kitti_batch[k] for k in KEYS}
    model = calibrate(_model(crf=False, squeeze_before_warp=False), **inputs)  # O(1) features, as trained weights
    warped: dict[int, torch.Tensor] = {}
    original = model.warp_features

    def record(features: torch.Tensor, field: object, **sizes: object) -> torch.Tensor:
        warped[features.shape[1]] = out = original(features, field, **sizes)
        return out

    model.warp_features = record  # type: ignore[method-assign]
    with torch.no_grad():
        model(**inputs)
        full = dict(warped)
        model.rgb_crop = True
        model(**inputs)
    # (channels, level width) -> bound on mean |difference| / mean |feature| at the visible pixels.
    for channels, width, bound in ((32, 128, 1e-6), (96, 64, 0.01), (1280, 32, 0.2)):
        seen = SplineWarp.visibility(inputs["corr_range_xy"], (64, width), RANGE, inputs["corr_mask"])[0]
        a, b = full[channels][0][:, seen], warped[channels][0][:, seen]
        relative = float((a - b).abs().mean() / a.abs().mean())
        assert relative <= bound, (channels, relative)
        assert torch.equal(warped[channels][0][:, ~seen], torch.zeros_like(warped[channels][0][:, ~seen]))


def test_config_switch_reaches_the_model() -> None:
    from fuseseg.config import ModelConfig
    from fuseseg.engine.modeling import build_from_config

    assert ModelConfig().rgb_crop is False
    assert build_from_config(ModelConfig(variant="fuseseg", rgb_crop=True)).rgb_crop is True
    assert build_from_config(ModelConfig(variant="fuseseg")).rgb_crop is False
    with pytest.raises(ValueError, match="model.rgb_crop"):  # a model without the crop never ignores the switch
        build_from_config(ModelConfig(variant="sqseg", rgb_crop=True))
