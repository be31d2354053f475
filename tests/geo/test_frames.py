"""Frame conventions: feature pixel centres, grid coordinates and the visibility of feature pixels."""

from __future__ import annotations

import doctest
import math

import pytest
import torch
import torch.nn.functional as F

import fuseseg_geo.frames
from fuseseg_geo import feature_pixel_centres, frame_to_grid, visibility_mask


def reference_visibility(target_xy, mask, level, frame):
    """Loops: a feature pixel is visible if a valid position falls into a frame pixel of its footprint."""
    (h, w), (H, W) = level, frame
    hit = torch.zeros(H, W, dtype=torch.bool)
    for (x, y), ok in zip(target_xy.tolist(), mask.tolist()):
        if ok and math.isfinite(x) and math.isfinite(y) and 0 <= x < W and 0 <= y < H:
            hit[int(y), int(x)] = True
    out = torch.zeros(h, w, dtype=torch.bool)
    for i in range(h):
        for j in range(w):
            r0, r1 = math.floor(i * H / h), math.ceil((i + 1) * H / h)
            c0, c1 = math.floor(j * W / w), math.ceil((j + 1) * W / w)
            out[i, j] = hit[r0:r1, c0:c1].any()
    return out


class TestVisibility:
    @pytest.mark.parametrize(("level", "frame"), [((8, 12), (8, 12)), ((4, 3), (8, 12)), ((3, 5), (8, 12))])
    def test_against_a_loop_reference(self, level, frame):
        gen = torch.Generator().manual_seed(0)
        xy = torch.rand(2, 30, 2, generator=gen) * torch.tensor([14.0, 10.0]) - 1.0  # some outside the frame
        xy[0, 3] = float("nan")
        mask = torch.rand(2, 30, generator=gen) > 0.3
        got = visibility_mask(xy, level, frame, mask)
        for b in range(2):
            assert torch.equal(got[b], reference_visibility(xy[b], mask[b], level, frame))

    def test_real_frame_covers_what_projects_into_the_image(self, frame):
        # the range pixels of the in-image correspondences, and nothing else
        corr = frame.correspondences
        full = visibility_mask(corr.range_xy[None], (64, 512), (64, 512), corr.valid[None])[0]
        valid = torch.zeros(64, 512, dtype=torch.bool)
        cells = corr.range_xy[corr.valid].long()  # pixel centres (c + 0.5, r + 0.5)
        valid[cells[:, 1], cells[:, 0]] = True
        assert torch.equal(full, valid) and 0 < full.sum() < corr.valid.numel()
        # a stride-4 level: a pixel is visible iff one of its 4 range pixels is (max pooling of the full mask)
        level = visibility_mask(frame.target_xy, (64, 128), (64, 512))[0]
        assert torch.equal(level, F.max_pool2d(valid[None].float(), (1, 4))[0].bool())

    def test_no_positions(self):
        assert not visibility_mask(torch.zeros(2, 0, 2), (4, 4), (8, 8)).any()


class TestConventions:
    def test_frame_to_grid_per_sample_sizes(self):
        positions = torch.tensor([[[5.0, 2.0]], [[5.0, 2.0]]])
        sizes = torch.tensor([[4, 10], [8, 20]])
        got = frame_to_grid(positions, sizes)
        torch.testing.assert_close(got[0], frame_to_grid(positions[0], (4, 10)))
        torch.testing.assert_close(got[1], frame_to_grid(positions[1], (8, 20)))

    def test_centres_map_to_align_corners_false_pixel_centres(self):
        # grid_sample(align_corners=False) of an image at its own pixel centres returns the image
        image = torch.rand(1, 2, 5, 7)
        grid = frame_to_grid(feature_pixel_centres((5, 7), (5, 7)), (5, 7)).reshape(1, 5, 7, 2)
        torch.testing.assert_close(F.grid_sample(image, grid, align_corners=False), image)

    def test_docstrings(self):
        assert doctest.testmod(fuseseg_geo.frames, raise_on_error=False).failed == 0
