"""The fusion adapter: from a batch to a fitted :class:`fuseseg_geo.SplineWarp`, and the base of fusion models.

A data source computes everything the warp's fit may need once, when it pairs a sweep with its image
(:func:`fuseseg.data.build_sample`): the correspondences' positions in both frames, the camera depth of their
points (``corr_depth``), their LiDAR range (``corr_range``) and the camera's focal length in pixels
(``focal_px``, which follows any image scaling). :class:`FusionInputs` carries them from the batch to
:func:`fit_warp`, which passes each warp option what it needs, so nothing is dropped on the way and recomputed
later:

=================================  ==================================================================
warp option                        reads
=================================  ==================================================================
``sampler="fps"`` (the paper)      the positions only
``sampler="edge_aware"``           ``range`` (the LiDAR range of each correspondence)
``occlusion="drop"``               ``depth`` and ``focal_px`` (occlusion windows are angles: ``f / 707``)
``mode="hybrid"``                  the positions only
=================================  ==================================================================

:class:`FusionSegmenter` is the base of models that fuse camera features through one fit per batch (FuseSeg, or
your own): it declares the batch entries the warp's options need, fits once in :meth:`FusionSegmenter.fit`, and
splits its export graph at the fit (:class:`fuseseg.models.export.FusionGraph`). A subclass sets ``self.warp``
and writes :meth:`FusionSegmenter.forward_fitted`.

Visibility: the spline extrapolates beyond the camera's field of view, so a range pixel whose point the camera does
not see would still receive image features. The base zeroes the output of :meth:`FusionSegmenter.warp_features`
wherever no correspondence lies in a feature pixel's range-frame footprint (:func:`fuseseg_geo.visibility_mask`,
computed once per batch at the range frame's resolution and max-pooled to each level by :func:`pool_visibility`);
a camera rig's warp does the same per camera (:class:`fuseseg_geo.RigWarp`). The mask comes from the
correspondences, which the export graph does not take: it is a graph input beside the spline's tensors.

Cameras: the batch entries are those of one camera, ``(B, M, ...)``. A batch of several cameras stacks them as
``(B, K, M, ...)`` (``focal_px`` ``(B, K)``); :meth:`FusionInputs.from_batch` takes ``camera=k`` to read one of
them, and :meth:`FusionInputs.per_camera` gives all ``K`` (one fit each, or one multi-camera warp).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fuseseg.models.base import ModelInputs, RangeSegmenter, read_batch
from fuseseg.models.export import SPLINE_TENSOR_NAMES, FusionGraph, spline_tensors
from fuseseg_geo import (
    OCCLUSION_REFERENCE_FOCAL_PX,
    PolyharmonicSpline,
    RigField,
    RigWarp,
    SplineWarp,
    visibility_mask,
)
from fuseseg_geo.checks import check_shape

__all__ = ["FusionInputs", "FusionSegmenter", "fit_rig_warp", "fit_warp", "pool_visibility"]

# Batch entry -> FusionInputs field.
_BATCH_KEYS = {
    "corr_range_xy": "range_xy",
    "corr_image_xy": "image_xy",
    "corr_mask": "mask",
    "corr_depth": "depth",
    "corr_range": "range",
    "focal_px": "focal_px",
}


@dataclass(frozen=True)
class FusionInputs:
    """What a warp fit may read of a batch, for one camera.

    Attributes:
        range_xy: ``(B, M, 2)`` range-frame positions of the correspondences (the warp's target frame).
        image_xy: ``(B, M, 2)`` their image-frame positions (the source frame).
        mask: ``(B, M)`` bool, false for padding (``None``: all valid).
        depth: ``(B, M)`` camera depth of each correspondence's point, or ``None``.
        range: ``(B, M)`` LiDAR range of each correspondence's point, or ``None``.
        focal_px: ``(B,)`` horizontal focal length of each sample's image in pixels (0: no camera), or ``None``.
    """

    range_xy: Tensor
    image_xy: Tensor
    mask: Tensor | None = None
    depth: Tensor | None = None
    range: Tensor | None = None
    focal_px: Tensor | None = None

    @classmethod
    def from_batch(cls, batch: Mapping[str, Any], camera: int | None = None) -> FusionInputs:
        """Read the entries of :data:`fuseseg.contract.FUSION_KEYS` and the correspondences from a batch.

        Args:
            batch: a collated batch (or any mapping with ``corr_range_xy`` and ``corr_image_xy``).
            camera: which camera of a ``(B, K, M, ...)`` multi-camera batch; ``None`` for a one-camera batch.

        Raises:
            KeyError: the correspondences are missing. ValueError: ``camera`` does not fit the batch's layout.
        """
        missing = [k for k in ("corr_range_xy", "corr_image_xy") if batch.get(k) is None]
        if missing:
            raise KeyError(f"the batch lacks {missing}: a fusion model needs the correspondences")
        values = {field: batch.get(key) for key, field in _BATCH_KEYS.items()}
        stacked = values["range_xy"].ndim == 4
        if stacked != (camera is not None):
            shape = tuple(values["range_xy"].shape)
            raise ValueError(
                f"corr_range_xy has shape {shape}: pass camera=k for a (B, K, M, 2) multi-camera batch and only then"
            )
        if camera is not None:
            values = {k: None if v is None else v[:, camera] for k, v in values.items()}
        return cls(**values)

    @classmethod
    def per_camera(cls, batch: Mapping[str, Any]) -> tuple[FusionInputs, ...]:
        """One :class:`FusionInputs` per camera: ``K`` of a ``(B, K, M, 2)`` batch, one of a ``(B, M, 2)`` batch."""
        xy = batch["corr_range_xy"]
        if xy.ndim == 3:
            return (cls.from_batch(batch),)
        return tuple(cls.from_batch(batch, camera=k) for k in range(xy.shape[1]))

    def to(self, device: torch.device | str) -> FusionInputs:
        """The same inputs on ``device``."""
        return replace(self, **{f.name: _to(getattr(self, f.name), device) for f in fields(self)})


def _to(value: Tensor | None, device: torch.device | str) -> Tensor | None:
    return None if value is None else value.to(device)


def _needs(value: Tensor | None, key: str, option: str, what: str) -> Tensor:
    if value is None:
        raise ValueError(
            f"{option} needs {what}: pass {key} (the batch's {key!r} entry, which fuseseg.data's samples carry)"
        )
    return value


def fit_warp(warp: SplineWarp, inputs: FusionInputs) -> PolyharmonicSpline:
    """Fit ``warp`` range frame -> image frame on a batch's correspondences, with what its options need.

    Args:
        warp: the model's warp (its ``sampler``, ``occlusion`` and ``mode`` decide what is read).
        inputs: the batch's correspondences and their facts.

    Returns:
        The fitted field (a :class:`fuseseg_geo.HybridField` for ``mode="hybrid"``). A batch without any
        correspondence (camera-less frames) gives SplineWarp's "no usable control point" field: zero RGB features.

    Raises:
        ValueError: an option's input is missing (naming it and the option), a camera without a focal length.
    """
    range_xy, image_xy, mask = inputs.range_xy, inputs.image_xy, inputs.mask
    check_shape(range_xy, "corr_range_xy", ("B", "M", 2))
    batch, num = range_xy.shape[:2]
    depth = target_range = None
    pixel_scale: Tensor | float = 1.0
    if warp.sampler == "edge_aware":
        target_range = _needs(inputs.range, "corr_range", "warp_sampler='edge_aware'", "the LiDAR range (B, M)")
        target_range = target_range.to(range_xy.dtype)
    if warp.occlusion == "drop":
        depth = _needs(inputs.depth, "corr_depth", "warp_occlusion='drop'", "the camera depth (B, M)")
        focal = _needs(inputs.focal_px, "focal_px", "warp_occlusion='drop'", "the focal length in pixels (B,)")
        depth = depth.to(range_xy.dtype)
        if focal.numel() != batch:
            raise ValueError(f"Invalid shape for focal_px, expected ({batch},). Got {tuple(focal.shape)}")
        focal = focal.to(range_xy.dtype).reshape(batch)
        # A sample without correspondences needs no camera (camera-less sources carry focal_px = 0).
        has_points = mask.any(1) if mask is not None else torch.full_like(focal, num > 0, dtype=torch.bool)
        usable = torch.isfinite(focal) & (focal > 0)
        if not bool((usable | ~has_points).all()):
            raise ValueError(f"focal_px must be > 0 for samples with correspondences, got {focal.tolist()}")
        # The occlusion windows are angles (pixels of KITTI's full-size camera): a scaled image scales them.
        pixel_scale = torch.where(usable, focal / OCCLUSION_REFERENCE_FOCAL_PX, torch.ones_like(focal))
    if num == 0:
        # One masked dummy entry: farthest point sampling cannot gather from an empty set.
        range_xy, image_xy = range_xy.new_zeros(batch, 1, 2), image_xy.new_zeros(batch, 1, 2)
        mask = torch.zeros(batch, 1, dtype=torch.bool, device=range_xy.device)
        depth = None if depth is None else range_xy.new_ones(batch, 1)
        target_range = None if target_range is None else range_xy.new_ones(batch, 1)
    return warp.fit(range_xy, image_xy, mask, depth=depth, target_range=target_range, pixel_scale=pixel_scale)


def fit_rig_warp(warp: SplineWarp, batch: Mapping[str, Any]) -> RigField:
    """Fit ``warp`` once on every (sample, camera) pair of a ``(B, K, M, 2)`` batch: :func:`fit_warp` on the
    ``B * K`` pairs (sample-major), as :class:`fuseseg_geo.RigWarp` lays them out.

    Args:
        warp: the model's warp.
        batch: ``corr_range_xy`` / ``corr_image_xy`` ``(B, K, M, 2)``, ``corr_mask`` ``(B, K, M)`` and the
            :data:`fuseseg.contract.FUSION_KEYS` with the same camera axis (``focal_px`` ``(B, K)``).
    """
    xy = batch["corr_range_xy"]
    check_shape(xy, "corr_range_xy", ("B", "K", "M", 2))
    flat = {key: batch[key].flatten(0, 1) for key in _BATCH_KEYS if batch.get(key) is not None}
    inputs = FusionInputs.from_batch(flat)
    mask = inputs.mask
    if mask is None:
        mask = torch.ones(inputs.range_xy.shape[:-1], dtype=torch.bool, device=xy.device)
    return RigField(fit_warp(warp, inputs), int(xy.shape[1]), inputs.range_xy, mask)


def pool_visibility(visible: Tensor, level_size: tuple[int, int]) -> Tensor:
    """The visibility of a feature level from the frame-resolution one: ``(B, H, W)`` bool -> ``(B, h, w)`` bool.

    A feature pixel is visible if any frame pixel of its footprint is: the footprints of
    :func:`fuseseg_geo.visibility_mask` (blocks when the level divides the frame, adaptive-pooling footprints
    otherwise), so ``pool_visibility(visibility_mask(xy, (H, W), (H, W)), (h, w))`` equals
    ``visibility_mask(xy, (h, w), (H, W))``. Max pooling, so that an export graph can compute it.

    Example:
        >>> visible = torch.zeros(1, 4, 8, dtype=torch.bool)
        >>> visible[0, 2, 5] = True
        >>> pool_visibility(visible, (2, 4)).int().tolist()
        [[[0, 0, 0, 0], [0, 0, 1, 0]]]
    """
    check_shape(visible, "visible", ("B", "H", "W"))
    height, width = int(visible.shape[1]), int(visible.shape[2])
    rows, cols = int(level_size[0]), int(level_size[1])
    if (rows, cols) == (height, width):
        return visible.bool()
    hit = visible[:, None].float()
    if height % rows == 0 and width % cols == 0:
        kernel = (height // rows, width // cols)
        return F.max_pool2d(hit, kernel, kernel)[:, 0] > 0
    return F.adaptive_max_pool2d(hit, (rows, cols))[:, 0] > 0


class FusionSegmenter(RangeSegmenter):
    """Base of the models that fuse camera features into the range branch through one warp fit per batch.

    A subclass sets ``self.warp`` (a :class:`fuseseg_geo.SplineWarp`) in its constructor and implements
    :meth:`forward_fitted`. The forward takes the six tensors of the contract (or a batch), fits the warp once
    (:meth:`fit`) and calls :meth:`forward_fitted`; ``forward(..., field=f)`` reuses a field fitted beforehand.
    """

    needs_image = True
    needs_correspondences = True
    warp: SplineWarp
    # The batch's range-frame visibility (B, H, W) while forward_fitted runs (see run_fitted), else None.
    _visible: Tensor | None = None
    # True while an export graph runs the model (see run_fitted): no data-dependent shapes then.
    _static_shapes: bool = False

    @property
    def extra_input_keys(self) -> tuple[str, ...]:
        """The batch entries the warp's options need (``corr_range``; ``corr_depth`` and ``focal_px``)."""
        keys = ("corr_range",) if self.warp.sampler == "edge_aware" else ()
        return keys + (("corr_depth", "focal_px") if self.warp.occlusion == "drop" else ())

    def fit(
        self, inputs: FusionInputs | Mapping[str, Any] | Tensor, *args: Tensor | None, **extra: Tensor | None
    ) -> PolyharmonicSpline:
        """Fit the warp range frame -> image frame once for the batch (``docs/paper.md`` "The feature warp").

        Args:
            inputs: a :class:`FusionInputs`, a batch mapping, or ``corr_range_xy`` ``(B, M, 2)`` followed by
                ``corr_image_xy`` ``(B, M, 2)`` and ``corr_mask`` ``(B, M)``.
            **extra: with tensors: ``corr_depth``, ``corr_range``, ``focal_px`` as the warp's options need.

        Returns:
            The fitted field; pass it as ``field=`` to :meth:`forward` or to :meth:`forward_fitted`.
        """
        if isinstance(inputs, Tensor):
            keys = ("corr_range_xy", "corr_image_xy", "corr_mask")
            inputs = {**dict(zip(keys, (inputs, *args))), **extra}
        if not isinstance(inputs, FusionInputs):
            inputs = FusionInputs.from_batch(inputs)
        return fit_warp(self.warp, inputs)

    def forward_fitted(self, range_image: Tensor, mask: Tensor, image: Tensor, field: PolyharmonicSpline) -> Tensor:
        """The network with the warp already fitted (the part that exports); what a subclass implements.

        Args:
            range_image: ``(B, 5, H, W)`` raw.
            mask: ``(B, H, W)`` bool.
            image: ``(B, 3, Hi, Wi)`` RGB in [0, 1].
            field: the field of :meth:`fit` for this batch.

        Returns:
            ``(B, num_classes, H, W)`` logits.
        """
        raise NotImplementedError(
            f"{type(self).__name__} must implement forward_fitted(range_image, mask, image, field)"
        )

    @staticmethod
    def visibility(corr_range_xy: Tensor, corr_mask: Tensor | None, range_size: tuple[int, int]) -> Tensor:
        """``(B, H, W)`` bool: the range pixels that hold a correspondence, i.e. that the camera sees.

        :func:`fuseseg_geo.visibility_mask` at the range frame's own resolution; :meth:`warp_features` pools it to
        each level (:func:`pool_visibility`) and zeroes the warped features elsewhere.

        Args:
            corr_range_xy: ``(B, M, 2)`` range-frame positions of the correspondences.
            corr_mask: ``(B, M)`` bool (false for padding), or ``None``.
            range_size: ``(H, W)`` of the range image.
        """
        return visibility_mask(corr_range_xy, range_size, range_size, corr_mask)

    def run_fitted(
        self,
        range_image: Tensor,
        mask: Tensor,
        image: Tensor,
        field: PolyharmonicSpline,
        visible: Tensor | None,
        *,
        static_shapes: bool = False,
    ) -> Tensor:
        """:meth:`forward_fitted` with the batch's visibility ``(B, H, W)`` in effect for :meth:`warp_features`
        (``None``: no masking). The base's forward and the export graph call this; a subclass keeps the
        signature of :meth:`forward_fitted`. ``static_shapes``: the export graph's run, in which a model takes
        no data-dependent shapes (FuseSeg's ``rgb_crop`` runs uncropped)."""
        if visible is not None:
            check_shape(visible, "visible", (range_image.shape[0], range_image.shape[-2], range_image.shape[-1]))
        previous = self._visible, self._static_shapes
        self._visible, self._static_shapes = visible, static_shapes
        try:
            return self.forward_fitted(range_image, mask, image, field)
        finally:
            self._visible, self._static_shapes = previous

    def _visibility_of(self, inputs: ModelInputs) -> Tensor | None:
        if inputs.corr_range_xy is None or (inputs.image is not None and inputs.image.ndim == 5):
            return None  # no correspondences given (a field fitted beforehand), or a rig: RigWarp masks per camera
        size = (int(inputs.range_image.shape[-2]), int(inputs.range_image.shape[-1]))
        return self.visibility(inputs.corr_range_xy, inputs.corr_mask, size)

    def _fit_checked(self, inputs: ModelInputs) -> PolyharmonicSpline:
        corr = {"corr_range_xy": inputs.corr_range_xy, "corr_image_xy": inputs.corr_image_xy}
        if inputs.image is not None and inputs.image.ndim == 5:  # a camera rig: one fit for all pairs
            return fit_rig_warp(self.warp, {**corr, "corr_mask": inputs.corr_mask, **inputs.extra})  # type: ignore[return-value]
        return self.fit({**corr, "corr_mask": inputs.corr_mask, **inputs.extra})

    def warp_features(
        self,
        features: Tensor,
        field: PolyharmonicSpline | RigField,
        *,
        target_size: tuple[int, int],
        target_frame_size: tuple[int, int],
        source_frame_size: tuple[int, int],
    ) -> Tensor:
        """Warp camera features into the range view; for a rig, warp every camera's and merge them.

        Args:
            features: ``(B, C, h, w)``, or ``(B * K, C, h, w)`` sample-major for a :class:`RigField`.
            field: the fit of this batch.

        Returns:
            ``(B, C, *target_size)``, zero at the feature pixels that no correspondence's range pixel falls in
            (the batch's visibility, pooled to the level: the spline's extrapolation beyond the camera's field of
            view never enters). A rig's cameras are merged by :class:`fuseseg_geo.RigWarp` (the mean over the
            cameras that see a pixel, zero where none does).
        """
        sizes = {"target_size": target_size, "target_frame_size": target_frame_size,
                 "source_frame_size": source_frame_size}  # fmt: skip
        if not isinstance(field, RigField):
            warped = self.warp(features, field, **sizes)
            visible = self._visible
            if visible is None or tuple(visible.shape[-2:]) != tuple(target_frame_size):
                return warped  # no visibility known, or a target frame that is not the range view
            seen = pool_visibility(visible, target_size)
            return warped.masked_fill(~seen[:, None], 0.0)
        per_camera = features.unflatten(0, (field.batch_size, field.num_cameras))  # (B, K, C, h, w)
        merged, _ = RigWarp(self.warp)(per_camera, field, **sizes)
        return merged

    def check_inputs(self, batch: Mapping[str, Any], *, correspondences: bool | None = None) -> ModelInputs:
        """The base's checks; a camera rig's batch (``image`` ``(B, K, 3, H, W)``, correspondences
        ``(B, K, M, ...)``) is checked camera by camera's layout and returned with its camera axis."""
        image = batch.get("image")
        if not (isinstance(image, Tensor) and image.ndim == 5):
            return super().check_inputs(batch, correspondences=correspondences)
        b, k = image.shape[:2]
        xy, uv = batch.get("corr_range_xy"), batch.get("corr_image_xy")
        if correspondences is not False:
            if xy is None or uv is None:
                raise ValueError("corr_range_xy and corr_image_xy are required (B, K, M, 2 for a camera rig)")
            check_shape(xy, "corr_range_xy", (b, k, "M", 2))
            check_shape(uv, "corr_image_xy", (b, k, xy.shape[2], 2))
        corr_mask = batch.get("corr_mask")
        if corr_mask is not None and xy is not None:
            check_shape(corr_mask, "corr_mask", (b, k, xy.shape[2]))
        first = {**batch, "image": image[:, 0]}
        for key in ("corr_range_xy", "corr_image_xy", "corr_mask"):
            if batch.get(key) is not None:
                first[key] = batch[key][:, 0]
        checked = super().check_inputs(first, correspondences=correspondences)
        if correspondences is False:
            return replace(checked, image=image)
        if corr_mask is None:
            corr_mask = torch.ones(xy.shape[:-1], dtype=torch.bool, device=xy.device)
        return replace(checked, image=image, corr_range_xy=xy, corr_image_xy=uv, corr_mask=corr_mask)

    def segment_inputs(self, inputs: ModelInputs) -> Tensor:
        assert inputs.image is not None  # needs_image guarantees it
        field = self._fit_checked(inputs)
        return self.run_fitted(inputs.range_image, inputs.mask, inputs.image, field, self._visibility_of(inputs))

    def forward(
        self,
        range_image: Tensor | Mapping[str, Any],
        mask: Tensor | None = None,
        image: Tensor | None = None,
        corr_range_xy: Tensor | None = None,
        corr_image_xy: Tensor | None = None,
        corr_mask: Tensor | None = None,
        *,
        field: PolyharmonicSpline | None = None,
        **extra: Any,
    ) -> Tensor:
        """Segment a range image with the camera fused in (arguments as :meth:`RangeSegmenter.forward`).

        Args:
            field: a field fitted beforehand by :meth:`fit`. Then only ``corr_range_xy`` (and ``corr_mask``) are
                read, for the visibility; without them the warped features are not masked.
        """
        if field is None:
            return super().forward(range_image, mask, image, corr_range_xy, corr_image_xy, corr_mask, **extra)
        if not isinstance(field, PolyharmonicSpline):
            raise TypeError(f"field must be a fuseseg_geo.PolyharmonicSpline (from fit), got {type(field).__name__}")
        batch = read_batch(range_image, mask, image, corr_range_xy, corr_image_xy, corr_mask)
        inputs = self.check_inputs(batch, correspondences=False)
        assert inputs.image is not None
        visible = None
        if corr_range_xy is not None and inputs.image.ndim == 4:
            b, _, h, w = inputs.range_image.shape
            check_shape(corr_range_xy, "corr_range_xy", (b, "M", 2))
            if corr_mask is not None:
                check_shape(corr_mask, "corr_mask", tuple(corr_range_xy.shape[:2]))
            visible = self.visibility(corr_range_xy, corr_mask, (int(h), int(w)))
        return self.run_fitted(inputs.range_image, inputs.mask, inputs.image, field, visible)

    # ---------------------------------------------------------------------------------------------- export
    def _check_exportable(self) -> None:
        if self.warp.mode != "spline":
            raise ValueError(
                f"{type(self).__name__} with warp_mode={self.warp.mode!r} does not export: the graph rebuilds the "
                "spline from its tensors, without the hybrid's per-pixel exact positions (export a "
                "warp_mode='spline' model)"
            )

    def graph_input_names(self) -> list[str]:
        return ["range_image", "mask", "image", *SPLINE_TENSOR_NAMES, "visible"]

    @torch.no_grad()
    def graph_inputs(
        self, range_image: Tensor | Mapping[str, Any], *args: Tensor | None, **extra: Any
    ) -> tuple[Tensor, ...]:
        """``(range_image, mask, image, *spline_tensors(fit), visible)`` for one batch: the fit and the visibility
        ``(B, H, W)`` bool (:meth:`visibility`) are computed here, outside the graph."""
        self._check_exportable()
        inputs = self.check_inputs(read_batch(range_image, *args, **extra))
        assert inputs.image is not None
        if inputs.image.ndim == 5:
            raise ValueError(
                "the export graph takes one camera's image (B, 3, H, W), got a camera rig's "
                f"{tuple(inputs.image.shape)}: export with a one-camera batch (the weights serve any number of cameras)"
            )
        visible = self._visibility_of(inputs)
        assert visible is not None  # check_inputs requires the correspondences
        field = self._fit_checked(inputs)
        return (inputs.range_image, inputs.mask, inputs.image, *spline_tensors(field), visible)

    def inference_graph(self) -> nn.Module:
        self._check_exportable()
        return FusionGraph(self)
