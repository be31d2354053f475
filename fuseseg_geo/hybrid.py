r"""The exact-where-known warp: the correspondences' own positions where they are dense, the spline elsewhere.

A range pixel's image position depends on its range as well as on its range-frame position (the camera-LiDAR
parallax, several pixels at a few metres), so no spline of the range-frame position alone can reproduce it: the
paper's 48-point spline is off by 3.4 px at the median. But every correspondence *is* an exact sample of the warp.
:class:`HybridField` keeps them in a dense target-frame grid and uses them wherever they are present, with the
spline as the fallback (holes, outside the image) and as the carrier of the local corrections.

Algorithm, for a target feature map of size ``(h, w)`` over a target frame of size ``(H, W)`` (a FuseSeg level:
``(64, 512 / s)`` for stride ``s``; the input resolution is ``s = 1``):

1. At fit: every correspondence falls into target pixel ``(floor(y), floor(x))``. ``exact`` ``(B, 2, H, W)`` holds
   the mean source position of the correspondences in each pixel and ``coverage`` ``(B, 1, H, W)`` is 1 where
   there is one, 0 elsewhere.
2. Per level, each feature pixel averages its footprint (``adaptive_avg_pool2d``; the ``s``-wide footprint when
   ``s`` divides the frame): ``a`` = covered share of its target pixels, ``X`` = mean exact position over the
   covered ones. With the spline's value ``S`` at the feature pixel's centre, ``a (X - S)`` is its own residual.
3. Fill: the residuals of the neighbouring feature pixels, averaged with the 3 x 5 kernel :data:`FILL_KERNEL`
   (normalised convolution, weighted by their ``a``), give ``R_nbr`` and a trust ``b = min(1, support / (FILL_TRUST
   * sum(FILL_KERNEL)))`` that falls to 0 where the neighbourhood holds no correspondence.
4. Position: ``P = S + a (X - S) + (1 - a) b R_nbr = a X + (1 - a) (S + b R_nbr)``. Each target pixel of the
   footprint contributes its exact position if it holds a correspondence, else the spline corrected by the
   neighbourhood's residual; far from any correspondence ``P = S``. So a fully covered feature pixel gets exactly the
   mean position of the range pixels it covers, coverage fading out blends into the spline without a seam (the
   residual decays over one to two feature pixels), and the spline's global smoothness is never imposed where the
   data say otherwise.

At the input resolution (``s = 1``) a pixel with a correspondence gets its exact position and one without (a
hole, or a correspondence held out in cross-validation) gets the spline plus its neighbours' residual: a local
interpolation of the exact positions. :meth:`HybridField.positions` evaluates that map at arbitrary target points
(the spline at the point plus the residual of the pixel it falls in).

The kernel is wider along the rows because a range image's columns are about twice as dense in the camera image
as its beams (KITTI: 2.2 px vs 4 to 6 px), and a beam's neighbours along its row lie on the same scan line; the
rows above and below carry a little weight, so that a gap along a row still gets support.

Compatibility: a :class:`HybridField` is a :class:`~fuseseg_geo.PolyharmonicSpline` whose positions are the
hybrid's: calling it, :meth:`~HybridField.positions` and :meth:`~HybridField.level_positions` (what
:class:`~fuseseg_geo.SplineWarp` uses) all give the exact-where-known positions, so code that takes a spline gets
the hybrid. :attr:`HybridField.spline` is the spline part alone. The exported tensor layout
(:meth:`~fuseseg_geo.PolyharmonicSpline.to_tensors`) and kornia's (``to_kornia``) cannot hold the exact positions:
a hybrid field refuses both.

Cost (the algorithm is unchanged, only where the work happens): the fit stores the correspondences, and a level's
footprint means come straight from them, without the dense grid: each correspondence adds its source position and 1,
weighted by one over the correspondences in its target pixel, to its footprint's bin (a FuseSeg level's footprint is
found from the pixel's linear index by a shift), and the coarser levels of a chain sum the finer one's blocks. The
fill's 3 x 5 correlation runs as shifted slices. ``exact`` and ``coverage`` are built on first access, and levels
that do not divide the frame pool them adaptively. On the real KITTI frame at B = 8 this is about four times
cheaper than the dense grid (``benchmarks/test_bench_warp_modes.py``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor

from fuseseg_geo._checks import check_shape
from fuseseg_geo.frames import feature_pixel_centres
from fuseseg_geo.spline import PolyharmonicSpline

__all__ = ["FILL_KERNEL", "FILL_TRUST", "HybridField"]

#: Neighbour weights of the fill, rows x columns of feature pixels (the centre row's middle entry is the pixel's
#: own, which only counts for partly covered pixels).
FILL_KERNEL: tuple[tuple[float, ...], ...] = (
    (0.1, 0.1, 0.1, 0.1, 0.1),
    (1.0, 2.0, 2.0, 2.0, 1.0),
    (0.1, 0.1, 0.1, 0.1, 0.1),
)
#: Share of the kernel's weight that must be covered for the fill to be trusted fully (step 3).
FILL_TRUST = 0.25
# Both picked on the bundled KITTI frames among six kernels (rows only, up to a third of the weight on the rows
# above and below) and trusts 0.5 / 0.25 / 0.1: the held-out median at N = 48 spread over 0.33-0.59 px, the strides
# moved by < 0.05 px (experiments/warp_cross_validation.md).


def _block_mean(grid: Tensor, level_size: tuple[int, int]) -> Tensor:
    """Means of a ``(B, C, H, W)`` grid over the equal blocks of a level that divides it.

    Strided slices added up: for the small factors of a level chain several times faster on CPU than
    ``avg_pool2d`` or a reshaped mean.
    """
    (height, width), (rows, cols) = grid.shape[-2:], level_size
    step_r, step_c = height // rows, width // cols
    if step_r == step_c == 1:
        return grid
    parts = [grid[..., i::step_r, j::step_c] for i in range(step_r) for j in range(step_c)]
    total = parts[0] + parts[1]
    for part in parts[2:]:
        total = total.add_(part)
    return total.div_(step_r * step_c)


def _floor_div(values: Tensor, divisor: int) -> Tensor:
    """``values // divisor`` for non-negative integers; a shift for powers of two (6x faster on CPU)."""
    if divisor & (divisor - 1) == 0:
        return values >> (divisor.bit_length() - 1)
    return torch.div(values, divisor, rounding_mode="floor")


def _box_coefficients(row: tuple[float, ...]) -> tuple[float, ...] | None:
    """A symmetric row of odd length as a sum of centred boxes of widths 1, 3, 5, ...: ``c_k = w_k - w_(k + 1)``,
    ``w_k`` the weight at offset ``k`` from the centre (``(1, 2, 2, 2, 1)`` is the 3-box plus the 5-box); None
    for any other row."""
    if len(row) % 2 == 0 or tuple(reversed(row)) != row:
        return None
    outer = (*row[len(row) // 2 :], 0.0)
    return tuple(outer[k] - outer[k + 1] for k in range(len(outer) - 1))


_FILL_BOXES = [_box_coefficients(row) for row in FILL_KERNEL]
_KERNEL_SUM = float(sum(map(sum, FILL_KERNEL)))


def _fill_sums(stacked: Tensor) -> Tensor:
    """Zero-padded correlation of every channel of ``(B, C, h, w)`` with :data:`FILL_KERNEL`.

    A grouped ``conv2d`` is slow on CPU for a 3 x 5 filter on 3 channels; with symmetric kernel rows this runs as
    shifted slices instead (2.5x faster): centred horizontal box sums, each kernel row a combination of them
    (:func:`_box_coefficients`), the slices of equal coefficient summed before they are scaled, in place (on CPU
    every fresh level-sized temporary costs page faults). For :data:`FILL_KERNEL` nine passes over the level.
    """
    kernel_h, kernel_w = len(FILL_KERNEL), len(FILL_KERNEL[0])
    if any(coefficients is None for coefficients in _FILL_BOXES):
        kernel = torch.tensor(FILL_KERNEL, dtype=stacked.dtype, device=stacked.device)
        channels = stacked.shape[1]
        padding = (kernel_h // 2, kernel_w // 2)
        return F.conv2d(stacked, kernel.expand(channels, 1, -1, -1), padding=padding, groups=channels)
    height, width = stacked.shape[-2:]
    reach = kernel_w // 2
    padded = F.pad(stacked, (reach, reach, kernel_h // 2, kernel_h // 2))
    boxes = [padded[..., reach : reach + width]]  # widths 1, 3, 5, ...: each the previous plus two slices
    for r in range(1, reach + 1):
        box = padded[..., reach - r : reach - r + width] + padded[..., reach + r : reach + r + width]
        boxes.append(box.add_(boxes[-1]))
    terms: dict[float, list[Tensor]] = {}  # coefficient -> the box slices (row offsets) it multiplies
    for offset, coefficients in enumerate(_FILL_BOXES):
        assert coefficients is not None
        for k, c in enumerate(coefficients):
            if c != 0.0:
                terms.setdefault(c, []).append(boxes[k][..., offset : offset + height, :])
    (first_c, first), *rest = terms.items()
    total = first[0] + first[1] if len(first) > 1 else first[0].clone()
    for part in first[2:]:
        total.add_(part)
    if first_c != 1.0:
        total.mul_(first_c)
    for c, parts in rest:
        for part in parts:
            total.add_(part, alpha=c)
    return total


class _Correspondences(NamedTuple):
    target_xy: Tensor  # (B, M, 2)
    source_xy: Tensor  # (B, M, 2)
    mask: Tensor | None  # (B, M)


class _Bins(NamedTuple):
    """The correspondences binned into one frame's pixels."""

    linear: Tensor  # (B, M) int64 pixel y W + x; H W (an extra bin) for those outside the frame or masked
    weight: Tensor | None  # (B, M): 1 / (correspondences in the pixel); None when every pixel holds at most one


def _cells(target_xy: Tensor, mask: Tensor | None) -> tuple[Tensor, Tensor, tuple[int, int]]:
    """Target pixels ``(B, M, 2)`` (0 where not usable), usability ``(B, M)`` and the extent ``(H, W)`` of the grid
    :attr:`HybridField.exact` spans."""
    cell = target_xy.detach().floor()
    # minimum() propagates NaN and NaN >= 0 is false: one test drops non-finite and negative positions.
    valid = torch.minimum(cell[..., 0], cell[..., 1]) >= 0
    valid = valid if mask is None else valid & mask
    cell = torch.where(valid[..., None], cell, 0.0)
    if target_xy.shape[1] and bool(valid.any()):
        return cell, valid, (int(cell[..., 1].max()) + 1, int(cell[..., 0].max()) + 1)
    return cell, valid, (1, 1)


class HybridField(PolyharmonicSpline):
    """A fitted spline plus the exact source positions of the correspondences (module docstring).

    :class:`~fuseseg_geo.SplineWarp` with ``mode="hybrid"`` builds one; so does the constructor, its one
    construction path. Calling the field, :meth:`positions` and :meth:`level_positions` give the exact-where-known
    positions; :attr:`spline` is the spline part alone.

    Args:
        spline: the fitted spline (target frame -> source frame).
        target_xy: :math:`(B, M, 2)` target-frame positions of the correspondences (e.g. range-pixel centres).
        source_xy: :math:`(B, M, 2)` their source-frame positions.
        mask: :math:`(B, M)` bool, false for entries to leave out (padding, dropped occlusions).

    The field keeps copies of the correspondences (it bins them lazily per level and frame, so a caller reusing its
    buffers in place must not change it) and builds :attr:`exact` and :attr:`coverage` on first access (the levels
    do not need them). Their grid spans ``[0, floor(max x) + 1) x [0, floor(max y) + 1)`` of the valid target
    positions, shared by the batch; correspondences at negative positions stay out of it (the spline still covers
    them).

    Example:
        >>> import torch
        >>> from fuseseg_geo import SplineWarp
        >>> target = torch.tensor([[[0.5, 0.5], [3.5, 0.5], [0.5, 3.5], [3.5, 3.5], [1.5, 1.5]]])
        >>> source = 2 * target
        >>> source[0, 4] += 1.0  # one position the spline (fitted on the four corners) cannot know
        >>> field = SplineWarp(num_control_points=4, mode="hybrid").fit(target, source)
        >>> field(torch.tensor([[[1.5, 1.5]]])).tolist()  # exact where known
        [[[4.0, 4.0]]]
        >>> field.spline(torch.tensor([[[1.5, 1.5]]])).round(decimals=3).tolist()  # the spline part alone
        [[[3.0, 3.0]]]
    """

    def __init__(
        self, spline: PolyharmonicSpline, target_xy: Tensor, source_xy: Tensor, mask: Tensor | None = None
    ) -> None:
        if not isinstance(spline, PolyharmonicSpline) or isinstance(spline, HybridField):
            raise TypeError(f"spline must be a fitted PolyharmonicSpline, got {type(spline).__name__}")
        check_shape(target_xy, "target_xy", (spline.centers.shape[0], "M", 2))
        check_shape(source_xy, "source_xy", tuple(target_xy.shape))
        if mask is not None:
            check_shape(mask, "mask", tuple(target_xy.shape[:2]))
        super().__init__(*spline.to_tensors()[:5], order=spline.order, valid=spline.valid)
        # Copies (clone keeps autograd): the field must not change when the caller reuses its buffers in place.
        self._correspondences = _Correspondences(
            target_xy.clone(), source_xy.clone(), None if mask is None else mask.clone()
        )
        self._exact: Tensor | None = None
        self._coverage: Tensor | None = None
        self._bins: dict[tuple[int, int], _Bins] = {}
        self._grids: dict[tuple[tuple[int, int], torch.dtype], dict[tuple[int, int], Tensor]] = {}

    @property
    def correspondences(self) -> tuple[Tensor, Tensor, Tensor | None]:
        """``(target_xy, source_xy, mask)`` as given to the constructor (the field's copies)."""
        return tuple(self._correspondences)  # type: ignore[return-value]

    @property
    def exact(self) -> Tensor:
        """:math:`(B, 2, H, W)` mean source position of the correspondences in each target pixel, 0 elsewhere."""
        if self._exact is None:
            self._build_grid()
        assert self._exact is not None
        return self._exact

    @property
    def coverage(self) -> Tensor:
        """:math:`(B, 1, H, W)` 1 where a target pixel holds a correspondence, 0 elsewhere."""
        if self._coverage is None:
            self._build_grid()
        assert self._coverage is not None
        return self._coverage

    def _extent(self) -> tuple[int, int]:
        """``(H, W)`` of :attr:`exact`, without building it."""
        return _cells(self._correspondences.target_xy, self._correspondences.mask)[2]

    def __repr__(self) -> str:
        batch, num, _ = self.centers.shape
        height, width = self._extent()
        return f"HybridField(order={self.order}, batch={batch}, centers={num}, grid={height}x{width})"

    @classmethod
    def fit(cls, *args: object, **kwargs: object) -> PolyharmonicSpline:  # type: ignore[override]
        raise TypeError(
            "HybridField is built from a fitted spline and its correspondences: HybridField(spline, target_xy, "
            "source_xy, mask), or SplineWarp(mode='hybrid').fit"
        )

    @classmethod
    def from_kornia(cls, *args: object, **kwargs: object) -> PolyharmonicSpline:  # type: ignore[override]
        raise TypeError("a kornia spline has no correspondences: use PolyharmonicSpline.from_kornia")

    @property
    def spline(self) -> PolyharmonicSpline:
        """The spline part as a plain :class:`PolyharmonicSpline` (shares the tensors)."""
        return PolyharmonicSpline(*super().to_tensors()[:5], order=self.order, valid=self.valid)

    def to_tensors(self) -> tuple[Tensor, ...]:
        """Refused: the exported layout holds the spline only, not the exact positions (use ``.spline.to_tensors()``
        for the spline part, knowing that it is not this field)."""
        raise TypeError(
            "HybridField.to_tensors: the tensor layout holds a spline, not the hybrid's exact positions; use "
            "field.spline.to_tensors() for the spline part alone"
        )

    def to_kornia(self) -> tuple[Tensor, Tensor, Tensor]:
        raise TypeError("a HybridField is not a thin-plate spline: use field.spline.to_kornia() for its spline part")

    def _replace(self, convert: Callable[[Tensor], Tensor]) -> HybridField:
        target_xy, source_xy, mask = self._correspondences
        return HybridField(
            self.spline._replace(convert),
            convert(target_xy),
            convert(source_xy),
            None if mask is None else convert(mask),
        )

    def __call__(self, queries: Tensor) -> Tensor:
        """The exact-where-known positions at ``queries`` ``(B, Q, 2)``: :meth:`positions`."""
        return self.positions(queries)

    def _build_grid(self) -> None:
        """:attr:`exact` and :attr:`coverage` from the correspondences."""
        assert self._correspondences is not None
        target_xy, source_xy, mask = self._correspondences
        batch = target_xy.shape[0]
        cell, valid, (height, width) = _cells(target_xy, mask)
        linear = (cell[..., 1] * width + cell[..., 0]).to(torch.int64)  # (B, M)
        # One scatter into a 3-channel buffer: position sums and counts.
        rows = torch.cat([source_xy, torch.ones_like(source_xy[..., :1])], -1)
        if not bool(valid.all()):
            rows = torch.where(valid[..., None], rows, 0.0)  # NaN padding must not reach the sums
        stacked = source_xy.new_zeros(batch, 3, height * width).scatter_add(
            2, linear[:, None].expand(-1, 3, -1), rows.transpose(1, 2)
        )
        counts = stacked[:, 2:]
        # mean position and coverage (1 where a pixel holds a correspondence); out of place, for autograd
        stacked = torch.cat([stacked[:, :2] / counts.clamp_min(1.0), counts.clamp_max(1.0)], 1)
        stacked = stacked.reshape(batch, 3, height, width)
        self._exact, self._coverage = stacked[:, :2], stacked[:, 2:]

    def _frame_bins(self, frame_size: tuple[int, int]) -> _Bins:
        """The correspondences' pixels in a frame ``[0, W) x [0, H)`` (cached per frame)."""
        if frame_size in self._bins:
            return self._bins[frame_size]
        assert self._correspondences is not None
        target_xy, source_xy, mask = self._correspondences
        height, width = frame_size
        x, y = target_xy.detach().unbind(-1)
        cols, rows = target_xy.detach().floor().unbind(-1)  # one pass: 2x faster than the strided columns'
        if cols.dtype != torch.float64 and (cols.dtype != torch.float32 or height * width >= 2**24):
            cols, rows = cols.double(), rows.double()  # whole numbers are exact below 2^24 in float32
        linear = torch.add(cols, rows, alpha=width)
        # NaN, inf, negative and masked positions are outside (floor(x) < W iff x < W). Usually all are inside: two
        # reductions (NaN fails them) cost half the elementwise test. A traced graph takes every step without the
        # shortcuts (they read values on the host); a weight of exactly 1 changes no sum.
        tracing = torch.compiler.is_compiling()
        bounds = not tracing
        if x.numel() and not tracing:
            (x_low, x_high), (y_low, y_high) = torch.aminmax(x), torch.aminmax(y)
            bounds = float(x_low) >= 0 and float(x_high) < width and float(y_low) >= 0 and float(y_high) < height
        if tracing or not (bounds and (mask is None or bool(mask.all()))):
            inside = (x >= 0) & (x < width) & (y >= 0) & (y < height)
            linear = torch.where(inside if mask is None else inside & mask, linear, float(height * width))
        linear = linear.to(torch.int64)
        weight = None
        # Range-image correspondences come row-major, one per pixel: strictly increasing pixels prove it cheaply.
        if tracing or not bool((linear[:, 1:] > linear[:, :-1]).all()):
            counts = source_xy.new_zeros(linear.shape[0], height * width + 1)
            counts.scatter_add_(1, linear, torch.ones((), dtype=counts.dtype, device=counts.device).expand_as(linear))
            if tracing or bool((counts[:, :-1] > 1).any()):
                weight = 1.0 / counts.gather(1, linear)
        self._bins[frame_size] = bins = _Bins(linear, weight)
        return bins

    def _scatter(self, level_size: tuple[int, int], frame_size: tuple[int, int], dtype: torch.dtype) -> Tensor:
        """Footprint means ``(B, 3, h, w)`` of a level that divides the frame, straight from the correspondences."""
        assert self._correspondences is not None
        (height, width), (rows, cols) = frame_size, level_size
        step_r, step_c = height // rows, width // cols
        linear, weight = self._frame_bins(frame_size)
        # The pixel index y W + x becomes the footprint index (y // step_r) cols + x // step_c, and the extra bin
        # H W becomes rows cols: W = cols step_c, so dividing by step_c leaves y cols + x // step_c.
        if step_c > 1:
            linear = _floor_div(linear, step_c)
        if step_r > 1:
            linear = _floor_div(linear, cols * step_r) * cols + (linear - _floor_div(linear, cols) * cols)
        source = self._correspondences.source_xy.to(dtype)
        batch, num, _ = source.shape
        sums = source.new_zeros(batch, 3, rows * cols + 1)
        positions = source if weight is None else source * weight[..., None].to(dtype)
        sums[:, :2].scatter_add_(2, linear[:, None].expand(-1, 2, -1), positions.transpose(1, 2))
        share = torch.ones((), dtype=dtype, device=source.device).expand(batch, num) if weight is None else weight
        sums[:, 2].scatter_add_(1, linear, share.to(dtype))
        return (sums[..., :-1] / (step_r * step_c)).view(batch, 3, rows, cols)

    def _pooled(self, level_size: tuple[int, int], frame_size: tuple[int, int], dtype: torch.dtype) -> Tensor:
        """``[exact; coverage]`` averaged over the level's footprints, ``(B, 3, h, w)``.

        Cached per frame size and level (the levels of one forward pass share the work): a level that divides the
        frame is pooled from the smallest cached level it divides (the mean of equal-sized bins' means is the bins'
        mean), else binned from the correspondences; one that does not divide the frame pools the frame-resolution
        grid adaptively. The field's tensors are not expected to change after the fit.
        """
        cache = self._grids.setdefault((frame_size, dtype), {})
        if level_size in cache:
            return cache[level_size]
        (height, width), (rows, cols) = frame_size, level_size
        if height % rows == 0 and width % cols == 0:
            finer = [
                size
                for size in cache
                if size[0] % rows == 0 and size[1] % cols == 0 and height % size[0] == 0 and width % size[1] == 0
            ]
            if finer:
                pooled = _block_mean(cache[min(finer, key=lambda size: size[0] * size[1])], level_size)
            else:
                pooled = self._scatter(level_size, frame_size, dtype)
        else:
            pooled = F.adaptive_avg_pool2d(self._pooled(frame_size, frame_size, dtype), level_size)
        cache[level_size] = pooled
        return pooled

    def _level(
        self, level_size: tuple[int, int], frame_size: tuple[int, int], lattice: bool = True
    ) -> tuple[Tensor, Tensor]:
        """Spline ``S`` at the level's pixel centres and the hybrid residual ``P - S``, both ``(B, 2, h, w)``.

        ``lattice``: ``S`` from the spline's grid evaluation (separable distances; the feature maps), else from its
        general evaluation, which :meth:`positions` adds back at arbitrary points: the two round differently, and
        the residual must cancel the very ``S`` it is added to for the positions to be exact where known.
        """
        height, width = level_size
        batch = self.centers.shape[0]
        dtype, device = self.weights.dtype, self.weights.device
        pooled = self._pooled(level_size, frame_size, dtype)  # a X and a; exact is 0 where uncovered
        own_sum, share = pooled[:, :2], pooled[:, 2:]  # a X and a of the module docstring
        if lattice:
            spline = PolyharmonicSpline._level_positions(self, level_size, frame_size)
        else:
            spline = self._evaluate(feature_pixel_centres(level_size, frame_size, device, dtype).expand(batch, -1, -1))
        # (B, Q, 2) to (B, 2, h, w): without autograd a free view of the evaluation's (B, 2, Q) buffer
        spline = spline.transpose(1, 2).reshape(batch, 2, height, width)
        own = torch.addcmul(own_sum, share, spline, value=-1.0)  # a (X - S)
        support = _fill_sums(torch.cat([own, share], 1))
        # (1 - a) b R_nbr with b = min(1, s / (FILL_TRUST sum(K))) and R_nbr = support / s (s: the support's share
        # channel) is (1 - a) support / max(s, FILL_TRUST sum(K)): one (B, 1, h, w) factor, no division by s (where
        # s is 0 the support is 0 too).
        gain = (1.0 - share) / support[:, 2:].clamp_min(FILL_TRUST * _KERNEL_SUM)
        return spline, own.addcmul_(gain, support[:, :2])  # in place: own is not needed any more

    def level_positions(self, level_size: tuple[int, int], frame_size: tuple[int, int]) -> Tensor:
        """Source positions ``(B, h * w, 2)`` of the pixel centres of a target feature map, row-major.

        Args:
            level_size: ``(h, w)`` of the target feature map.
            frame_size: ``(H, W)`` of the target frame the grid lives in (FuseSeg: ``(64, 512)``). A frame that
                ``level_size`` does not divide gets adaptive-average-pooling footprints (pixel ``j`` averages
                target pixels ``floor(j W / w)`` to ``ceil((j + 1) W / w) - 1``); a grid smaller than the frame is
                zero-padded (no coverage), a larger one cropped.

        Cached per size as :meth:`PolyharmonicSpline.level_positions`; 0 for invalid samples.
        """
        return super().level_positions(level_size, frame_size)

    def _level_positions(self, level_size: tuple[int, int], frame_size: tuple[int, int]) -> Tensor:
        spline, residual = self._level(level_size, frame_size)
        positions = residual.add_(spline).flatten(2).transpose(1, 2)  # in place: the residual is a fresh tensor
        return positions.mul_(self.valid[:, None, None].to(positions.dtype))

    def positions(self, query_xy: Tensor) -> Tensor:
        """Source positions ``(B, Q, 2)`` of arbitrary target points ``(B, Q, 2)``: the spline at the point plus the
        input-resolution residual of the target pixel it falls in (none outside the grid); 0 for invalid samples."""
        check_shape(query_xy, "query_xy", (self.centers.shape[0], "Q", 2))
        # The fill reaches half a kernel beyond the last correspondence: extend the grid by that much.
        grid_h, grid_w = self._extent()
        height, width = grid_h + len(FILL_KERNEL) // 2, grid_w + len(FILL_KERNEL[0]) // 2
        _, residual = self._level((height, width), (height, width), lattice=False)  # (B, 2, H, W)
        spline = self._evaluate(query_xy, "query_xy")
        cell = query_xy.detach().floor()
        inside = (cell[..., 0] >= 0) & (cell[..., 0] < width) & (cell[..., 1] >= 0) & (cell[..., 1] < height)
        linear = torch.where(inside, cell[..., 1] * width + cell[..., 0], 0.0).to(torch.int64)  # (B, Q)
        picked = residual.flatten(2).gather(2, linear[:, None].expand(-1, 2, -1)).transpose(1, 2)
        positions = spline + picked * inside[..., None].to(picked.dtype)
        return positions * self.valid[:, None, None].to(positions.dtype)
