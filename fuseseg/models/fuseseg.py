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

Warp options beyond the paper (``warp_sampler``, ``warp_occlusion``, ``warp_mode``; defaults the paper's, see
:class:`fuseseg_geo.SplineWarp`): what they need, :meth:`FuseSeg.fit` derives from the model's inputs. Each
correspondence's range-frame position ``corr_range_xy`` lies in range pixel ``(floor(y), floor(x))``, whose channels
hold its point (:func:`correspondence_channels`): ``warp_sampler="edge_aware"`` takes the LiDAR range there
(channel 3, :func:`correspondence_range`), ``warp_occlusion="drop"`` the camera depth, the third row of the sample's
``calibration`` ``P`` applied to ``[x, y, z, 1]`` (:func:`correspondence_depth`, the depth
:meth:`fuseseg_geo.LidarCameraCalibration.correspondences` computes). The calibration is not one of the six
forward tensors of the model contract: pass it as ``calibration=`` (or in the batch mapping); the application
does so for the models whose :attr:`FuseSeg.needs_calibration` is true.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from os import PathLike
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fuseseg.models._checks import check_inputs, unpack_batch
from fuseseg.models.fire import Fire
from fuseseg.models.mobilenetv2 import LAYER_CHANNELS, MobileNetV2
from fuseseg.models.squeezeseg import FUSABLE_LAYERS, SqueezeSeg
from fuseseg_geo import OCCLUSION_REFERENCE_FOCAL_PX, PolyharmonicSpline, SplineWarp

__all__ = [
    "PAPER_FUSED_LAYERS",
    "RANGE_VIEW_STRIDES",
    "WARP_MODES",
    "WARP_OCCLUSIONS",
    "WARP_SAMPLERS",
    "FuseSeg",
    "correspondence_channels",
    "correspondence_depth",
    "correspondence_range",
    "projection_focal_px",
]

#: The paper's fusion: range-branch layer -> MobileNetV2 ``features`` index whose output is concatenated after it.
PAPER_FUSED_LAYERS: dict[str, int] = {"fire2": 6, "fire4": 13, "fire7": 18}
#: MobileNetV2 strides of FuseSeg R-RGB (see the module docstring).
RANGE_VIEW_STRIDES: tuple[tuple[int, int], ...] = ((1, 1), (1, 2), (1, 2), (2, 2), (2, 2))
#: Values of the warp options, the paper's first (:class:`fuseseg_geo.SplineWarp`'s ``sampler``, ``occlusion``,
#: ``mode``).
WARP_SAMPLERS: tuple[str, ...] = ("fps", "edge_aware")
WARP_OCCLUSIONS: tuple[str, ...] = ("keep", "drop")
WARP_MODES: tuple[str, ...] = ("spline", "hybrid")
#: Channel of the LiDAR range in the range image (x, y, z, range, intensity).
RANGE_CHANNEL = 3


def correspondence_channels(range_image: Tensor, corr_range_xy: Tensor) -> Tensor:
    """The range image's channels at each correspondence's range pixel ``(floor(y), floor(x))``.

    Args:
        range_image: ``(B, C, H, W)``.
        corr_range_xy: ``(B, M, 2)`` range-frame positions (corner convention); positions outside the frame
            (e.g. padding) are clamped to its border pixels, non-finite ones read pixel ``(0, 0)``.

    Returns:
        ``(B, C, M)``.
    """
    if range_image.ndim != 4:
        raise ValueError(f"Invalid shape for range_image, expected BxCxHxW. Got {tuple(range_image.shape)}")
    if corr_range_xy.ndim != 3 or corr_range_xy.shape[-1] != 2:
        raise ValueError(f"Invalid shape for corr_range_xy, expected BxMx2. Got {tuple(corr_range_xy.shape)}")
    if corr_range_xy.shape[0] != range_image.shape[0]:
        raise ValueError(f"corr_range_xy holds {corr_range_xy.shape[0]} samples but range_image {range_image.shape[0]}")
    batch, channels, height, width = range_image.shape
    xy = torch.nan_to_num(corr_range_xy.detach(), nan=0.0, posinf=0.0, neginf=0.0)
    cols = xy[..., 0].clamp(0, width - 1).floor().long()
    rows = xy[..., 1].clamp(0, height - 1).floor().long()
    flat = (rows * width + cols)[:, None, :].expand(-1, channels, -1)
    return torch.gather(range_image.reshape(batch, channels, height * width), 2, flat)


def correspondence_range(range_image: Tensor, corr_range_xy: Tensor) -> Tensor:
    """``(B, M)`` LiDAR range of each correspondence: the range channel at its range pixel (contiguous)."""
    if range_image.ndim == 4 and range_image.shape[1] <= RANGE_CHANNEL:
        raise ValueError(
            f"range_image must hold the raw channels (x, y, z, range, intensity), got {range_image.shape[1]}"
        )
    return correspondence_channels(range_image, corr_range_xy)[:, RANGE_CHANNEL].contiguous()


def correspondence_depth(range_image: Tensor, corr_range_xy: Tensor, calibration: Tensor) -> Tensor:
    """``(B, M)`` camera depth of each correspondence's point: ``P[2] @ [x, y, z, 1]``.

    Args:
        range_image: ``(B, 5, H, W)`` raw x, y, z, range, intensity.
        corr_range_xy: ``(B, M, 2)`` range-frame positions.
        calibration: ``(B, 3, 4)`` LiDAR -> image projection of each sample (the batch's ``calibration``); its
            image scaling and flips leave the third row, the depth, as it is.

    Returns:
        the depth in ``range_image``'s dtype, computed in float64 as
        :meth:`fuseseg_geo.LidarCameraCalibration.project` does.
    """
    batch = range_image.shape[0]
    if not isinstance(calibration, Tensor):
        raise TypeError(f"calibration must be a torch.Tensor, got {type(calibration).__name__}")
    if tuple(calibration.shape) != (batch, 3, 4):
        raise ValueError(
            f"Invalid shape for calibration, expected {batch}x3x4 (the LiDAR -> image projection of each sample). "
            f"Got {tuple(calibration.shape)}"
        )
    if not calibration.is_floating_point():
        raise TypeError(f"calibration must be a floating point tensor, got dtype {calibration.dtype}")
    if calibration.device != range_image.device:
        raise ValueError(f"calibration is on {calibration.device}, expected {range_image.device} (that of range_image)")
    xyz = correspondence_channels(range_image[:, :3], corr_range_xy).to(torch.float64)  # (B, 3, M)
    row = calibration[:, 2].to(torch.float64)  # (B, 4)
    depth = (xyz * row[:, :3, None]).sum(1) + row[:, 3:]
    return depth.to(range_image.dtype)


def projection_focal_px(calibration: Tensor) -> Tensor:
    """``(B,)`` horizontal focal length in pixels of each ``(B, 3, 4)`` LiDAR -> image projection ``K [R | t]``.

    ``P``'s first row is ``fx r1 + cx r3`` and its third ``r3`` (``K``'s last row is ``0 0 1``), so ``fx`` is the
    length of the first row's part orthogonal to the third.
    """
    rows = calibration[:, :, :3].to(torch.float64)
    r3 = rows[:, 2] / rows[:, 2].norm(dim=-1, keepdim=True)
    first = rows[:, 0] - (rows[:, 0] * r3).sum(-1, keepdim=True) * r3
    return first.norm(dim=-1).to(calibration.dtype)


class FuseSeg(nn.Module):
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
            range discontinuities; :meth:`fit` takes the range from ``range_image``).
        warp_occlusion: ``"keep"`` (the paper) or ``"drop"`` (correspondences hidden from the camera take no part
            in the fit; :meth:`fit` needs ``range_image`` and ``calibration`` for their camera depth).
        warp_mode: ``"spline"`` (the paper) or ``"hybrid"`` (the correspondences' exact positions where they are
            dense, the spline elsewhere; not exportable, see :mod:`fuseseg.models.export`).

    Shape:
        - range_image: ``(B, 5, 64, W)`` raw x, y, z, range, intensity, ``W`` a multiple of 16
        - mask: ``(B, 64, W)`` bool
        - image: ``(B, 3, Hi, Wi)`` RGB in [0, 1], ``Hi, Wi >= 32`` for ``rgb_input="image"``
        - corr_range_xy, corr_image_xy: ``(B, M, 2)``; corr_mask: ``(B, M)`` bool (padding false)
        - calibration (keyword, only for ``warp_occlusion="drop"``): ``(B, 3, 4)``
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
        num_classes: int = 4,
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
        for name, value, allowed in (
            ("warp_sampler", warp_sampler, WARP_SAMPLERS),
            ("warp_occlusion", warp_occlusion, WARP_OCCLUSIONS),
            ("warp_mode", warp_mode, WARP_MODES),
        ):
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
        self.num_control_points = num_control_points
        self.order = order

    @property
    def needs_calibration(self) -> bool:
        """Whether :meth:`fit` needs the batch's ``calibration`` (``warp_occlusion="drop"``: the camera depth)."""
        return self.warp.occlusion == "drop"

    @property
    def needs_range_image(self) -> bool:
        """Whether :meth:`fit` needs ``range_image`` (the range or the points of the correspondences)."""
        return self.warp.sampler == "edge_aware" or self.warp.occlusion == "drop"

    def fit(
        self,
        corr_range_xy: Tensor,
        corr_image_xy: Tensor,
        corr_mask: Tensor | None = None,
        *,
        range_image: Tensor | None = None,
        calibration: Tensor | None = None,
    ) -> PolyharmonicSpline:
        """Fit the warp range frame -> image frame once for the batch (docs/paper.md "The feature warp").

        Args:
            corr_range_xy: ``(B, M, 2)`` range-frame positions (target).
            corr_image_xy: ``(B, M, 2)`` image-frame positions (source).
            corr_mask: ``(B, M)`` bool.
            range_image: ``(B, 5, 64, W)`` raw; needed by ``warp_sampler="edge_aware"`` (the range of each
                correspondence) and ``warp_occlusion="drop"`` (its point), ignored otherwise.
            calibration: ``(B, 3, 4)`` LiDAR -> image projection of each sample (the batch's ``calibration``);
                needed by ``warp_occlusion="drop"`` (the camera depth of each correspondence), ignored otherwise.

        Returns:
            The fitted spline (a :class:`fuseseg_geo.hybrid.HybridField` with ``warp_mode="hybrid"``); pass it as
            ``field=`` to :meth:`forward` or to :meth:`forward_fitted`.

        Raises:
            ValueError: an option's input is missing, naming it and the option.
        """
        if corr_range_xy.shape[1] == 0:
            # A batch without any correspondence (e.g. SqueezeSeg .npy frames, which carry no camera): one masked
            # dummy entry gives SplineWarp's documented "no usable control point" field, i.e. zero RGB features
            # (its farthest point sampling cannot gather from an empty set).
            batch = corr_range_xy.shape[0]
            corr_range_xy = corr_range_xy.new_zeros(batch, 1, 2)
            corr_image_xy = corr_image_xy.new_zeros(batch, 1, 2)
            corr_mask = torch.zeros(batch, 1, dtype=torch.bool, device=corr_range_xy.device)
        if not self.needs_range_image:  # the paper's configuration: the correspondences alone
            return self.warp.fit(corr_range_xy, corr_image_xy, corr_mask)
        options = f"warp_sampler={self.warp.sampler!r}, warp_occlusion={self.warp.occlusion!r}"
        if range_image is None:
            raise ValueError(
                f"FuseSeg.fit with {options} needs range_image (B, 5, H, W): the range and the point of each "
                "correspondence are read at its range pixel"
            )
        height, width = range_image.shape[-2:]
        in_use = corr_range_xy if corr_mask is None else corr_range_xy[corr_mask]
        cells = in_use.detach().floor()
        if bool(((cells < 0) | (cells >= cells.new_tensor([width, height]))).any()):
            raise ValueError(
                f"corr_range_xy holds valid positions outside range_image's {height} x {width} pixels (a range "
                "image of another size than the correspondences were made for?)"
            )
        target_range = depth = None
        pixel_scale: Tensor | float = 1.0
        if self.warp.sampler == "edge_aware":
            target_range = correspondence_range(range_image, corr_range_xy).to(corr_range_xy.dtype)
        if self.warp.occlusion == "drop":
            if calibration is None:
                raise ValueError(
                    "warp_occlusion='drop' needs the camera depth of each correspondence: pass calibration, the "
                    "(B, 3, 4) LiDAR -> image projection of each sample (the batch's 'calibration' entry), to "
                    "FuseSeg.fit / forward"
                )
            depth = correspondence_depth(range_image, corr_range_xy, calibration).to(corr_range_xy.dtype)
            # The occlusion windows are angles (pixels of KITTI's full-size camera): a scaled image scales them.
            focal = projection_focal_px(calibration)
            # A sample without correspondences needs no camera (SqueezeSeg .npy frames carry an all-zero one).
            has_points = corr_mask.any(1) if corr_mask is not None else torch.ones_like(focal, dtype=torch.bool)
            usable = torch.isfinite(focal) & (focal > 0)
            if not bool((usable | ~has_points).all()):
                raise ValueError(
                    f"calibration must be projections K [R | t] with a focal length > 0, got fx = {focal.tolist()}"
                )
            pixel_scale = torch.where(usable, focal / OCCLUSION_REFERENCE_FOCAL_PX, 1.0)
        return self.warp.fit(
            corr_range_xy, corr_image_xy, corr_mask, depth=depth, target_range=target_range, pixel_scale=pixel_scale
        )

    def _rgb_features(self, image: Tensor, field: PolyharmonicSpline, range_size: tuple[int, int]) -> list[Tensor]:
        if self.rgb_input == "range_view":
            # R-RGB: the image itself is warped into the full-resolution range view, then the branch runs there.
            image = self.warp(image, field, range_size, range_size, tuple(image.shape[-2:]))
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
        feats = dict(zip(self._rgb_layers, self._rgb_features(image, field, range_size)))

        def fuse(layer: str, x: Tensor, fire: Fire) -> Tensor:
            rgb = feats[self.fused_layers[layer]]  # (B, C_rgb, h, w)
            size = (int(x.shape[-2]), int(x.shape[-1]))
            c_range = x.shape[1]
            if self.rgb_input == "range_view":
                if tuple(rgb.shape[-2:]) != size:  # features[13] and [18] have half and a quarter of the rows
                    rgb = F.interpolate(rgb, size=size, mode="bilinear", align_corners=False)
                return fire.squeeze(torch.cat([x, rgb], dim=1))
            if self.squeeze_before_warp:
                weight = fire.squeeze.weight  # (S, c_range + C_rgb, 1, 1)
                small = F.conv2d(rgb, weight[:, c_range:])  # no bias: it is added once, after the warp
                warped = self.warp(small, field, size, range_size, image_size)  # (B, S, 64, W')
                return F.conv2d(x, weight[:, :c_range], fire.squeeze.bias) + warped
            warped = self.warp(rgb, field, size, range_size, image_size)  # (B, C_rgb, 64, W')
            return fire.squeeze(torch.cat([x, warped], dim=1))

        return self.range_branch.segment(self.range_branch.normalize(range_image), mask, fuse)

    def forward(
        self,
        range_image: Tensor | Mapping[str, Tensor],
        mask: Tensor | None = None,
        image: Tensor | None = None,
        corr_range_xy: Tensor | None = None,
        corr_image_xy: Tensor | None = None,
        corr_mask: Tensor | None = None,
        *,
        field: PolyharmonicSpline | None = None,
        calibration: Tensor | None = None,
    ) -> Tensor:
        """Segment a range image with the RGB image fused in.

        Args:
            range_image: ``(B, 5, 64, W)`` raw x, y, z, range, intensity, or a batch mapping holding the arguments.
            mask: ``(B, 64, W)`` bool validity mask (``None``: all valid).
            image: ``(B, 3, Hi, Wi)`` RGB in [0, 1].
            corr_range_xy: ``(B, M, 2)`` range-frame positions of the correspondences.
            corr_image_xy: ``(B, M, 2)`` image-frame positions.
            corr_mask: ``(B, M)`` bool (``None``: all valid).
            field: a spline fitted beforehand by :meth:`fit` (then the correspondences are not needed).
            calibration: ``(B, 3, 4)`` LiDAR -> image projection, for ``warp_occlusion="drop"`` (see :meth:`fit`);
                a batch mapping's ``calibration`` entry is used when this is not given.

        Returns:
            ``(B, num_classes, 64, W)`` logits.
        """
        if isinstance(range_image, Mapping) and calibration is None:
            calibration = range_image.get("calibration")
        args = unpack_batch(range_image, mask, image, corr_range_xy, corr_image_xy, corr_mask)
        sh, sw = self.rgb_branch.total_stride if self.rgb_input == "image" else (1, 1)
        inp = check_inputs(
            *args,
            needs_image=True,
            needs_correspondences=field is None,
            min_image_size=max(sh, sw),
        )
        assert inp.image is not None  # for the type checker: needs_image guarantees it
        if field is None:
            assert inp.corr_range_xy is not None and inp.corr_image_xy is not None
            field = self.fit(
                inp.corr_range_xy,
                inp.corr_image_xy,
                inp.corr_mask,
                range_image=inp.range_image,
                calibration=calibration,
            )
        elif not isinstance(field, PolyharmonicSpline):
            raise TypeError(
                f"field must be a fuseseg_geo.PolyharmonicSpline (from FuseSeg.fit), got {type(field).__name__}"
            )
        return self.forward_fitted(inp.range_image, inp.mask, inp.image, field)
