"""SqueezeSeg, the range branch of FuseSeg (``docs/paper.md``, section "SqueezeSeg (range branch)").

Encoder (all strides and pools on the width only; resolutions for an input of 64 x W)::

    conv1 3x3 /(1,2) 64 ........... 64 x W/2      conv1_skip 1x1 64 ... 64 x W
    pool1 3x3 /(1,2), fire2, fire3 . 64 x W/4     (squeeze 16, expand 64 + 64)
    pool3, fire4, fire5 ............ 64 x W/8     (32, 128 + 128)
    pool5, fire6 .. fire9 .......... 64 x W/16    (48, 192 + 192 for 6-7; 64, 256 + 256 for 8-9)

Decoder: fire_deconv10 (64, 128 + 128) + fire5, fire_deconv11 (32, 64 + 64) + fire3, fire_deconv12 (16, 32 + 32)
+ conv1, fire_deconv13 (16, 32 + 32) + conv1_skip, dropout 0.5, conv14 3x3 to the class logits, then the recurrent
CRF (:class:`~fuseseg.models.crf.RecurrentCRF`). The width must be a multiple of 16.

Convention:
    ``range_image`` channels are x, y, z, range, intensity (the order of :class:`fuseseg_geo.RangeImage`). docs/paper.md
    quotes the normalisation in the release's order (x, y, z, intensity, range); :data:`KITTI_MEAN` and
    :data:`KITTI_STD` are reordered to ours. As in the release every pixel is normalised, empty ones (zero) too.

Fusion hook: networks that concatenate features after a Fire module (FuseSeg) pass ``fusion_channels``, which widens
the input of the Fire that follows, and a ``fuse`` callback to :meth:`SqueezeSeg.segment` that computes that Fire's
squeeze pre-activation from the range features (see :mod:`fuseseg.models.fuseseg`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fuseseg.contract import CLASS_NAMES, NUM_CLASSES
from fuseseg.models.base import ModelInputs, RangeSegmenter
from fuseseg.models.crf import RecurrentCRF
from fuseseg.models.fire import Fire, FireDeconv, _init_conv
from fuseseg.models.point_colors import point_colors
from fuseseg.models.registry import register_model
from fuseseg.models.row_strips import conv_rows, input_rows, strips_apply

__all__ = [
    "CLASS_NAMES",  # fuseseg.contract's, re-exported beside the normalisation
    "FUSABLE_LAYERS",
    "KITTI_MEAN",
    "KITTI_STD",
    "TAIL_ROWS",
    "FuseCallback",
    "SqueezeSeg",
]

#: Input mean per channel x, y, z, range, intensity (docs/paper.md lists x, y, z, intensity, range: 10.88, 0.23, -1.04,
#: 0.21, 12.12).
KITTI_MEAN = (10.88, 0.23, -1.04, 12.12, 0.21)
#: Input std per channel x, y, z, range, intensity (docs/paper.md order: 11.47, 6.91, 0.86, 0.16, 12.32).
KITTI_STD = (11.47, 6.91, 0.86, 12.32, 0.16)

#: Output rows per strip of SqueezeSeg's full-resolution tail (``fire_deconv13``, the skip, ``conv14``) in eval
#: mode on the CPU (attribute ``tail_rows``; 0: whole maps), see :meth:`SqueezeSeg.segment`; measured best on
#: KITTI's 64 x 512 at batch 1 (``benchmarks/test_bench_rgb_crop.py``).
TAIL_ROWS = 16

#: Fire modules after which features can be concatenated, with the Fire that consumes them and the width
#: divisor of their resolution (64 x W / divisor).
FUSABLE_LAYERS: dict[str, tuple[str, int]] = {
    "fire2": ("fire3", 4),
    "fire4": ("fire5", 8),
    "fire6": ("fire7", 16),
    "fire7": ("fire8", 16),
    "fire8": ("fire9", 16),
}

#: ``fuse(layer, features, consumer) -> squeeze pre-activation of consumer``: ``layer`` is the fused layer's
#: name (e.g. ``"fire2"``), ``features`` its output ``(B, C, 64, W')``, ``consumer`` the following Fire module.
FuseCallback = Callable[[str, Tensor, Fire], Tensor]


@register_model("sqseg")
@register_model("sqseg_rgb", point_colors=True)
class SqueezeSeg(RangeSegmenter):
    """SqueezeSeg with the recurrent CRF; also the ``sqseg_rgb`` baseline and FuseSeg's range branch.

    Args:
        num_classes: number of classes (paper: 4, see :data:`CLASS_NAMES`).
        point_colors: append the colour of each pixel's point as 3 extra input channels (the ``sqseg_rgb``
            baseline, docs/paper.md "Baselines"); the forward then needs ``image`` and the correspondences.
        crf: apply the recurrent CRF after conv14 (switch off for ablations).
        crf_iterations: mean-field iterations (paper: 3).
        dropout: drop probability before conv14 (paper: keep 0.5).
        fusion_channels: extra channels concatenated after a Fire module, keyed by a name of
            :data:`FUSABLE_LAYERS` (FuseSeg: ``{"fire2": 32, "fire4": 96, "fire7": 1280}``).
        input_mean: per-channel mean of x, y, z, range, intensity (a buffer, saved with the weights).
        input_std: per-channel std of x, y, z, range, intensity.

    Shape:
        - range_image: ``(B, 5, 64, W)`` raw x, y, z, range, intensity, ``W`` a multiple of 16
        - mask: ``(B, 64, W)`` bool (``None``: all valid)
        - image, corr_range_xy, corr_image_xy, corr_mask: only with ``point_colors``, see
          :func:`~fuseseg.models.point_colors.point_colors`; ignored otherwise
        - Output: ``(B, num_classes, 64, W)`` logits

    The height is free (strides act on the width only), so a 32-beam sensor works as it is.

    In eval mode on the CPU the full-resolution tail runs in strips of :data:`TAIL_ROWS` rows (``tail_rows``):
    the same values, without the 64-channel full-resolution maps in memory whole. ``fire_deconv13``,
    ``conv1_skip`` and ``conv14`` then run through their parameters, not as modules; a forward hook on any of them
    (or a global one) makes the call run them whole, as ``tail_rows = 0`` always does.

    Example:
        >>> model = SqueezeSeg().eval()
        >>> model(torch.rand(1, 5, 64, 64), torch.ones(1, 64, 64, dtype=torch.bool)).shape
        torch.Size([1, 4, 64, 64])
    """

    def __init__(
        self,
        num_classes: int = NUM_CLASSES,
        *,
        point_colors: bool = False,
        crf: bool = True,
        crf_iterations: int = 3,
        dropout: float = 0.5,
        fusion_channels: Mapping[str, int] | None = None,
        input_mean: Sequence[float] = KITTI_MEAN,
        input_std: Sequence[float] = KITTI_STD,
    ) -> None:
        super().__init__()
        fusion = dict(fusion_channels or {})
        unknown = sorted(set(fusion) - set(FUSABLE_LAYERS))
        if unknown:
            raise ValueError(f"Cannot fuse after {unknown}: expected names among {sorted(FUSABLE_LAYERS)}")
        if len(input_mean) != 5 or len(input_std) != 5:
            raise ValueError("input_mean and input_std need 5 values (x, y, z, range, intensity)")
        self.num_classes = num_classes
        self.point_colors = point_colors
        self.needs_image = self.needs_correspondences = point_colors
        self.fusion_channels = fusion
        self.in_channels = 5 + (3 if point_colors else 0)
        self.register_buffer("input_mean", torch.tensor(input_mean, dtype=torch.float32).view(1, 5, 1, 1))
        self.register_buffer("input_std", torch.tensor(input_std, dtype=torch.float32).view(1, 5, 1, 1))

        def extra(after: str) -> int:
            return fusion.get(after, 0)

        c = self.in_channels
        self.conv1 = nn.Conv2d(c, 64, kernel_size=3, stride=(1, 2), padding=1)
        self.conv1_skip = nn.Conv2d(c, 64, kernel_size=1)
        self.pool1 = nn.MaxPool2d(kernel_size=3, stride=(1, 2), padding=1)
        self.fire2 = Fire(64, 16, 64, 64)
        self.fire3 = Fire(128 + extra("fire2"), 16, 64, 64)
        self.pool3 = nn.MaxPool2d(kernel_size=3, stride=(1, 2), padding=1)
        self.fire4 = Fire(128, 32, 128, 128)
        self.fire5 = Fire(256 + extra("fire4"), 32, 128, 128)
        self.pool5 = nn.MaxPool2d(kernel_size=3, stride=(1, 2), padding=1)
        self.fire6 = Fire(256, 48, 192, 192)
        self.fire7 = Fire(384 + extra("fire6"), 48, 192, 192)
        self.fire8 = Fire(384 + extra("fire7"), 64, 256, 256)
        self.fire9 = Fire(512 + extra("fire8"), 64, 256, 256)
        self.fire_deconv10 = FireDeconv(512, 64, 128, 128)
        self.fire_deconv11 = FireDeconv(256, 32, 64, 64)
        self.fire_deconv12 = FireDeconv(128, 16, 32, 32)
        self.fire_deconv13 = FireDeconv(64, 16, 32, 32)
        self.dropout = nn.Dropout(p=dropout)
        self.conv14 = nn.Conv2d(64, num_classes, kernel_size=3, padding=1)
        for conv in (self.conv1, self.conv1_skip):
            _init_conv(conv)
        # A classifier head starts near zero logits (near-uniform class probabilities), so the early loss is
        # that of the class weights alone and the CRF's pairwise term is not swamped from the first step.
        nn.init.normal_(self.conv14.weight, std=0.01)
        nn.init.zeros_(self.conv14.bias)
        self.crf = RecurrentCRF(num_classes, num_iterations=crf_iterations) if crf else None
        self.tail_rows = TAIL_ROWS

    def normalize(self, range_image: Tensor) -> Tensor:
        """``(B, 5, H, W)`` raw -> normalised ``(x - mean) / std`` per channel."""
        mean = self.input_mean.to(range_image.dtype)
        std = self.input_std.to(range_image.dtype)
        return (range_image - mean) / std

    def _fire(self, fire: Fire, x: Tensor, after: str, fuse: FuseCallback | None) -> Tensor:
        if after in self.fusion_channels:
            if fuse is None:
                raise RuntimeError(f"This SqueezeSeg fuses features after {after}; segment() needs a fuse callback")
            return fire.expand(fuse(after, x, fire))
        return fire(x)

    def segment(self, x: Tensor, mask: Tensor, fuse: FuseCallback | None = None) -> Tensor:
        """Run the network on its normalised input.

        Args:
            x: ``(B, in_channels, H, W)`` normalised range image (plus point colours for ``sqseg_rgb``).
            mask: ``(B, H, W)`` bool validity mask (used by the CRF).
            fuse: computes the squeeze pre-activation of the Fire after each layer of ``fusion_channels``.

        Returns:
            ``(B, num_classes, H, W)`` logits.
        """
        # NHWC lets oneDNN pick its faster CPU convolution kernels (docs/models.md, "Latency"); the layout
        # changes no value and no shape.
        x = x.contiguous(memory_format=torch.channels_last)
        c1 = F.relu(self.conv1(x))  # (B, 64, H, W/2)
        f2 = self.fire2(self.pool1(c1))  # (B, 128, H, W/4)
        f3 = self._fire(self.fire3, f2, "fire2", fuse)  # (B, 128, H, W/4)
        f4 = self.fire4(self.pool3(f3))  # (B, 256, H, W/8)
        f5 = self._fire(self.fire5, f4, "fire4", fuse)  # (B, 256, H, W/8)
        f6 = self.fire6(self.pool5(f5))  # (B, 384, H, W/16)
        f7 = self._fire(self.fire7, f6, "fire6", fuse)  # (B, 384, H, W/16)
        f8 = self._fire(self.fire8, f7, "fire7", fuse)  # (B, 512, H, W/16)
        f9 = self._fire(self.fire9, f8, "fire8", fuse)  # (B, 512, H, W/16)
        d10 = self.fire_deconv10(f9) + f5  # (B, 256, H, W/8)
        d11 = self.fire_deconv11(d10) + f3  # (B, 128, H, W/4)
        d12 = self.fire_deconv12(d11) + c1  # (B, 64, H, W/2)
        tail = (self.fire_deconv13, self.conv1_skip, self.conv14)
        if self.tail_rows and not self.dropout.training and strips_apply(x, *tail):
            logits = self._tail_strips(d12, x, self.tail_rows)
        else:
            skip = F.relu(self.conv1_skip(x))  # (B, 64, H, W)
            d13 = self.fire_deconv13(d12) + skip  # (B, 64, H, W)
            logits = self.conv14(self.dropout(d13))  # (B, C, H, W)
        if self.crf is not None:
            logits = self.crf(logits, x[:, :3], mask)
        return logits

    def _tail_strips(self, d12: Tensor, x: Tensor, rows: int) -> Tensor:
        """``conv14(fire_deconv13(d12) + relu(conv1_skip(x)))`` (dropout inactive), ``rows`` output rows at a time
        (:mod:`fuseseg.models.row_strips`): the full-resolution maps (the skip, the expansions, their sum: 64
        channels each) never exist whole. The same values as the whole-map layers."""
        up, height = self.fire_deconv13, int(x.shape[-2])
        strips = []
        for start in range(0, height, rows):
            # conv14 reads d13 rows [lo, hi), which read d12 rows up.input_rows(lo, hi)
            lo, hi, *pad14 = input_rows(self.conv14, start, min(start + rows, height), height)
            needed = up.input_rows(lo, hi, height)
            d13 = up.forward_rows(d12[:, :, needed[0] : needed[1]], needed, lo)
            d13.add_(F.relu(self.conv1_skip(x[:, :, lo:hi])))
            strips.append(conv_rows(self.conv14, (self.conv14.weight, self.conv14.bias), d13, tuple(pad14)))
        return torch.cat(strips, dim=2) if len(strips) > 1 else strips[0]

    def segment_inputs(self, inputs: ModelInputs) -> Tensor:
        """Normalise, append the point colours (``sqseg_rgb``) and run :meth:`segment`."""
        x = self.normalize(inputs.range_image)
        if self.point_colors:
            assert inputs.image is not None and inputs.corr_range_xy is not None  # for the type checker
            assert inputs.corr_image_xy is not None and inputs.corr_mask is not None
            colours = point_colors(
                inputs.image, inputs.corr_range_xy, inputs.corr_image_xy, inputs.corr_mask, tuple(x.shape[-2:])
            )
            x = torch.cat([x, colours], dim=1)
        return self.segment(x, inputs.mask)
