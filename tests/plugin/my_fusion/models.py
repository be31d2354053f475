"""``TwoLevelFusion``: a small fusion network that is not FuseSeg, for proving that any model runs through the app.

The range branch is a three-stage encoder-decoder (strides 1, 2, 4 on the width, no Fire modules, no CRF); the
image branch two strided convolutions. One :class:`fuseseg_geo.SplineWarp` fit per batch brings the image
features of both image stages into the range view, at the two encoder levels (64 x W/2 and 64 x W/4). What it
writes beyond plain PyTorch: subclass :class:`fuseseg.models.FusionSegmenter`, set ``self.warp``, implement
``forward_fitted``, warping through ``self.warp_features``. The fit, the batch entries its warp options need, the
input checks, the zeroing of features where the camera does not look and the export graph come from the base.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fuseseg.models import KITTI_MEAN, KITTI_STD, FusionSegmenter
from fuseseg_geo import PolyharmonicSpline, SplineWarp

__all__ = ["TwoLevelFusion"]


def _block(cin: int, cout: int, stride: tuple[int, int] = (1, 1)) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1), nn.ReLU())


class TwoLevelFusion(FusionSegmenter):
    """Range encoder-decoder with image features warped in at two levels.

    Args:
        num_classes: classes of the logits.
        width: channels of the first range stage (the second has twice as many).
        image_width: channels of both image stages.
        num_control_points, order, warp_sampler, warp_occlusion, warp_mode: the warp (``fuseseg_geo.SplineWarp``);
            the names are the application's ``model.*`` keys, so the configuration reaches them.

    Shape:
        - range_image ``(B, 5, H, W)``, ``W`` a multiple of 4; image ``(B, 3, Hi, Wi)``, ``Hi, Wi >= 4``
        - Output: ``(B, num_classes, H, W)``
    """

    width_multiple = 4
    min_image_size = 4

    def __init__(
        self,
        num_classes: int = 4,
        *,
        width: int = 16,
        image_width: int = 8,
        num_control_points: int = 24,
        order: int = 1,
        warp_sampler: str = "fps",
        warp_occlusion: str = "keep",
        warp_mode: str = "spline",
    ) -> None:
        super().__init__()
        self.warp = SplineWarp(
            num_control_points, order=order, sampler=warp_sampler, occlusion=warp_occlusion, mode=warp_mode
        )
        self.register_buffer("mean", torch.tensor(KITTI_MEAN).view(1, 5, 1, 1))
        self.register_buffer("std", torch.tensor(KITTI_STD).view(1, 5, 1, 1))
        self.stem = _block(5, width)  # 64 x W
        self.down1 = _block(width, width, (1, 2))  # 64 x W/2
        self.down2 = _block(width + image_width, 2 * width, (1, 2))  # 64 x W/4
        self.image1 = _block(3, image_width, (2, 2))  # Hi/2 x Wi/2
        self.image2 = _block(image_width, image_width, (2, 2))  # Hi/4 x Wi/4
        self.up = _block(2 * width + image_width, width)
        self.head = nn.Conv2d(2 * width, num_classes, 1)

    def forward_fitted(self, range_image: Tensor, mask: Tensor, image: Tensor, field: PolyharmonicSpline) -> Tensor:
        frames = {"target_frame_size": tuple(range_image.shape[-2:]), "source_frame_size": tuple(image.shape[-2:])}
        x = (range_image - self.mean) / self.std * mask[:, None]
        skip = self.stem(x)  # (B, w, H, W)
        level1 = self.down1(skip)  # (B, w, H, W/2)
        image1 = self.image1(image)
        image2 = self.image2(image1)
        warped1 = self.warp_features(image1, field, target_size=tuple(level1.shape[-2:]), **frames)
        level2 = self.down2(torch.cat([level1, warped1], 1))  # (B, 2w, H, W/4)
        warped2 = self.warp_features(image2, field, target_size=tuple(level2.shape[-2:]), **frames)
        up = self.up(torch.cat([level2, warped2], 1))
        up = F.interpolate(up, size=skip.shape[-2:], mode="bilinear", align_corners=False)
        return self.head(torch.cat([up, skip], 1))
