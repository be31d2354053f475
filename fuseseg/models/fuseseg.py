"""FuseSeg: SqueezeSeg fused with warped MobileNetV2 features (``docs/paper.md``, sections "The feature warp"
and "FuseSeg (RGB branch and fusion)").

The RGB branch (:class:`~fuseseg.models.mobilenetv2.MobileNetV2`) runs on the camera image; the outputs of its
layers 7, 14 and 19 (``features[6]``, ``features[13]``, ``features[18]``: 32, 96 and 1280 channels) are warped into
the range view at the resolutions of Fire2, Fire4 and Fire7 (64 x W/4, 64 x W/8, 64 x W/16) and concatenated with
those layers' outputs, so Fire3, Fire5 and Fire8 take 128 + 32, 256 + 96 and 384 + 1280 channels. The warp is one
:class:`fuseseg_geo.SplineWarp` fit per batch (control points by farthest point sampling on the range-image
positions of the correspondences, a polyharmonic spline range frame -> image frame), reused for the three levels.

Convention:
    Positions use :mod:`fuseseg_geo`'s corner convention: ``corr_range_xy = (col + 0.5, row + 0.5)`` in the
    64 x W range frame, ``corr_image_xy`` in the Hi x Wi image frame (``uv + 0.5`` of the raw KITTI projection).
    The warp's target frame is the range frame, its source frame the image frame.

Squeeze before warp (on by default): bilinear sampling is linear per channel and zero outside the image, so the
RGB slice ``W_rgb`` of the consuming Fire's 1x1 squeeze commutes with it:
``squeeze([f_range; warp(f_rgb)]) = W_range f_range + warp(W_rgb f_rgb) + b``. Applying ``W_rgb`` first on the
12 x 39 map samples 64 channels instead of 1280 at Fire7 (and 16 instead of 32, 32 instead of 96 at Fire2, Fire4).
The parameters are the same either way; ``squeeze_before_warp=False`` runs the plain concatenation.

FuseSeg R-RGB (``rgb_input="range_view"``, docs/paper.md "Baselines"): the RGB *image* is warped into the range view
(64 x W, the same fitted spline), then the RGB branch runs on that. Its parameters are FuseSeg's (strides change
none). Stride mapping, :data:`RANGE_VIEW_STRIDES` ``= (1, (1, 2), (1, 2), 2, 2)`` for the five stride-2 layers of
MobileNetV2 (``features[0, 2, 4, 7, 14]``):

- widths: the stem does not stride and the other four halve the width, so ``features[6]``, ``[13]``, ``[18]`` are
  W/4, W/8, W/16 wide, the widths of Fire2, Fire4, Fire7 that they are concatenated with;
- heights: the range view has only 64 rows, so the first three stages keep them all (``features[6]`` is exactly
  64 x W/4), and the last two halve them (``features[13]`` 32 x W/8, ``features[18]`` 16 x W/16, about the row
  counts of FuseSeg's own maps, 24 and 12); these two are bilinearly resized to 64 rows (``align_corners=False``,
  the corner convention) before the concatenation.

Keeping all 64 rows in every stage would cost 6.1 GMAC in the RGB branch; this mapping costs 2.6 GMAC, close to
FuseSeg's MobileNetV2 on the 375 x 1242 image (2.8 GMAC), as the paper's equal runtimes (20 ms each) suggest.

Visibility (beyond the paper): the warped RGB features are zero at the range feature pixels that hold no
correspondence (:meth:`FusionSegmenter.warp_features`); the spline would otherwise extrapolate image features
into range pixels whose points project outside the image. R-RGB masks its warped range-view image the same way.

The RGB branch where it matters (``rgb_crop=True``, beyond the paper; off by default): LiDAR points reach only part
of the image (on KITTI rows ~100-375 of 375: a quarter to a third of the image lies above every beam), and the
features elsewhere are warped into no visible range pixel. With the crop, MobileNetV2 runs on one crop per batch:
the bounding box of the image positions the warp samples at the visible range feature pixels of every fused level
(the spline's level positions, cached for the warp itself), widened by :data:`RGB_CROP_MARGIN` pixels for the
receptive field, its origin aligned to the branch's total stride (32) so that the crop's feature maps are sub-grids
of the full image's. The cropped features are zero-padded back onto the full feature grid before the warp (after
the squeeze, where the maps are small), so the warp and its frame conventions are exactly the uncropped ones; the
only difference is MobileNetV2's zero padding at the crop border. On the bundled KITTI frames 000000 and 000001
(margin 64: rows 32-370 and 32-375 of the images, all columns) it leaves ``features[6]`` unchanged, changes
``features[13]`` by 0.2-0.4 % (mean absolute difference over mean magnitude at the visible pixels, BatchNorm
calibrated to O(1) features) and ``features[18]``, whose receptive field exceeds the image, by 9-11 %; the logits
move by 0.6-0.8 % and the arg-max class of 0.5 % of the visible pixels changes (``tests/models/test_rgb_crop.py``
holds the features to 1 % and 20 %). A tighter ``rgb_crop_margin`` keeps fewer rows but leaves those bounds: 32
(rows 64-) changes ``features[13]`` by 1.6-3.0 % and ``features[18]`` by 17-21 %, 0 (rows 96-) by 7-10 % and
28-32 % (1.5-1.6 % of the arg-max classes). Reading the box needs one host sync (four numbers, at the model's
edge). A batch with nothing visible, or whose positions reach the whole image, runs uncropped; so does the export
graph (its shapes are static: an exported ``rgb_crop=True`` model computes what the uncropped one does).

The switch is off by default. In the miniature (``experiments/rgb_crop.md``: 3 paired seeds at the preset's 250
steps, with a crop tighter than the default: margin 0 on the half-scale image) training with the crop changes the
mean IoU by +1.7 ± 2.7 points (per seed -0.1, +0.4, +4.8) and no class loses beyond seed noise; switching it on at
test time only changes it by -0.01 ± 0.05. It stays off because it buys little and is no longer the paper's model:
at the default margin it keeps 91 % of KITTI's image rows and saves 2-5 % of FuseSeg's CPU latency
(``benchmarks/test_bench_rgb_crop.py``), and its box is a host read that an accelerator waits for in every forward
pass before the RGB branch can be queued (not measured on one).

Warp options beyond the paper (``warp_sampler``, ``warp_occlusion``, ``warp_mode``; defaults the paper's, see
:class:`fuseseg_geo.SplineWarp`): what they need beyond the correspondences (``corr_range`` for ``edge_aware``,
``corr_depth`` and ``focal_px`` for ``drop``) comes with the batch, computed by the data source when it paired the
sweep with the image; :func:`fuseseg.models.fusion.fit_warp` passes it to the warp
(:attr:`FuseSeg.extra_input_keys` names what a model reads).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from os import PathLike
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor

from fuseseg.contract import NUM_CLASSES, PAPER_FUSED_LAYERS, WARP_OPTIONS
from fuseseg.models.fire import Fire
from fuseseg.models.fusion import FusionSegmenter, pool_visibility
from fuseseg.models.mobilenetv2 import _STRIDED_LAYERS, LAYER_CHANNELS, MobileNetV2
from fuseseg.models.registry import register_model
from fuseseg.models.squeezeseg import FUSABLE_LAYERS, SqueezeSeg
from fuseseg_geo import PolyharmonicSpline, SplineWarp

__all__ = ["PAPER_FUSED_LAYERS", "RANGE_VIEW_STRIDES", "RGB_CROP_MARGIN", "FuseSeg"]  # the first: fuseseg.contract's

#: MobileNetV2 strides of FuseSeg R-RGB (see the module docstring).
RANGE_VIEW_STRIDES: tuple[tuple[int, int], ...] = ((1, 1), (1, 2), (1, 2), (2, 2), (2, 2))

#: Image pixels kept around the warp's sampled positions by ``rgb_crop=True`` (see the module docstring): two
#: feature pixels of ``features[18]``, enough that the crop's zero padding hardly reaches the sampled features.
RGB_CROP_MARGIN = 64


@register_model("fuseseg")
@register_model("fuseseg_rrgb", rgb_input="range_view")
class FuseSeg(FusionSegmenter):
    """FuseSeg (Krispel et al., WACV 2020) and its R-RGB baseline.

    Args:
        num_classes: number of classes (paper: 4).
        num_control_points: control points of the spline warp (paper: 48 is the paper's choice).
        order: order of the polyharmonic spline (paper: first order).
        regularization: smoothing of the spline fit (0: exact interpolation at the control points).
        fused_layers: the range-branch layers after which RGB features are concatenated, either names of the
            paper's layers (``"fire2"``, ``"fire4"``, ``"fire7"``, taking ``features[6]``, ``[13]``, ``[18]``) or a
            mapping from a layer of :data:`~fuseseg.models.squeezeseg.FUSABLE_LAYERS` to a ``features`` index.
        rgb_weights: path to a torchvision ``mobilenet_v2`` ImageNet state dict for the RGB branch (``None``:
            random initialisation, with a warning).
        squeeze_before_warp: apply the RGB slice of the consuming squeeze before the warp (same result, faster).
        rgb_input: ``"image"`` (FuseSeg) or ``"range_view"`` (FuseSeg R-RGB).
        crf: apply the recurrent CRF.
        crf_iterations: mean-field iterations (paper: 3).
        dropout: drop probability before conv14 (paper: keep 0.5).
        warp_sampler: control points of the warp: ``"fps"`` (the paper) or ``"edge_aware"`` (on both sides of
            range discontinuities; the batch's ``corr_range`` gives the range).
        warp_occlusion: ``"keep"`` (the paper) or ``"drop"`` (correspondences hidden from the camera take no part
            in the fit; the batch's ``corr_depth`` and ``focal_px`` say which).
        warp_mode: ``"spline"`` (the paper) or ``"hybrid"`` (the correspondences' exact positions where they are
            dense, the spline elsewhere; not exportable, see :mod:`fuseseg.models.export`).
        rgb_crop: run the RGB branch only on the image crop the warp reads (module docstring; off by default, the
            paper runs it on the whole image). Only for ``rgb_input="image"``.
        rgb_crop_margin: image pixels kept around the sampled positions by ``rgb_crop`` (default
            :data:`RGB_CROP_MARGIN`).

    Shape:
        - range_image: ``(B, 5, 64, W)`` raw x, y, z, range, intensity, ``W`` a multiple of 16
        - mask: ``(B, 64, W)`` bool
        - image: ``(B, 3, Hi, Wi)`` RGB in [0, 1], ``Hi, Wi >= 32`` for ``rgb_input="image"``
        - corr_range_xy, corr_image_xy: ``(B, M, 2)``; corr_mask: ``(B, M)`` bool (padding false)
        - corr_range ``(B, M)`` (keyword, only for ``warp_sampler="edge_aware"``); corr_depth ``(B, M)`` and
          focal_px ``(B,)`` (keywords, only for ``warp_occlusion="drop"``)
        - Output: ``(B, num_classes, 64, W)`` logits

    Example:
        >>> import warnings
        >>> with warnings.catch_warnings():
        ...     warnings.simplefilter("ignore")
        ...     model = FuseSeg(num_control_points=4).eval()
        >>> xy = torch.rand(1, 50, 2) * torch.tensor([64.0, 64.0])
        >>> model(torch.rand(1, 5, 64, 64), None, torch.rand(1, 3, 64, 64), xy, xy).shape
        torch.Size([1, 4, 64, 64])
    """

    def __init__(
        self,
        num_classes: int = NUM_CLASSES,
        *,
        num_control_points: int = 48,
        order: int = 1,
        regularization: float = 0.0,
        fused_layers: Sequence[str] | Mapping[str, int] = tuple(PAPER_FUSED_LAYERS),
        rgb_weights: str | PathLike[str] | None = None,
        squeeze_before_warp: bool = True,
        rgb_input: Literal["image", "range_view"] = "image",
        crf: bool = True,
        crf_iterations: int = 3,
        dropout: float = 0.5,
        warp_sampler: Literal["fps", "edge_aware"] = "fps",
        warp_occlusion: Literal["keep", "drop"] = "keep",
        warp_mode: Literal["spline", "hybrid"] = "spline",
        rgb_crop: bool = False,
        rgb_crop_margin: int = RGB_CROP_MARGIN,
    ) -> None:
        super().__init__()
        given = {"warp_sampler": warp_sampler, "warp_occlusion": warp_occlusion, "warp_mode": warp_mode}
        for name, allowed in WARP_OPTIONS.items():
            value = given[name]
            if value not in allowed:
                raise ValueError(f"{name} must be one of {', '.join(map(repr, allowed))}. Got {value!r}")
        if isinstance(fused_layers, Mapping):
            fusion = {str(k): int(v) for k, v in fused_layers.items()}
        else:
            unknown = [name for name in fused_layers if name not in PAPER_FUSED_LAYERS]
            if unknown:
                raise ValueError(
                    f"fused_layers {unknown} have no default RGB layer: use names among {sorted(PAPER_FUSED_LAYERS)} "
                    f"or a mapping such as {{'fire6': 13}}"
                )
            fusion = {name: PAPER_FUSED_LAYERS[name] for name in fused_layers}
        if not fusion:
            raise ValueError("fused_layers is empty: FuseSeg fuses at least one layer (use SqueezeSeg for none)")
        bad = [k for k in fusion if k not in FUSABLE_LAYERS]
        if bad:
            raise ValueError(f"Cannot fuse after {bad}: expected layers among {sorted(FUSABLE_LAYERS)}")
        if any(not 0 <= i < len(LAYER_CHANNELS) for i in fusion.values()):
            raise ValueError(f"MobileNetV2 features indices must lie in 0..{len(LAYER_CHANNELS) - 1}. Got {fusion}")
        if rgb_input not in ("image", "range_view"):
            raise ValueError(f"rgb_input must be 'image' or 'range_view'. Got {rgb_input!r}")
        if not isinstance(rgb_crop, bool):
            raise TypeError(f"rgb_crop must be a bool, got {rgb_crop!r}")
        if rgb_crop and rgb_input != "image":
            raise ValueError("rgb_crop=True crops the camera image: it needs rgb_input='image' (R-RGB has no crop)")
        if isinstance(rgb_crop_margin, bool) or not isinstance(rgb_crop_margin, int) or rgb_crop_margin < 0:
            raise ValueError(f"rgb_crop_margin must be an int >= 0 (image pixels), got {rgb_crop_margin!r}")
        self.rgb_crop = rgb_crop
        self.rgb_crop_margin = rgb_crop_margin
        self.num_classes = num_classes
        self.fused_layers = fusion
        self.rgb_input = rgb_input
        self.squeeze_before_warp = squeeze_before_warp
        self.range_branch = SqueezeSeg(
            num_classes,
            crf=crf,
            crf_iterations=crf_iterations,
            dropout=dropout,
            fusion_channels={k: LAYER_CHANNELS[i] for k, i in fusion.items()},
        )
        self._rgb_layers = tuple(sorted(set(fusion.values())))
        self.rgb_branch = MobileNetV2(
            weights=rgb_weights,
            return_layers=self._rgb_layers,
            include_classifier=False,
            strides=(2, 2, 2, 2, 2) if rgb_input == "image" else RANGE_VIEW_STRIDES,
        )
        self.warp = SplineWarp(
            num_control_points=num_control_points,
            order=order,
            regularization=regularization,
            sampler=warp_sampler,
            occlusion=warp_occlusion,
            mode=warp_mode,
        )

    @property
    def min_image_size(self) -> int:  # type: ignore[override]
        """The smallest image side the RGB branch takes (it halves the image five times; R-RGB: the range view)."""
        return max(self.rgb_branch.total_stride) if self.rgb_input == "image" else 1

    def rgb_crop_box(
        self, field: PolyharmonicSpline, range_size: tuple[int, int], image_size: tuple[int, int]
    ) -> tuple[int, int, int, int] | None:
        """``(top, left, bottom, right)`` of the image crop the RGB branch runs on, or ``None`` for the whole image.

        The box spans the image positions the warp samples at the visible range feature pixels of every fused level
        (the batch's visibility, see :meth:`run_fitted`), widened by ``rgb_crop_margin``, with its origin and
        size multiples of the branch's total stride (clipped to the image). ``None`` when ``rgb_crop`` is off, no
        visibility is known, nothing is visible, the box is the whole image, in an export graph (static shapes:
        :class:`~fuseseg.models.export.FusionGraph`) or while compiling.
        """
        visible = self._visible
        if not self.rgb_crop or visible is None or self._static_shapes or torch.compiler.is_compiling():
            return None
        lows, highs = [], []
        for layer in self.fused_layers:
            level = (range_size[0], range_size[1] // FUSABLE_LAYERS[layer][1])
            positions = field.level_positions(level, range_size).detach()  # (B, h w, 2), the warp's own (cached)
            seen = pool_visibility(visible, level).flatten(1)[..., None] & torch.isfinite(positions)
            lows.append(torch.where(seen, positions, torch.inf).amin((0, 1)))
            highs.append(torch.where(seen, positions, -torch.inf).amax((0, 1)))
        # The one host read (four numbers): slicing the image needs integers.
        x0, y0, x1, y1 = torch.cat([torch.stack(lows).amin(0), torch.stack(highs).amax(0)]).tolist()
        if not all(math.isfinite(v) for v in (x0, y0, x1, y1)):
            return None  # nothing visible: the warped features are zero anyway
        stride, margin = max(self.rgb_branch.total_stride), self.rgb_crop_margin
        height, width = image_size

        def span(low: float, high: float, size: int) -> tuple[int, int]:
            start = max(0, math.floor((low - margin) / stride) * stride)
            start = min(start, max(0, (size - stride) // stride * stride))
            stop = start + math.ceil(max(high + margin - start, stride) / stride) * stride
            return start, min(size, stop)

        (top, bottom), (left, right) = span(y0, y1, height), span(x0, x1, width)
        if (top, left, bottom, right) == (0, 0, height, width):
            return None
        return top, left, bottom, right

    def _uncrop(
        self, features: Tensor, layer: int, box: tuple[int, int, int, int] | None, image_size: tuple[int, int]
    ) -> Tensor:
        """``features`` of the crop ``box`` zero-padded onto the grid of the whole image's ``features[layer]``."""
        if box is None:
            return features
        strides = [s for i, s in zip(_STRIDED_LAYERS, self.rgb_branch.strides) if i <= layer]
        full, offset = list(image_size), [box[0], box[1]]
        for sh, sw in strides:  # each stride-2 layer maps a size n to ceil(n / 2); the origin is stride-aligned
            full = [-(-full[0] // sh), -(-full[1] // sw)]
            offset = [offset[0] // sh, offset[1] // sw]
        h, w = int(features.shape[-2]), int(features.shape[-1])
        return F.pad(features, (offset[1], full[1] - w - offset[1], offset[0], full[0] - h - offset[0]))

    def _rgb_features(self, image: Tensor, field: PolyharmonicSpline, range_size: tuple[int, int]) -> list[Tensor]:
        if self.rgb_input == "range_view":
            # R-RGB: the image itself is warped into the full-resolution range view, then the branch runs there.
            # warp_features zeroes the range pixels no correspondence falls in (the camera does not see them), so
            # the branch sees black there rather than colours the spline extrapolates; its features are not
            # masked again: near the edge of the field of view they legitimately mix visible neighbours in.
            image = self.warp_features(
                image,
                field,
                target_size=range_size,
                target_frame_size=range_size,
                source_frame_size=tuple(image.shape[-2:]),
            )
        return self.rgb_branch(image)

    def forward_fitted(self, range_image: Tensor, mask: Tensor, image: Tensor, field: PolyharmonicSpline) -> Tensor:
        """The network with the warp already fitted (the part that exports: see :mod:`fuseseg.models.export`).

        Args:
            range_image: ``(B, 5, 64, W)`` raw.
            mask: ``(B, 64, W)`` bool.
            image: ``(B, 3, Hi, Wi)`` RGB in [0, 1].
            field: the spline of :meth:`fit` for this batch.

        Returns:
            ``(B, num_classes, 64, W)`` logits.
        """
        range_size = (int(range_image.shape[-2]), int(range_image.shape[-1]))
        image_size = (int(image.shape[-2]), int(image.shape[-1]))
        box = None
        if image.ndim == 5:  # a camera rig (B, K, 3, H, W): the RGB branch sees every camera, warp_features merges
            image = image.flatten(0, 1)
        elif self.rgb_input == "image":
            box = self.rgb_crop_box(field, range_size, image_size)
        if box is not None:
            image = image[..., box[0] : box[2], box[1] : box[3]]
        feats = dict(zip(self._rgb_layers, self._rgb_features(image, field, range_size)))

        def fuse(layer: str, x: Tensor, fire: Fire) -> Tensor:
            index = self.fused_layers[layer]
            rgb = feats[index]  # (B, C_rgb, h, w), of the crop when there is one
            size = (int(x.shape[-2]), int(x.shape[-1]))
            c_range = x.shape[1]
            sizes = {"target_size": size, "target_frame_size": range_size, "source_frame_size": image_size}
            if self.rgb_input == "range_view":
                if tuple(rgb.shape[-2:]) != size:  # features[13] and [18] have half and a quarter of the rows
                    rgb = F.interpolate(rgb, size=size, mode="bilinear", align_corners=False)
                return fire.squeeze(torch.cat([x, rgb], dim=1))
            if self.squeeze_before_warp:
                weight = fire.squeeze.weight  # (S, c_range + C_rgb, 1, 1)
                small = F.conv2d(rgb, weight[:, c_range:])  # no bias: it is added once, after the warp
                small = self._uncrop(small, index, box, image_size)  # padded after the squeeze: fewer channels
                warped = self.warp_features(small, field, **sizes)  # (B, S, 64, W')
                return F.conv2d(x, weight[:, :c_range], fire.squeeze.bias) + warped
            warped = self.warp_features(self._uncrop(rgb, index, box, image_size), field, **sizes)
            return fire.squeeze(torch.cat([x, warped], dim=1))

        return self.range_branch.segment(self.range_branch.normalize(range_image), mask, fuse)
