"""RigWarp on the real nuScenes frame (six cameras): one fit and one sampling call equal six single-camera warps,
the merge is the mean over the cameras that see a pixel, and the visibility comes from the correspondences."""

from __future__ import annotations

import doctest

import pytest
import torch

import fuseseg_geo.rig_warp
from fuseseg_geo import RangeProjector, RigField, RigWarp, SensorSpec, SplineWarp, visibility_mask

FRAME = (32, 1024)  # the nuScenes range image
IMAGE = (900, 1600)
LEVELS = ((32, 256), (32, 128), (32, 64))


@pytest.fixture(scope="module")
def rig_batch(nuscenes):
    projector = RangeProjector(*FRAME, (-180.0, 180.0), sensor=SensorSpec.nuscenes(), azimuth_origin_deg=90.0)
    corr = nuscenes.rig.correspondences(projector(nuscenes.points, beam_ids=nuscenes.ring))
    gen = torch.Generator().manual_seed(0)
    features = torch.rand(1, len(nuscenes.rig), 8, 57, 100, generator=gen)  # stride 16 of 900 x 1600
    return corr, features


def single_camera(warp: SplineWarp, corr, features, k: int, level):
    mask = corr.mask[:, k]
    used = int(mask.sum())
    field = warp.fit(corr.target_xy[:, k, :used], corr.source_xy[:, k, :used])
    sizes = {"target_size": level, "target_frame_size": FRAME, "source_frame_size": IMAGE}
    return warp(features[:, k], field, **sizes), field


@pytest.mark.parametrize("mode", ["spline", "hybrid"])
def test_equals_six_single_camera_warps(rig_batch, mode):
    corr, features = rig_batch
    assert (corr.counts > 100).all() and len(set(corr.counts[0].tolist())) > 1  # ragged counts
    rig_warp = RigWarp(num_control_points=48, mode=mode)
    field = rig_warp.fit(corr.target_xy, corr.source_xy, corr.mask)
    for level in LEVELS:
        warped, visible = rig_warp.warp_cameras(
            features, field, target_size=level, target_frame_size=FRAME, source_frame_size=IMAGE
        )
        for k in range(features.shape[1]):
            alone, _ = single_camera(SplineWarp(48, mode=mode), corr, features, k, level)
            torch.testing.assert_close(warped[:, k], alone, rtol=0, atol=1e-4)  # features in [0, 1]
            assert torch.equal(
                visible[:, k], SplineWarp.visibility(corr.target_xy[:, k], level, FRAME, corr.mask[:, k])
            )
    spline = field.camera(2)
    alone = SplineWarp(48).fit(
        corr.target_xy[:, 2, : int(corr.counts[0, 2])], corr.source_xy[:, 2, : int(corr.counts[0, 2])]
    )
    torch.testing.assert_close(spline(corr.target_xy[:, 2]), alone(corr.target_xy[:, 2]), rtol=1e-5, atol=1e-3)


def test_merge_is_the_mean_over_the_cameras_that_see_a_pixel(rig_batch):
    corr, features = rig_batch
    rig_warp = RigWarp(num_control_points=48)
    field = rig_warp.fit(corr.target_xy, corr.source_xy, corr.mask)
    sizes = {"target_size": (32, 1024), "target_frame_size": FRAME, "source_frame_size": IMAGE}
    merged, visible = rig_warp(features, field, **sizes)
    warped, _ = rig_warp.warp_cameras(features, field, **sizes)
    count = visible.sum(1)  # (B, H, W)
    assert (count >= 2).any()  # neighbouring cameras overlap
    # a loop over the pixels seen by two cameras, and those seen by none
    b, rows, cols = torch.nonzero(count == 2, as_tuple=True)
    for i in range(0, len(rows), 97):
        seen = visible[b[i], :, rows[i], cols[i]]
        expected = warped[b[i], seen, :, rows[i], cols[i]].mean(0)
        torch.testing.assert_close(merged[b[i], :, rows[i], cols[i]], expected)
    assert (merged.permute(1, 0, 2, 3)[:, count == 0] == 0).all()
    # at the full resolution a range pixel is visible for a camera iff it is one of its correspondences
    assert torch.equal(visible, corr.visible)


def test_per_camera_source_sizes(rig_batch):
    corr, features = rig_batch
    rig_warp = RigWarp(num_control_points=24)
    field = rig_warp.fit(corr.target_xy, corr.source_xy, corr.mask)
    sizes = {"target_size": (32, 128), "target_frame_size": FRAME}
    same, _ = rig_warp(features, field, source_frame_size=IMAGE, **sizes)
    listed, _ = rig_warp(features, field, source_frame_size=[IMAGE] * 6, **sizes)
    assert torch.equal(same, listed)
    # one camera reported at half the size: its positions leave its frame sooner, the others are unchanged
    half, _ = rig_warp.warp_cameras(features, field, source_frame_size=[IMAGE] * 5 + [(450, 800)], **sizes)
    full, _ = rig_warp.warp_cameras(features, field, source_frame_size=IMAGE, **sizes)
    assert torch.equal(half[:, :5], full[:, :5]) and not torch.equal(half[:, 5], full[:, 5])


def test_gradients_reach_features_and_positions(rig_batch):
    corr, features = rig_batch
    source = corr.source_xy.clone().requires_grad_()
    feats = features.clone().requires_grad_()
    rig_warp = RigWarp(num_control_points=24)
    field = rig_warp.fit(corr.target_xy, source, corr.mask)
    merged, _ = rig_warp(feats, field, target_size=(32, 128), target_frame_size=FRAME, source_frame_size=IMAGE)
    merged.square().sum().backward()
    assert feats.grad.abs().sum() > 0 and source.grad[corr.mask].abs().sum() > 0
    assert (source.grad[~corr.mask] == 0).all()


def test_a_camera_without_correspondences():
    grid = torch.tensor([[0.5, 0.5], [8.5, 0.5], [0.5, 8.5], [8.5, 8.5], [4.5, 4.5]])
    target = grid.expand(2, 3, -1, -1).clone()
    mask = torch.ones(2, 3, 5, dtype=torch.bool)
    mask[1, 2] = False  # camera 2 sees nothing in sample 1
    rig_warp = RigWarp(num_control_points=5)
    field = rig_warp.fit(target, 2 * target, mask)
    assert field.valid.tolist() == [[True, True, True], [True, True, False]]
    merged, visible = rig_warp(torch.ones(2, 3, 1, 20, 20), field, target_size=(16, 16), target_frame_size=(16, 16),
                               source_frame_size=(20, 20))  # fmt: skip
    assert not visible[1, 2].any() and torch.equal(visible[1, 0], visible[0, 2])
    assert torch.equal(merged[0], merged[1])  # the other cameras see the same pixels


def test_bad_input():
    rig_warp = RigWarp(num_control_points=4)
    with pytest.raises(ValueError, match="target_xy"):
        rig_warp.fit(torch.rand(2, 5, 2), torch.rand(2, 5, 2))
    with pytest.raises(ValueError, match="mask"):
        rig_warp.fit(torch.rand(1, 2, 5, 2), torch.rand(1, 2, 5, 2), torch.ones(1, 2, 4, dtype=torch.bool))
    field = rig_warp.fit(torch.rand(1, 2, 5, 2) * 8, torch.rand(1, 2, 5, 2) * 8)
    sizes = {"target_size": (4, 4), "target_frame_size": (8, 8)}
    with pytest.raises(ValueError, match="features"):
        rig_warp(torch.rand(1, 3, 1, 8, 8), field, source_frame_size=(8, 8), **sizes)
    with pytest.raises(ValueError, match="one \\(H, W\\) or 2 of them"):
        rig_warp(torch.rand(1, 2, 1, 8, 8), field, source_frame_size=[(8, 8)] * 3, **sizes)
    with pytest.raises(TypeError, match="RigField"):
        rig_warp(torch.rand(1, 2, 1, 8, 8), field.field, source_frame_size=(8, 8), **sizes)
    with pytest.raises(TypeError, match="not both"):
        RigWarp(SplineWarp(4), order=2)
    with pytest.raises(ValueError, match="num_cameras"):
        RigField(field.field, 3, field.target_xy, field.mask)


def test_visibility_mask_is_the_rigs(rig_batch):
    corr, _ = rig_batch
    field = RigWarp(num_control_points=8).fit(corr.target_xy, corr.source_xy, corr.mask)
    flat = visibility_mask(corr.target_xy.flatten(0, 1), (32, 64), FRAME, corr.mask.flatten(0, 1))
    assert torch.equal(field.visibility((32, 64), FRAME), flat.view(1, 6, 32, 64))


def test_docstrings():
    assert doctest.testmod(fuseseg_geo.rig_warp, raise_on_error=False).failed == 0
