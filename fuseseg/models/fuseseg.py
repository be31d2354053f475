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

Warp options beyond the paper (``warp_sampler``, ``warp_occlusion``, ``warp_mode``; defaults the paper's, see
:class:`fuseseg_geo.SplineWarp`): what they need beyond the correspondences (``corr_range`` for ``edge_aware``,
``corr_depth`` and ``focal_px`` for ``drop``) comes with the batch, computed by the data source when it paired the
sweep with the image; :func:`fuseseg.models.fusion.fit_warp` passes it to the warp
(:attr:`FuseSeg.extra_input_keys` names what a model reads).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from os import PathLike
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor

from fuseseg.contract import NUM_CLASSES, PAPER_FUSED_LAYERS, WARP_OPTIONS
from fuseseg.models.fire import Fire
from fuseseg.models.fusion import FusionSegmenter
from fuseseg.models.mobilenetv2 import LAYER_CHANNELS, MobileNetV2
from fuseseg.models.registry import register_model
from fuseseg.models.squeezeseg import FUSABLE_LAYERS, SqueezeSeg
from fuseseg_geo import PolyharmonicSpline, SplineWarp

__all__ = ["PAPER_FUSED_LAYERS", "RANGE_VIEW_STRIDES", "FuseSeg"]  # the first: fuseseg.contract's

#: MobileNetV2 strides of FuseSeg R-RGB (see the module docstring).
RANGE_VIEW_STRIDES: tuple[tuple[int, int], ...] = ((1, 1), (1, 2), (1, 2), (2, 2), (2, 2))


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
        if image.ndim == 5:  # a camera rig (B, K, 3, H, W): the RGB branch sees every camera, warp_features merges
            image = image.flatten(0, 1)
        feats = dict(zip(self._rgb_layers, self._rgb_features(image, field, range_size)))

        def fuse(layer: str, x: Tensor, fire: Fire) -> Tensor:
            rgb = feats[self.fused_layers[layer]]  # (B, C_rgb, h, w)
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
                warped = self.warp_features(small, field, **sizes)  # (B, S, 64, W')
                return F.conv2d(x, weight[:, :c_range], fire.squeeze.bias) + warped
            warped = self.warp_features(rgb, field, **sizes)  # (B, C_rgb, 64, W')
            return fire.squeeze(torch.cat([x, warped], dim=1))

        return self.range_branch.segment(self.range_branch.normalize(range_image), mask, fuse)
