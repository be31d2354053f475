"""RigWarp: warp the features of several cameras into one target frame (the range view), fitted and sampled at once.

Input has a camera dimension: correspondences ``target_xy`` / ``source_xy`` ``(B, K, M, 2)`` and ``mask``
``(B, K, M)`` for ``K`` cameras (ragged counts through the mask, e.g. :class:`~fuseseg_geo.CameraRig`'s
correspondences), features ``(B, K, C, h, w)``. The ``B * K`` (sample, camera) pairs are flattened into one batch:
one :class:`~fuseseg_geo.SplineWarp` fit (farthest point sampling and spline solve) and one sampling call, with no
loop over cameras; each pair's field is exactly the one the single-camera warp fits on that pair alone.

Merging (where several cameras see a pixel): the output is the **mean over the cameras that see the pixel**, zero
where none does. A camera sees a feature pixel of a level when its field for that sample is valid and any
target-frame pixel of the pixel's footprint holds one of the camera's correspondences
(:func:`~fuseseg_geo.visibility_mask`): visibility comes from the correspondences, at each level's resolution, so
the spline's extrapolation beyond a camera's field of view never enters the output. A camera without a valid field
in a sample (fewer than 3 usable correspondences there) sees nothing in it: it has no features to give, and counting
it would pull the mean of the cameras that do towards zero. The per-camera visibility ``(B, K, h, w)`` is returned
beside the merged features.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn

from fuseseg_geo._checks import check_shape, check_size
from fuseseg_geo.frames import visibility_mask
from fuseseg_geo.functional import _sample_at_positions
from fuseseg_geo.spline import PolyharmonicSpline
from fuseseg_geo.warp import SplineWarp

__all__ = ["RigField", "RigWarp"]


class RigField:
    """The fitted warps of every (sample, camera) pair of a rig batch.

    Args:
        field: the field of the flattened batch, ``B * K`` samples in sample-major order (pair ``(b, k)`` is
            sample ``b * K + k``); a :class:`~fuseseg_geo.PolyharmonicSpline` or
            :class:`~fuseseg_geo.HybridField`.
        num_cameras: ``K``.
        target_xy: :math:`(B K, M, 2)` target positions of the correspondences (for the visibility).
        mask: :math:`(B K, M)` bool, their validity.

    :meth:`visibility` is cached per level and frame size (the levels of one forward pass share it).
    """

    def __init__(self, field: PolyharmonicSpline, num_cameras: int, target_xy: Tensor, mask: Tensor) -> None:
        pairs = field.centers.shape[0]
        if not isinstance(num_cameras, int) or num_cameras < 1 or pairs % num_cameras:
            raise ValueError(f"num_cameras must be a positive int dividing the batch {pairs}, got {num_cameras}")
        check_shape(target_xy, "target_xy", (pairs, "M", 2))
        check_shape(mask, "mask", tuple(target_xy.shape[:2]))
        self.field = field
        self.num_cameras = num_cameras
        self.target_xy = target_xy
        self.mask = mask
        self._visibility: dict[tuple[tuple[int, int], tuple[int, int]], Tensor] = {}

    @property
    def batch_size(self) -> int:
        return self.field.centers.shape[0] // self.num_cameras

    @property
    def valid(self) -> Tensor:
        """:math:`(B, K)` bool: whether the pair's fit was usable (a camera without 3 correspondences is not)."""
        return self.field.valid.view(self.batch_size, self.num_cameras)

    def __repr__(self) -> str:
        return f"RigField(batch={self.batch_size}, cameras={self.num_cameras}, field={self.field!r})"

    def camera(self, index: int) -> PolyharmonicSpline:
        """The field of camera ``index`` for every sample (batch ``B``), a plain spline (the spline part of a
        hybrid): for inspection, e.g. ``field.camera(k)(query_xy)``."""
        if not 0 <= index < self.num_cameras:
            raise IndexError(f"camera index {index} out of range for {self.num_cameras} cameras")
        spline = getattr(self.field, "spline", self.field)
        rows = slice(index, None, self.num_cameras)
        centers, weights, affine, offset, scale, valid = (t[rows] for t in spline.to_tensors())
        return PolyharmonicSpline(centers, weights, affine, offset, scale, order=spline.order, valid=valid)

    def visibility(self, level_size: tuple[int, int], frame_size: tuple[int, int]) -> Tensor:
        """:math:`(B, K, h, w)` bool: the feature pixels of a target level that each camera sees (module
        docstring): those its correspondences fall in, nowhere for a pair whose fit is invalid."""
        level_size = check_size(level_size, "level_size")
        frame_size = check_size(frame_size, "frame_size")
        key = (level_size, frame_size)
        if key not in self._visibility:
            seen = visibility_mask(self.target_xy, level_size, frame_size, self.mask) & self.field.valid[:, None, None]
            self._visibility[key] = seen.view(self.batch_size, self.num_cameras, *level_size)
        return self._visibility[key]


class RigWarp(nn.Module):
    """Fit and apply the warps of ``K`` cameras into one target frame in single batched calls (module docstring).

    Args:
        warp: the single-camera :class:`~fuseseg_geo.SplineWarp` to apply per (sample, camera) pair; or leave
            it out and pass its arguments (``num_control_points``, ``order``, ``mode``, ...) as keywords.

    Example:
        >>> import torch
        >>> rig_warp = RigWarp(num_control_points=5)
        >>> grid = torch.tensor([[0.0, 0.0], [8.0, 0.0], [0.0, 8.0], [8.0, 8.0], [4.0, 4.0]]) + 0.5
        >>> target = grid.expand(1, 2, -1, -1)  # (B, K, M, 2): two cameras see the same range pixels ...
        >>> source = torch.stack([2 * grid, 2 * grid + 1.0])[None]  # ... at other image positions
        >>> field = rig_warp.fit(target, source)
        >>> features = torch.rand(1, 2, 3, 32, 32)  # (B, K, C, h, w)
        >>> merged, visible = rig_warp(features, field, target_size=(8, 8), target_frame_size=(16, 16),
        ...                            source_frame_size=(32, 32))
        >>> merged.shape, visible.shape, visible.sum().item()
        (torch.Size([1, 3, 8, 8]), torch.Size([1, 2, 8, 8]), 10)
    """

    def __init__(self, warp: SplineWarp | None = None, **options: Any) -> None:
        super().__init__()
        if warp is not None and options:
            raise TypeError(f"pass a SplineWarp or its options, not both (got warp and {sorted(options)})")
        if warp is not None and not isinstance(warp, SplineWarp):
            raise TypeError(f"warp must be a SplineWarp, got {type(warp).__name__}")
        self.warp = warp if warp is not None else SplineWarp(**options)

    def fit(
        self,
        target_xy: Tensor,
        source_xy: Tensor,
        mask: Tensor | None = None,
        depth: Tensor | None = None,
        target_range: Tensor | None = None,
        pixel_scale: float | Tensor = 1.0,
    ) -> RigField:
        """Fit every (sample, camera) pair at once.

        Args:
            target_xy: :math:`(B, K, M, 2)` target-frame positions (range pixels) of each camera's correspondences.
            source_xy: :math:`(B, K, M, 2)` their positions in camera ``k``'s image.
            mask: :math:`(B, K, M)` bool, false for padding (ragged counts per camera).
            depth: :math:`(B, K, M)` camera depth, for ``occlusion="drop"``.
            target_range: :math:`(B, K, M)` LiDAR range, for ``sampler="edge_aware"``.
            pixel_scale: for ``occlusion="drop"``, a float or :math:`(B, K)` per camera (``f / 707``).

        Returns:
            the :class:`RigField`; a camera with fewer than 3 usable correspondences in a sample gets an invalid
            pair (zero features, visible nowhere in that sample, so left out of the merge).
        """
        check_shape(target_xy, "target_xy", ("B", "K", "M", 2))
        check_shape(source_xy, "source_xy", tuple(target_xy.shape))
        batch, cameras, num, _ = target_xy.shape
        pairs = batch * cameras
        given_mask = mask
        if mask is None:  # the field's visibility needs one; the fit takes None (its all-valid fast path)
            mask = torch.ones(batch, cameras, num, dtype=torch.bool, device=target_xy.device)
        check_shape(mask, "mask", (batch, cameras, num))
        extras: dict[str, Tensor | None] = {"depth": depth, "target_range": target_range}
        for name, extra in extras.items():
            if extra is not None:
                check_shape(extra, name, (batch, cameras, num))
                extras[name] = extra.reshape(pairs, num)
        if isinstance(pixel_scale, Tensor) and pixel_scale.ndim:
            check_shape(pixel_scale, "pixel_scale", (batch, cameras))
            pixel_scale = pixel_scale.reshape(pairs)
        flat_target = target_xy.reshape(pairs, num, 2)
        flat_mask = mask.reshape(pairs, num)
        field = self.warp.fit(
            flat_target,
            source_xy.reshape(pairs, num, 2),
            None if given_mask is None else flat_mask,
            depth=extras["depth"],
            target_range=extras["target_range"],
            pixel_scale=pixel_scale,
        )
        return RigField(field, cameras, flat_target, flat_mask)

    def warp_cameras(
        self,
        features: Tensor,
        field: RigField,
        *,
        target_size: tuple[int, int],
        target_frame_size: tuple[int, int],
        source_frame_size: tuple[int, int] | Sequence[tuple[int, int]],
    ) -> tuple[Tensor, Tensor]:
        """Each camera's features in the target frame, unmerged: ``(B, K, C, H', W')`` and the visibility
        ``(B, K, H', W')`` bool (arguments as :meth:`forward`)."""
        return self._warp(features, field, target_size, target_frame_size, source_frame_size, merge=False)

    def forward(
        self,
        features: Tensor,
        field: RigField,
        *,
        target_size: tuple[int, int],
        target_frame_size: tuple[int, int],
        source_frame_size: tuple[int, int] | Sequence[tuple[int, int]],
    ) -> tuple[Tensor, Tensor]:
        """Warp every camera's features into the target frame and merge them.

        Args:
            features: :math:`(B, K, C, h, w)` features of each camera, on the field's device (a level of an image
                backbone run on the ``B K`` images).
            field: the :class:`RigField` of :meth:`fit`.
            target_size: ``(H', W')`` of the target feature map.
            target_frame_size: ``(H_t, W_t)`` of the target frame (the range image).
            source_frame_size: ``(H_s, W_s)`` of the cameras' images, or one per camera (``K`` pairs).

        Returns:
            ``(features (B, C, H', W'), visibility (B, K, H', W') bool)``: the mean over the cameras that see each
            pixel (zero where none does), and which cameras see it (``visibility.any(1)``: where any does). A
            camera whose field is invalid in a sample sees no pixel of it (module docstring).
        """
        return self._warp(features, field, target_size, target_frame_size, source_frame_size, merge=True)

    def _warp(
        self,
        features: Tensor,
        field: RigField,
        target_size: tuple[int, int],
        target_frame_size: tuple[int, int],
        source_frame_size: tuple[int, int] | Sequence[tuple[int, int]],
        merge: bool,
    ) -> tuple[Tensor, Tensor]:
        if not isinstance(field, RigField):
            raise TypeError(f"field must be the RigField of RigWarp.fit, got {type(field).__name__}")
        batch, cameras = field.batch_size, field.num_cameras
        check_shape(features, "features", (batch, cameras, None, None, None))
        height, width = check_size(target_size, "target_size")
        frame = check_size(target_frame_size, "target_frame_size")
        flat = features.reshape(batch * cameras, *features.shape[2:])
        if flat.device != field.field.device:
            raise ValueError(f"features are on {flat.device} but the field on {field.field.device}")
        source_sizes = self._source_sizes(source_frame_size, cameras, batch, flat.device)
        positions = field.field.level_positions((height, width), frame)  # (B K, H' W', 2)
        visible = field.visibility((height, width), frame)  # (B, K, H', W')
        weight = None
        if merge:  # the mean's weights 1 / (cameras seeing the pixel), applied with the sampling mask in one pass
            seen = visible.to(positions.dtype)
            weight = (seen / seen.sum(1, keepdim=True).clamp_min(1.0)).reshape(batch * cameras, height * width)
        warped = _sample_at_positions(flat, positions, (height, width), source_sizes, field.field.valid, weight)
        warped = warped.view(batch, cameras, -1, height, width)
        return (warped.sum(1) if merge else warped), visible

    @staticmethod
    def _source_sizes(
        sizes: tuple[int, int] | Sequence[tuple[int, int]], cameras: int, batch: int, device: torch.device
    ) -> tuple[int, int] | Tensor:
        """One ``(H, W)``, or a ``(B K, 2)`` tensor when the cameras' sizes differ."""
        if isinstance(sizes, Sequence) and len(sizes) and all(isinstance(s, Sequence) for s in sizes):
            if len(sizes) != cameras:
                raise ValueError(f"source_frame_size must be one (H, W) or {cameras} of them, got {len(sizes)}")
            checked = [check_size(size, f"source_frame_size[{k}]") for k, size in enumerate(sizes)]
            if len(set(checked)) == 1:
                return checked[0]
            return torch.tensor(checked, device=device).repeat(batch, 1)
        return check_size(sizes, "source_frame_size")  # type: ignore[arg-type]
