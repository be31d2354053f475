"""SplineWarp: sample feature maps of one sensor's frame at the positions a fitted spline gives another's.

Convention: frames and feature maps as :mod:`fuseseg_geo.frames` defines them (corner convention, a feature map
covers its whole frame); the sampling is :func:`fuseseg_geo.warp_image_polyharmonic`'s.

FuseSeg (docs/paper.md "The feature warp"): the target frame is the range image, the source the camera image; the spline
maps range-frame positions to image positions and is fitted once per batch on farthest-point-sampled control
points, then serves every fused layer. The same module warps range features into the image (swap the roles).

Beyond the paper (all off by default, so the defaults reproduce it):

- ``occlusion="drop"``: correspondences whose LiDAR point the camera cannot see (:mod:`fuseseg_geo.occlusion`)
  take no part in the fit; needs the camera ``depth`` of each correspondence.
- ``sampler="edge_aware"``: control points on both sides of depth discontinuities
  (:mod:`fuseseg_geo.edge_sampling`); needs the LiDAR range ``target_range`` of each correspondence.
- ``mode="hybrid"``: the exact positions of the correspondences wherever they are dense, the spline elsewhere
  (:mod:`fuseseg_geo.hybrid`); ``fit`` returns a :class:`~fuseseg_geo.hybrid.HybridField`, a
  :class:`~fuseseg_geo.spline.PolyharmonicSpline` whose positions are the hybrid's.

The warp's output is extrapolated where no correspondence exists (a range pixel whose point projects outside the
image still gets features from the spline at the edge of the field of view): :meth:`SplineWarp.visibility` says
where the correspondences are, so that a model can zero the features elsewhere.

``fit`` and ``forward`` compile with ``torch.compile(fullgraph=True)`` and a dynamic correspondence count (one graph
for any ``M``; value checks are skipped while tracing, :mod:`fuseseg_geo._checks`). In a compiled graph farthest
point sampling and ``grid_sample`` are opaque custom ops (``fuseseg_geo::farthest_point_sampling``,
``fuseseg_geo::grid_sample_bilinear_border``) that call the eager kernels: the CPU FPS runs in numpy, and
inductor's CPU decomposition of ``grid_sample`` is several times slower on wide feature maps. So is the occlusion
test of ``occlusion="drop"`` (``fuseseg_geo::spline_warp_occluded``): its z-buffer is sized by the data.

Measured on the bundled KITTI frames by cross-validation in ``experiments/warp_cross_validation.md``.
"""

from __future__ import annotations

import warnings
from typing import Literal

import torch
from torch import Tensor, nn

from fuseseg_geo._checks import (
    check_finite,
    check_floating,
    check_mask,
    check_same_device,
    check_shape,
    check_size,
    opaque_ops,
)
from fuseseg_geo.edge_sampling import _edge_aware_sampling, edge_aware_sampling
from fuseseg_geo.frames import visibility_mask
from fuseseg_geo.functional import _warp_image
from fuseseg_geo.hybrid import HybridField
from fuseseg_geo.occlusion import DEFAULT_OCCLUSION_RADIUS_PX, camera_occlusion_mask, occlusion_radius
from fuseseg_geo.sampling import _checked_farthest_point_sampling, farthest_point_sampling
from fuseseg_geo.spline import PolyharmonicSpline

Sampler = Literal["fps", "edge_aware"]
Occlusion = Literal["keep", "drop"]
Mode = Literal["spline", "hybrid"]

__all__ = ["SplineWarp"]


@torch.library.custom_op("fuseseg_geo::farthest_point_sampling", mutates_args=())
def _fps_op(points: Tensor, k: int, valid: Tensor) -> Tensor:
    """Farthest point sampling as an opaque op for ``torch.compile``: its grid-accelerated CPU form runs in numpy,
    which a graph cannot trace, and the traced dense loop is slower; the picks carry no gradient."""
    return _checked_farthest_point_sampling(points, k, valid)


@_fps_op.register_fake
def _(points: Tensor, k: int, valid: Tensor) -> Tensor:
    return points.new_empty(points.shape[0], k, dtype=torch.int64)


def _occluded(
    source_xy: Tensor, depth: Tensor, valid: Tensor, radius_px: tuple[int, int], pixel_scale: float | Tensor
) -> Tensor:
    """:meth:`SplineWarp.occluded` on a checked ``(B, M)`` mask."""
    batch, num, _ = source_xy.shape
    valid = valid & torch.isfinite(source_xy).all(-1) & (source_xy >= 0).all(-1)
    if not bool(valid.any()):
        return torch.zeros(batch, num, dtype=torch.bool, device=source_xy.device)
    extent = torch.where(valid[..., None], source_xy.detach(), 0.0).amax((0, 1)).floor()
    size = (int(extent[1]) + 1, int(extent[0]) + 1)
    return camera_occlusion_mask(source_xy, depth, size, valid, radius_px=radius_px, pixel_scale=pixel_scale)


@torch.library.custom_op("fuseseg_geo::spline_warp_occluded", mutates_args=())
def _occluded_op(source_xy: Tensor, depth: Tensor, valid: Tensor, pixel_scale: Tensor, rx: int, ry: int) -> Tensor:
    """:func:`_occluded` as an opaque op for ``torch.compile``: the z-buffer is sized by the data (the bounding box
    of the points), which a graph cannot trace without breaking; the mask carries no gradient."""
    return _occluded(source_xy, depth, valid, (rx, ry), pixel_scale)


@_occluded_op.register_fake
def _(source_xy: Tensor, depth: Tensor, valid: Tensor, pixel_scale: Tensor, rx: int, ry: int) -> Tensor:
    return valid.new_empty(source_xy.shape[:2], dtype=torch.bool)


class SplineWarp(nn.Module):
    """Warp feature maps between two sensors' frames with a polyharmonic spline fitted to correspondences.

    Args:
        num_control_points: control points per sample, chosen by farthest point sampling on the target
            coordinates (FuseSeg: 48).
        order: spline order (1: ``phi(r) = r`` as the paper; 2: thin-plate spline).
        regularization: spline smoothing, 0 interpolates the control points exactly.
        sampler: ``"fps"`` (the paper) or ``"edge_aware"`` (:func:`~fuseseg_geo.edge_aware_sampling`, with
            ``edge_fraction`` of the points in pairs across range jumps of more than ``jump_m``).
        occlusion: ``"keep"`` (the paper) or ``"drop"``: leave out correspondences that
            :func:`~fuseseg_geo.camera_occlusion_mask` finds hidden from the camera (its defaults, with the footprint
            ``occlusion_radius_px`` around each point's image pixel; the z-buffer spans the valid source positions'
            bounding box).
        mode: ``"spline"`` (the paper: :meth:`fit` returns the :class:`PolyharmonicSpline`) or ``"hybrid"``
            (:class:`~fuseseg_geo.hybrid.HybridField`: exact positions where the correspondences are dense).
        edge_fraction: share of the control points that ``sampler="edge_aware"`` places across discontinuities.
        jump_m: range difference between neighbouring range pixels that counts as a discontinuity (metres).
        occlusion_radius_px: footprint half-size ``(rx, ry)`` of the occlusion test for ``occlusion="drop"``.

    Example:
        >>> warp = SplineWarp(num_control_points=4)
        >>> target = torch.tensor([[[0.0, 0.0], [8.0, 0.0], [0.0, 8.0], [8.0, 8.0], [4.0, 4.0]]])
        >>> field = warp.fit(target, 2 * target)  # the source frame is the target frame scaled by 2
        >>> warp.positions(field, torch.tensor([[[2.0, 6.0]]])).round(decimals=3).tolist()
        [[[4.0, 12.0]]]
        >>> features = torch.rand(1, 3, 16, 16)
        >>> warp(features, field, target_size=(8, 8), target_frame_size=(8, 8), source_frame_size=(16, 16)).shape
        torch.Size([1, 3, 8, 8])
    """

    def __init__(
        self,
        num_control_points: int = 48,
        order: int = 1,
        regularization: float = 0.0,
        *,
        sampler: Sampler = "fps",
        occlusion: Occlusion = "keep",
        mode: Mode = "spline",
        edge_fraction: float = 0.25,
        jump_m: float = 1.0,
        occlusion_radius_px: int | tuple[int, int] = DEFAULT_OCCLUSION_RADIUS_PX,
    ) -> None:
        super().__init__()
        # bool is an int subclass: True would be taken as 1
        if not isinstance(num_control_points, int) or isinstance(num_control_points, bool) or num_control_points < 1:
            raise ValueError(f"num_control_points must be a positive int, got {num_control_points!r}")
        if not isinstance(order, int) or isinstance(order, bool) or order < 1:
            raise ValueError(f"order must be an int >= 1, got {order!r}")
        if not float(regularization) >= 0.0:
            raise ValueError(f"regularization must be >= 0, got {regularization!r}")
        for name, value, allowed in (
            ("sampler", sampler, ("fps", "edge_aware")),
            ("occlusion", occlusion, ("keep", "drop")),
            ("mode", mode, ("spline", "hybrid")),
        ):
            if value not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {value!r}")
        if not 0.0 <= float(edge_fraction) <= 1.0:
            raise ValueError(f"edge_fraction must lie in [0, 1], got {edge_fraction!r}")
        if not float(jump_m) > 0.0:
            raise ValueError(f"jump_m must be > 0, got {jump_m!r}")
        self.num_control_points = num_control_points
        self.order = order
        self.regularization = float(regularization)
        self.sampler: Sampler = sampler
        self.occlusion: Occlusion = occlusion
        self.mode: Mode = mode
        self.edge_fraction = float(edge_fraction)
        self.jump_m = float(jump_m)
        self.occlusion_radius_px = occlusion_radius(occlusion_radius_px, "occlusion_radius_px")

    def extra_repr(self) -> str:
        text = f"num_control_points={self.num_control_points}, order={self.order}, regularization={self.regularization}"
        if (self.sampler, self.occlusion, self.mode) != ("fps", "keep", "spline"):
            text += f", sampler={self.sampler!r}, occlusion={self.occlusion!r}, mode={self.mode!r}"
        return text

    def select_control_points(
        self, target_xy: Tensor, mask: Tensor | None = None, target_range: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """Indices ``(B, K)`` of the control points and their validity ``(B, K)``."""
        batch, num, _ = target_xy.shape
        return self._control_points(target_xy, check_mask(mask, "mask", (batch, num), target_xy.device), target_range)

    def _control_points(
        self, target_xy: Tensor, valid: Tensor, target_range: Tensor | None, checked: bool = False
    ) -> tuple[Tensor, Tensor]:
        """:meth:`select_control_points`; ``checked``: :meth:`fit` has validated ``target_xy`` and ``target_range``
        already (shape, dtype, device, finite where valid), which spares the samplers a second pass over them."""
        k = self.num_control_points
        if self.sampler == "edge_aware":
            if target_range is None:
                raise ValueError(
                    "sampler='edge_aware' needs target_range, the (B, M) LiDAR range of each correspondence"
                )
            sample = _edge_aware_sampling if checked else edge_aware_sampling
            index = sample(target_xy, k, target_range, valid, self.edge_fraction, self.jump_m)
        elif checked and opaque_ops():
            index = _fps_op(target_xy.detach(), k, valid)
        elif checked:
            index = _checked_farthest_point_sampling(target_xy, k, valid)
        else:
            index = farthest_point_sampling(target_xy, k, valid)
        slot = torch.arange(self.num_control_points, device=target_xy.device)
        return index, slot[None] < valid.sum(1, keepdim=True)

    def occluded(
        self, source_xy: Tensor, depth: Tensor, mask: Tensor | None = None, pixel_scale: float | Tensor = 1.0
    ) -> Tensor:
        """``(B, M)`` bool: the correspondences ``occlusion="drop"`` leaves out (z-buffer over the bounding box of
        the valid, finite source positions; ``pixel_scale`` as :func:`~fuseseg_geo.camera_occlusion_mask`'s)."""
        batch, num, _ = source_xy.shape
        valid = check_mask(mask, "mask", (batch, num), source_xy.device)
        if opaque_ops():
            if not isinstance(pixel_scale, Tensor):
                pixel_scale = source_xy.new_full((), float(pixel_scale))
            rx, ry = self.occlusion_radius_px
            return _occluded_op(source_xy.detach(), depth.detach(), valid, pixel_scale.detach(), rx, ry)
        return _occluded(source_xy, depth, valid, self.occlusion_radius_px, pixel_scale)

    def fit(
        self,
        target_xy: Tensor,
        source_xy: Tensor,
        mask: Tensor | None = None,
        depth: Tensor | None = None,
        target_range: Tensor | None = None,
        pixel_scale: float | Tensor = 1.0,
    ) -> PolyharmonicSpline:
        """Fit the target-frame -> source-frame warp on the control points, once per batch.

        Args:
            target_xy: ``(B, M, 2)`` correspondence positions in the target frame (FuseSeg: range pixels).
            source_xy: ``(B, M, 2)`` their positions in the source frame (FuseSeg: image positions).
            mask: ``(B, M)`` bool, false for padding / correspondences to ignore.
            depth: ``(B, M)`` camera depth of each correspondence; required by ``occlusion="drop"``.
            target_range: ``(B, M)`` LiDAR range of each correspondence; required by ``sampler="edge_aware"``.
            pixel_scale: for ``occlusion="drop"``, source pixels per pixel of the occlusion windows, a float or
                ``(B,)`` (``f / 707`` for a camera of focal length ``f``; see
                :func:`~fuseseg_geo.camera_occlusion_mask`).

        Returns:
            the fitted spline (the "field"); with ``mode="hybrid"`` a :class:`~fuseseg_geo.hybrid.HybridField`
            (a spline plus the grid of exact positions). A sample with fewer than 3 usable (non-collinear) control
            points gets ``field.valid == False``: the module returns zero features for it. ``occlusion="drop"``
            never removes a sample's nearest correspondence, but it can leave fewer than 3 (then the same rule).
        """
        check_shape(target_xy, "target_xy", ("B", "M", 2))
        check_shape(source_xy, "source_xy", tuple(target_xy.shape))
        check_floating(target_xy, "target_xy")
        if source_xy.dtype != target_xy.dtype:
            raise TypeError(f"source_xy must have the dtype of target_xy ({target_xy.dtype}), got {source_xy.dtype}")
        check_same_device({"target_xy": target_xy, "source_xy": source_xy})
        if target_xy.dtype in (torch.float16, torch.bfloat16):
            # Half precision cannot hold pixel positions through the sampling and the fit (bfloat16 steps by 2 px
            # at 256 to 512 px): the warp is fitted and evaluated in float32.
            target_xy, source_xy = target_xy.float(), source_xy.float()
        batch, num, _ = target_xy.shape
        valid = check_mask(mask, "mask", (batch, num), target_xy.device)
        # Here, so that the messages name fit's arguments (the samplers and the spline see other names).
        check_finite(target_xy, "target_xy", valid)
        check_finite(source_xy, "source_xy", valid)
        for name, extra in (("depth", depth), ("target_range", target_range)):
            if extra is not None:
                check_shape(extra, name, (batch, num))
                check_floating(extra, name)
                check_same_device({"target_xy": target_xy, name: extra})
                check_finite(extra, name, valid)
        if self.occlusion == "drop":
            if depth is None:
                raise ValueError("occlusion='drop' needs depth, the (B, M) camera depth of each correspondence")
            valid = valid & ~self.occluded(source_xy, depth, valid, pixel_scale)
        if num == 0:  # no correspondences at all: one masked dummy, so the field is invalid
            target_xy = target_xy.new_zeros(batch, 1, 2)
            source_xy = source_xy.new_zeros(batch, 1, 2)
            valid = torch.zeros(batch, 1, dtype=torch.bool, device=target_xy.device)
            target_range = None if target_range is None else target_range.new_zeros(batch, 1)
        index, slot_valid = self._control_points(target_xy, valid, target_range, checked=True)
        gather = index[..., None].expand(-1, -1, 2)
        spline = PolyharmonicSpline.fit(
            torch.gather(target_xy, 1, gather),
            torch.gather(source_xy, 1, gather),
            order=self.order,
            regularization=self.regularization,
            mask=slot_valid,
        )
        if self.mode == "hybrid":
            trivial = mask is None and self.occlusion == "keep" and num > 0  # valid is all true: no need to test it
            return HybridField(spline, target_xy, source_xy, None if trivial else valid)
        return spline

    def positions(self, field: PolyharmonicSpline, query_xy: Tensor) -> Tensor:
        """Source-frame positions ``(B, Q, 2)`` that the fitted warp assigns to target-frame points ``(B, Q, 2)``:
        ``field.positions(query_xy)`` (for a :class:`~fuseseg_geo.hybrid.HybridField` the input-resolution hybrid:
        the exact position in target pixels that hold a correspondence, the locally corrected spline elsewhere)."""
        return field.positions(query_xy)

    def feature_positions(
        self, field: PolyharmonicSpline, target_size: tuple[int, int], target_frame_size: tuple[int, int]
    ) -> Tensor:
        """Source-frame positions ``(B, H' * W', 2)`` (row-major) at which :meth:`forward` samples a target feature
        map of size ``target_size`` over a target frame of size ``target_frame_size``:
        ``field.level_positions(target_size, target_frame_size)``."""
        return field.level_positions(check_size(target_size, "target_size"), target_frame_size)

    @staticmethod
    def visibility(
        field_or_target_xy: PolyharmonicSpline | Tensor,
        level_size: tuple[int, int],
        frame_size: tuple[int, int],
        mask: Tensor | None = None,
    ) -> Tensor:
        """``(B, h, w)`` bool: the pixels of a target feature map that hold a correspondence.

        A feature pixel is visible if any target-frame pixel of its footprint holds a valid correspondence
        (:func:`~fuseseg_geo.visibility_mask`); everywhere else :meth:`forward`'s output is the spline's
        extrapolation (for FuseSeg: range pixels whose point the camera does not see), which a model may zero.

        Args:
            field_or_target_xy: the ``(B, M, 2)`` target positions of the correspondences given to :meth:`fit`
                (with their ``mask``), or a :class:`~fuseseg_geo.hybrid.HybridField`, which keeps them. A plain
                spline keeps only its control points: pass the correspondences instead.
            level_size: ``(h, w)`` of the target feature map.
            frame_size: ``(H, W)`` of the target frame.
            mask: ``(B, M)`` bool, the mask given to :meth:`fit` (with target positions).
        """
        if isinstance(field_or_target_xy, HybridField):
            if mask is not None:
                raise ValueError("mask is taken from the HybridField; pass it only with target positions")
            target_xy, _, mask = field_or_target_xy.correspondences
        elif isinstance(field_or_target_xy, PolyharmonicSpline):
            raise TypeError(
                "a PolyharmonicSpline keeps only its control points: pass the (B, M, 2) target_xy (and mask) of "
                "the correspondences it was fitted on"
            )
        else:
            target_xy = field_or_target_xy
        return visibility_mask(target_xy, level_size, frame_size, mask)

    def forward(
        self,
        source: Tensor,
        field: PolyharmonicSpline,
        *sizes: tuple[int, int],
        target_size: tuple[int, int] | None = None,
        target_frame_size: tuple[int, int] | None = None,
        source_frame_size: tuple[int, int] | None = None,
    ) -> Tensor:
        """Sample ``source`` features at every pixel of a target feature map.

        Args:
            source: ``(B, C, h, w)`` features covering the source frame, on the field's device; any floating
                dtype (float16 / bfloat16 features are sampled on a float32 grid, the output keeps their dtype).
            field: the spline from :meth:`fit` (or rebuilt from its tensors, e.g. in an exported graph), or the
                :class:`~fuseseg_geo.hybrid.HybridField` of ``mode="hybrid"``: then each feature pixel averages the
                exact positions of the target pixels it covers, blended into the spline where they are missing
                (a ``target_size`` that does not divide ``target_frame_size`` gets adaptive-pooling footprints).
            target_size: ``(H', W')`` of the target feature map to produce (keyword).
            target_frame_size: ``(H_t, W_t)`` of the target frame (FuseSeg: the range image, ``(64, 512)``).
            source_frame_size: ``(H_s, W_s)`` of the source frame (FuseSeg: the camera image, ``(375, 1242)``).

        The three sizes are keyword arguments: they are all ``(H, W)`` pairs, and swapping two of them gives a
        wrong warp of the right shape. Passing them positionally still works, with a ``FutureWarning``.

        Returns:
            ``(B, C, H', W')``: bilinear samples (clamped to the border within the frame's half-pixel rim); zero
            where the position falls outside the source frame and for samples whose field is not valid
            (:func:`~fuseseg_geo.warp_image_polyharmonic`).
        """
        if sizes:
            if len(sizes) != 3 or any(v is not None for v in (target_size, target_frame_size, source_frame_size)):
                raise TypeError(
                    "SplineWarp.forward takes the sizes as keywords: warp(source, field, target_size=..., "
                    "target_frame_size=..., source_frame_size=...)"
                )
            warnings.warn(
                "SplineWarp.forward: pass target_size, target_frame_size and source_frame_size as keywords "
                "(positional sizes are deprecated: swapping two of them gives a wrong warp of the right shape)",
                FutureWarning,
                stacklevel=4,
            )
            target_size, target_frame_size, source_frame_size = sizes
        for name, value in (
            ("target_size", target_size),
            ("target_frame_size", target_frame_size),
            ("source_frame_size", source_frame_size),
        ):
            if value is None:
                raise TypeError(f"SplineWarp.forward needs {name} (H, W) as a keyword argument")
        check_size(target_size, "target_size")  # type: ignore[arg-type]
        check_size(target_frame_size, "target_frame_size")  # type: ignore[arg-type]
        # the functional form's checks, its errors naming this method's argument (source, not image)
        return _warp_image(
            source,
            field,
            target_size,  # type: ignore[arg-type]
            target_frame_size,
            source_frame_size,
            "source",
        )
