"""Range images of a LiDAR sweep: the beam-id image of FuseSeg / LaserNet and SqueezeSeg's spherical image.

Convention:
    Azimuth ``phi = atan2(y, x) - azimuth_origin`` (positive to the left, wrapped to ``[-180, 180)`` deg), so that
    ``phi = 0`` is the sensor's forward direction whatever its frame: ``azimuth_origin_deg=0`` for x forward
    (KITTI: x forward, y left, z up), ``90`` for y forward (nuScenes: x right, y forward, z up). Elevation
    ``atan2(z, hypot(x, y))``. Column 0 is the leftmost azimuth ``fov_deg[1]`` (+45 deg, the car's left, as
    SqueezeSeg), ``col = floor((fov_deg[1] - phi) / (fov_deg[1] - fov_deg[0]) * width)``; the image centre is the
    middle of the field of view (forward for a symmetric one, in both frames). Row 0 is the top beam
    (``mode="beam"``) or the top zenith bin (``mode="spherical"``). A pixel ``(row, col)`` spans
    ``[col, col + 1) x [row, row + 1)`` of the range frame; its centre is ``(col + 0.5, row + 0.5)``.

    Beam rows come from, in this order: ``beam_ids`` passed to the call (the sensor's ring numbers, mapped to rows
    by ``sensor.rings``; the row itself without a sensor), the sensor's table (``beam_source="table"``), or
    KITTI's scan order (``beam_source="scan_order"``, :func:`~fuseseg_geo.beam_ids_from_scan_order`).

    When several points fall into one pixel, the one whose azimuth is nearest the pixel's centre azimuth wins
    (``winner="azimuth"``, docs/paper.md "LiDAR geometry"), or the closest return (``winner="range"``, the rule of
    lidar-bonnetal / semantic-kitti-api); ties go to the lower point index, so the winner never depends on scatter
    order.

    Points that are not finite or have zero range (sensors write (0, 0, 0) for "no return") get no pixel.

    Gradients: for points that require grad, ``data`` carries the gradient of the shown points' coordinates,
    range and intensity (each pixel is a copy of its point, so the gradient is that selection). Which point is
    shown where (``mask``, ``index``, ``pixel``) is piecewise constant in the points and has none.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor

from fuseseg_geo._checks import as_tensor, on_host
from fuseseg_geo.beams import scan_order_ids_from_xy
from fuseseg_geo.sensors import SensorSpec

__all__ = ["RangeImage", "RangeProjector"]

CHANNELS = ("x", "y", "z", "range", "intensity")

PointsInput = Tensor | np.ndarray | Sequence[Tensor | np.ndarray]

_CHECK_STRIDE = 4  # the scan-order check's median elevations use every 4th point (RangeProjector._check_scan_order)


@dataclass
class RangeImage:
    """A range image and the index maps between its pixels and the points of the sweep.

    Attributes:
        data: ``(5, H, W)`` float32 channels x, y, z, range, intensity; zero where empty.
        mask: ``(H, W)`` bool, true where a point is shown.
        index: ``(H, W)`` int64 index of the input point shown in each pixel, -1 where empty.
        pixel: ``(N, 2)`` int64 ``(row, col)`` of every input point, -1 for points outside the field of view
            (or not finite, or at the origin). Several points may share a pixel; only ``index`` says which won.
        lengths: None for one sweep. For a batch of ``B`` sweeps (:class:`RangeProjector` given several), the
            ``(B,)`` int64 point counts, and the fields above gain a leading ``B``: ``data (B, 5, H, W)``,
            ``mask`` / ``index`` ``(B, H, W)`` (indices into each sweep), ``pixel (B, N_max, 2)`` (-1 past a
            sweep's length). :meth:`unbind` gives the per-sweep images.
    """

    data: Tensor
    mask: Tensor
    index: Tensor
    pixel: Tensor
    lengths: Tensor | None = None

    @property
    def height(self) -> int:
        return int(self.data.shape[-2])

    @property
    def width(self) -> int:
        return int(self.data.shape[-1])

    @property
    def num_points(self) -> int:
        return int(self.pixel.shape[-2])

    @property
    def is_batched(self) -> bool:
        return self.lengths is not None

    def unbind(self) -> list[RangeImage]:
        """The per-sweep range images of a batch (a one-element list for a single image)."""
        if self.lengths is None:
            return [self]
        return [
            RangeImage(self.data[b], self.mask[b], self.index[b], self.pixel[b, : int(n)])
            for b, n in enumerate(self.lengths.tolist())
        ]

    def _single(self, method: str) -> None:
        if self.lengths is not None:
            raise ValueError(f"{method} works on one range image; call unbind() on a batch first")

    def pixels_to_points(self, values: Tensor, fill: float | int = -1) -> Tensor:
        """Give every point the value of its pixel (pixel predictions back to the whole sweep).

        A point that lost its pixel to another point still takes that pixel's value; points outside the field of
        view take ``fill``.

        Args:
            values: ``(H, W)`` or ``(C, H, W)`` per-pixel values (e.g. predicted classes).
            fill: value for points without a pixel.

        Returns:
            ``(N,)`` or ``(N, C)``, dtype of ``values``.
        """
        self._single("pixels_to_points")
        if values.shape[-2:] != self.mask.shape:
            raise ValueError(
                f"Invalid shape for values, expected (H, W) or (C, H, W) with (H, W) = {tuple(self.mask.shape)}. "
                f"Got {tuple(values.shape)}"
            )
        inside = self.pixel[:, 0] >= 0
        row = self.pixel[:, 0].clamp_min(0).to(values.device)
        col = self.pixel[:, 1].clamp_min(0).to(values.device)
        inside = inside.to(values.device)
        if values.ndim == 2:
            return torch.where(inside, values[row, col], torch.as_tensor(fill, dtype=values.dtype))
        out = values[:, row, col].transpose(0, 1)
        return torch.where(inside[:, None], out, torch.as_tensor(fill, dtype=values.dtype))

    def points_to_pixels(self, values: Tensor, fill: float | int = 0) -> Tensor:
        """Show per-point values in the image (point labels onto the range image).

        Args:
            values: ``(N,)`` or ``(N, C)`` per-point values.
            fill: value for empty pixels.

        Returns:
            ``(H, W)`` or ``(C, H, W)``: the value of the point shown in each pixel.
        """
        self._single("points_to_pixels")
        if values.shape[0] != self.num_points:
            raise ValueError(f"values must have one row per point ({self.num_points}), got {tuple(values.shape)}")
        index = self.index.to(values.device)
        picked = values[index.clamp_min(0)]  # (H, W) or (H, W, C)
        fill_t = torch.as_tensor(fill, dtype=values.dtype, device=values.device)
        if values.ndim == 1:
            return torch.where(index >= 0, picked, fill_t)
        return torch.where((index >= 0)[..., None], picked, fill_t).permute(2, 0, 1)

    def to(self, device: torch.device | str) -> RangeImage:
        lengths = None if self.lengths is None else self.lengths.to(device)
        return RangeImage(
            self.data.to(device), self.mask.to(device), self.index.to(device), self.pixel.to(device), lengths
        )


class RangeProjector:
    """Project a sweep (or a batch of sweeps) onto a range image.

    Args:
        height: rows; in ``"beam"`` mode the number of beams of the sensor.
        width: azimuth bins over ``fov_deg``.
        fov_deg: ``(min, max)`` horizontal field of view in degrees (azimuth from the forward direction, positive
            left); ``(-180.0, 180.0)`` is a full turn. Column 0 is ``max``.
        mode: ``"beam"`` (rows are beam ids, FuseSeg) or ``"spherical"`` (uniform elevation bins, SqueezeSeg).
        vertical_fov_deg: ``(min, max)`` elevation range for ``"spherical"`` mode; defaults to the HDL-64E's
            ``(-25.0, 2.0)`` as mounted in KITTI. Row 0 is ``max``.
        sensor: the beam table: maps ring numbers passed as ``beam_ids`` to rows (``sensor.rings``), validates
            their range, and assigns beams with ``beam_source="table"``. Never assumed from ``height``.
        beam_source: where ``"beam"`` mode takes rows from when the call passes no ``beam_ids``: ``"scan_order"``
            (KITTI ``.bin`` order, :func:`~fuseseg_geo.beam_ids_from_scan_order`) or ``"table"``
            (``sensor.assign_beams``, for re-ordered points; needs ``sensor``).
        azimuth_origin_deg: azimuth ``atan2(y, x)`` in degrees of the sensor's forward direction: 0 when x is
            forward (KITTI), 90 when y is forward (nuScenes).
        winner: which of the points in one pixel is shown: ``"azimuth"`` (nearest the pixel's centre azimuth) or
            ``"range"`` (the closest).

    Example:
        >>> import torch
        >>> points = torch.tensor([[10.0, 0.0, -1.0, 0.5], [10.0, 5.0, -1.0, 0.2]])
        >>> image = RangeProjector(64, 512)(points, beam_ids=torch.tensor([40, 40]))
        >>> image.pixel.tolist()
        [[40, 256], [40, 104]]
        >>> nuscenes = RangeProjector(32, 1024, (-180.0, 180.0), sensor=SensorSpec.nuscenes(), azimuth_origin_deg=90.0)
        >>> nuscenes(torch.tensor([[0.0, 10.0, -1.0, 0.0]]), beam_ids=torch.tensor([0])).pixel.tolist()  # ring 0
        [[31, 512]]
    """

    def __init__(
        self,
        height: int = 64,
        width: int = 512,
        fov_deg: tuple[float, float] = (-45.0, 45.0),
        mode: Literal["beam", "spherical"] = "beam",
        vertical_fov_deg: tuple[float, float] = (-25.0, 2.0),
        sensor: SensorSpec | None = None,
        beam_source: Literal["scan_order", "table"] = "scan_order",
        azimuth_origin_deg: float = 0.0,
        winner: Literal["azimuth", "range"] = "azimuth",
    ) -> None:
        if mode not in ("beam", "spherical"):
            raise ValueError(f"mode must be 'beam' or 'spherical', got {mode!r}")
        if beam_source not in ("scan_order", "table"):
            raise ValueError(f"beam_source must be 'scan_order' or 'table', got {beam_source!r}")
        if winner not in ("azimuth", "range"):
            raise ValueError(f"winner must be 'azimuth' or 'range', got {winner!r}")
        if not (isinstance(height, int) and height > 0 and isinstance(width, int) and width > 0):
            raise ValueError(f"height and width must be positive ints, got height={height!r}, width={width!r}")
        low, high = (float(v) for v in fov_deg)
        if not (-180.0 <= low < high <= 180.0):
            raise ValueError(f"fov_deg must be (min, max) with -180 <= min < max <= 180, got {fov_deg}")
        vlow, vhigh = (float(v) for v in vertical_fov_deg)
        if not (-90.0 <= vlow < vhigh <= 90.0):
            raise ValueError(f"vertical_fov_deg must be (min, max) with -90 <= min < max <= 90, got {vertical_fov_deg}")
        origin = float(azimuth_origin_deg)
        if not (math.isfinite(origin) and -360.0 <= origin <= 360.0):
            raise ValueError(f"azimuth_origin_deg must be a finite angle in [-360, 360], got {azimuth_origin_deg!r}")
        if sensor is not None and not isinstance(sensor, SensorSpec):
            raise TypeError(f"sensor must be a SensorSpec, got {type(sensor).__name__}")
        if sensor is not None and mode == "beam" and sensor.num_beams != height:
            raise ValueError(f"sensor {sensor.name!r} has {sensor.num_beams} beams but height={height}")
        if beam_source == "table" and sensor is None:
            raise ValueError(
                "beam_source='table' needs sensor= (e.g. SensorSpec.hdl64e() for KITTI): the projector never "
                "assumes a sensor from height"
            )
        self.height, self.width = height, width
        self.fov_deg = (low, high)
        self.vertical_fov_deg = (vlow, vhigh)
        self.mode = mode
        self.sensor = sensor
        self.beam_source = beam_source
        self.azimuth_origin_deg = origin
        self.winner = winner
        self._ring_to_row = None if sensor is None else sensor.ring_to_row()
        # A batch goes through one pass over all its sweeps on an accelerator, sweep by sweep on a CPU (the same
        # results; see _project_each). Tests set this to check the one-pass path on the CPU.
        self._one_pass = False

    def __repr__(self) -> str:
        sensor = None if self.sensor is None else self.sensor.name
        return (
            f"RangeProjector(height={self.height}, width={self.width}, fov_deg={self.fov_deg}, "
            f"mode={self.mode!r}, beam_source={self.beam_source!r}, sensor={sensor!r}, "
            f"azimuth_origin_deg={self.azimuth_origin_deg}, winner={self.winner!r})"
        )

    def __call__(
        self,
        points: PointsInput,
        beam_ids: Tensor | np.ndarray | Sequence[Tensor | np.ndarray] | None = None,
        lengths: Tensor | np.ndarray | Sequence[int] | None = None,
    ) -> RangeImage:
        """Project ``points`` to a :class:`RangeImage`.

        Args:
            points: one sweep ``(N, 4)`` (x, y, z, intensity; ``(N, 3)`` gives zero intensity), a list of ``B``
                sweeps, or a padded batch ``(B, N, 4)`` with ``lengths``; float tensors or arrays.
            beam_ids: ``(N,)`` integer ring numbers for ``"beam"`` mode (mapped to rows by the sensor's table;
                rows themselves without a sensor); -1 marks a point without a beam (no pixel). For a batch, a list
                of ``(N_b,)`` or a padded ``(B, N)``. Recovered per ``beam_source`` when missing; ignored in
                ``"spherical"`` mode.
            lengths: ``(B,)`` points per sweep of a padded batch (default: all ``N``).

        Returns:
            one :class:`RangeImage`, or for a batch a batched one (``lengths`` set; :meth:`RangeImage.unbind`),
            whose every sweep equals what the single call gives.

        Raises:
            ValueError: malformed input; ``beam_ids`` outside ``[-1, height)``; or (``"beam"`` mode from the scan
                order) a sweep whose scan order does not give ``height`` beams with decreasing elevations, as for
                shuffled or ego-motion corrected points.
        """
        batched = isinstance(points, (list, tuple)) or getattr(points, "ndim", 0) == 3
        if batched and not self._one_pass and _device_of(points).type == "cpu":
            sweeps = _split_points(points, lengths)
            id_parts = None
            if beam_ids is not None and self.mode == "beam":
                id_parts = _split_beam_ids(beam_ids, [s.shape[0] for s in sweeps])
            return self._project_each(sweeps, id_parts)
        flat, starts, counts, num_max = _flatten_points(points, lengths, batched)
        ids = None
        if beam_ids is not None and self.mode == "beam":
            ids = _flatten_beam_ids(beam_ids, counts, batched, flat.device)
        image = self._project(flat, starts, counts, ids)
        if not batched:
            return RangeImage(image.data[0], image.mask[0], image.index[0], image.pixel)
        return RangeImage(image.data, image.mask, image.index, _pad_pixels(image.pixel, counts, num_max), counts)

    # ------------------------------------------------------------------------------------------- core
    def _project(
        self,
        pts: Tensor,
        starts: Tensor,
        counts: Tensor,
        beam_ids: Tensor | None,
        out: tuple[Tensor, Tensor, Tensor, Tensor] | None = None,
    ) -> RangeImage:
        """One pass over ``B`` concatenated sweeps ``pts (T, 4)``: ``data`` / ``mask`` / ``index`` get a leading
        ``B`` (written into ``out`` when given), ``pixel`` stays ``(T, 2)``."""
        batch, total = int(counts.shape[0]), int(pts.shape[0])
        height, width = self.height, self.width
        device = pts.device
        spans = _spans(starts, counts)
        # Rows from the scan order need the whole sweep (a beam is a run of it), and so does their check; all
        # the rest is computed on the points that can fall into the field of view: a quarter of a sweep for
        # KITTI's front 90 deg.
        with torch.no_grad():  # rows and candidates are integer-valued: no graph for a sweep that requires grad
            scan_rows = self.mode == "beam" and beam_ids is None and self.beam_source == "scan_order"
            narrow = self._narrow_view()
            xy = _xy_planes(pts) if scan_rows or narrow else None  # what both whole-sweep passes read
            all_rows = self._all_rows(pts, xy, starts, spans, beam_ids) if self.mode == "beam" else None
            candidates = self._fov_candidates(xy) if narrow and xy is not None else None  # (K,) indices, None: all
        sub = pts if candidates is None else pts.index_select(0, candidates)
        num = int(sub.shape[0])
        if candidates is None:
            sub_spans = spans
        else:
            sub_starts = torch.searchsorted(candidates, starts)
            sub_spans = _spans(sub_starts, torch.diff(sub_starts, append=sub_starts.new_tensor([num])))

        xyz = sub[:, :3].to(torch.float64)
        x, y, z = xyz.unbind(1)
        rng = xyz.norm(dim=1)
        usable = torch.isfinite(rng) & (rng > 0)
        azimuth = torch.atan2(y, x)
        if self.azimuth_origin_deg:
            azimuth = torch.remainder(azimuth - math.radians(self.azimuth_origin_deg) + math.pi, 2 * math.pi) - math.pi
        low, high = (math.radians(v) for v in self.fov_deg)
        bins = (high - azimuth) / (high - low) * width
        col = torch.floor(bins)
        if self.fov_deg == (-180.0, 180.0):
            col = col.clamp_(0, width - 1)  # azimuth == -pi lands on the right edge of a full turn
        inside = usable & (col >= 0) & (col < width)

        if self.mode == "beam":
            if all_rows is None:  # the sensor's table, for the field of view's points only
                assert self.sensor is not None
                row = self.sensor.assign_beams(xyz)  # type: ignore[assignment]
            else:
                row = all_rows if candidates is None else all_rows.index_select(0, candidates)
        else:
            elevation = torch.atan2(z, torch.hypot(x, y))
            vlow, vhigh = (math.radians(v) for v in self.vertical_fov_deg)
            row = torch.floor((vhigh - elevation) / (vhigh - vlow) * height).to(torch.int64)
        inside &= (row >= 0) & (row < height)

        pixels = batch * height * width
        col_id = col.to(torch.int64)
        flat_pixel = row * width + col_id
        if batch > 1:  # offset each sweep into its own image, slice by slice (cheaper than a (T,) sweep-id pass)
            for b, (start, stop) in enumerate(sub_spans[1:], 1):
                flat_pixel[start:stop] += b * height * width
        linear = torch.where(inside, flat_pixel, torch.full_like(col_id, pixels))
        # "azimuth": the distance to the column's centre azimuth; "range": the return's range.
        key = (bins - col - 0.5).abs() if self.winner == "azimuth" else rng
        # The winner per pixel in two scatter passes (no sort): the smallest key, then the lowest index among the
        # points that reach it (candidates keep the sweep's order, so that is the lowest index of the sweep). A
        # plain scatter with repeated indices would leave the winner to write order.
        best = torch.full((pixels + 1,), math.inf, dtype=key.dtype, device=device)
        best.scatter_reduce_(0, linear, key, "amin")
        candidate = inside & (key == best[linear])
        winner = torch.full((pixels + 1,), num, dtype=torch.int64, device=device)
        winner.scatter_reduce_(
            0, torch.where(candidate, linear, linear.new_full((), pixels)), torch.arange(num, device=device), "amin"
        )
        winner = winner[:pixels]  # candidate index per pixel, `num` where empty

        # Gathers from tables with one extra "empty" entry at `num`: zeros for the data, -1 for the index.
        channels = torch.zeros(5, num + 1, dtype=torch.float32, device=device)
        channels[:3, :num] = sub[:, :3].T
        channels[3, :num] = rng
        if sub.shape[1] == 4:
            channels[4, :num] = sub[:, 3]
        local = torch.empty(num + 1, dtype=torch.int64, device=device)
        if candidates is None:
            torch.arange(num, out=local[:num])
        else:
            local[:num] = candidates
        local[num] = -1
        for (start, _), (sub_start, sub_stop) in zip(spans[1:], sub_spans[1:]):
            local[sub_start:sub_stop] -= start  # index within its own sweep
        if out is None:
            out = (
                torch.empty(batch, 5, height, width, dtype=torch.float32, device=device),
                torch.empty(batch, height, width, dtype=torch.bool, device=device),
                torch.empty(batch, height, width, dtype=torch.int64, device=device),
                torch.empty(total, 2, dtype=torch.int64, device=device),
            )
        data, mask, index, pixel = out
        if torch.is_grad_enabled() and channels.requires_grad:  # out= refuses autograd: one gather out of place
            data.copy_(channels.index_select(1, winner).view(5, batch, height, width).transpose(0, 1))
        else:  # channel by channel straight into (B, 5, H, W): no transposed copy of the batch
            for b, part in enumerate(winner.view(batch, height * width)):
                for c in range(5):
                    torch.index_select(channels[c], 0, part, out=data[b, c].view(-1))
        torch.lt(winner, num, out=mask.view(-1))
        torch.index_select(local, 0, winner, out=index.view(-1))
        if candidates is None:
            pixel.copy_(torch.stack([row, col_id], 1).masked_fill_(~inside[:, None], -1))
        elif on_host(pixel):  # numpy's two column scatters cost a third less than torch's index_copy_ of the pairs
            out_pixel, outside = pixel.numpy(), ~inside.numpy()
            out_pixel.fill(-1)
            for axis, value in enumerate((row.numpy(), col_id.numpy())):
                out_pixel[candidates.numpy(), axis] = np.where(outside, -1, value)
        else:
            pixel.fill_(-1).index_copy_(0, candidates, torch.stack([row, col_id], 1).masked_fill_(~inside[:, None], -1))
        return RangeImage(data=data, mask=mask, index=index, pixel=pixel)

    def _narrow_view(self) -> bool:
        """Whether the field of view is narrower than a half turn (with :meth:`_fov_candidates`' margin)."""
        low, high = (math.radians(v) for v in self.fov_deg)
        return (high - low) / 2 + 1e-3 < math.pi / 2 - 1e-2

    def _fov_candidates(self, xy: Tensor) -> Tensor:
        """Indices of the points that can fall into a field of view narrower than a half turn
        (:meth:`_narrow_view`), in order: a cheap, conservative test on the ``(2, T)`` planes x, y of the points (a
        margin of 1e-3 rad around the field of view, far beyond float32 rounding), before the float64 projection
        decides. Non-finite points are left out here (they get no pixel anyway)."""
        low, high = (math.radians(v) for v in self.fov_deg)
        half = (high - low) / 2 + 1e-3
        mid = (low + high) / 2 + math.radians(self.azimuth_origin_deg)
        if on_host(xy):
            with np.errstate(all="ignore"):  # inf and NaN coordinates fail the test silently, as in torch
                return torch.from_numpy(np.flatnonzero(_in_view(*xy.numpy(), mid, half)))
        return torch.nonzero(_in_view(*xy.unbind(0), mid, half)).squeeze(1)

    def _project_each(self, sweeps: list[Tensor], beam_ids: list[Tensor] | None) -> RangeImage:
        """A batch projected sweep by sweep into the batch's own buffers: on a CPU the per-sweep working set stays
        in cache, which one pass over the whole batch loses (its buffers grow B-fold); results are identical."""
        batch, height, width = len(sweeps), self.height, self.width
        device = sweeps[0].device
        lengths = [int(s.shape[0]) for s in sweeps]
        num_max = max(lengths)
        data = torch.empty(batch, 5, height, width, dtype=torch.float32, device=device)
        mask = torch.empty(batch, height, width, dtype=torch.bool, device=device)
        index = torch.empty(batch, height, width, dtype=torch.int64, device=device)
        pixel = torch.empty((batch, num_max, 2), dtype=torch.int64, device=device)
        zero = torch.zeros(1, dtype=torch.int64, device=device)
        for b, (sweep, n) in enumerate(zip(sweeps, lengths)):
            ids = None if beam_ids is None else beam_ids[b]
            count = torch.tensor([n], dtype=torch.int64, device=device)
            buffers = (data[b : b + 1], mask[b : b + 1], index[b : b + 1], pixel[b, :n])
            try:
                self._project(sweep, zero, count, ids, out=buffers)
            except ValueError as error:
                raise ValueError(f"sweep {b}: {error}") from None
            pixel[b, n:] = -1
        return RangeImage(data, mask, index, pixel, torch.tensor(lengths, dtype=torch.int64, device=device))

    def _all_rows(
        self, pts: Tensor, xy: Tensor | None, starts: Tensor, spans: list[tuple[int, int]], beam_ids: Tensor | None
    ) -> Tensor | None:
        """``(T,)`` beam rows of every point from ``beam_ids`` or the scan order (from the ``(2, T)`` planes
        ``xy``); ``None`` for the sensor's table (assigned later, to the field of view's points only)."""
        if beam_ids is not None:
            return self._rows_from_ids(beam_ids)
        if pts.shape[0] == 0:
            return torch.zeros(0, dtype=torch.int64, device=pts.device)
        if self.beam_source == "table":
            return None
        assert xy is not None  # computed for the scan order by _project
        ids = scan_order_ids_from_xy(xy[0], xy[1], starts)
        self._check_scan_order(pts, ids, spans)
        return ids

    def _rows_from_ids(self, ids: Tensor) -> Tensor:
        if ids.numel():
            low, high = int(ids.min()), int(ids.max())
            if low < -1 or high >= self.height:
                sensor = self.sensor
                what = f"the {self.height} rings of sensor {sensor.name!r}" if sensor else f"{self.height} rows"
                raise ValueError(
                    f"beam_ids hold values {low}..{high}, outside {what} (0..{self.height - 1}, or -1 for no beam)"
                )
        if self._ring_to_row is None or self.sensor is None or self.sensor.rings is None:
            return ids
        lookup = torch.cat([self._ring_to_row, self._ring_to_row.new_full((1,), -1)]).to(ids.device)
        return lookup[torch.where(ids < 0, torch.full_like(ids, self.height), ids)]

    def _check_scan_order(self, pts: Tensor, ids: Tensor, spans: list[tuple[int, int]]) -> None:
        batch, height = len(spans), self.height
        # Scan-order ids never decrease within a sweep: a sweep's beam count is its last id + 1.
        ends = [max(stop - 1, 0) for _, stop in spans]
        last = ids.numpy()[ends].tolist() if on_host(ids) else ids[torch.tensor(ends, device=ids.device)].tolist()
        for b, ((start, stop), top) in enumerate(zip(spans, last)):
            beams = top + 1
            if stop > start and beams != height:
                where = f"sweep {b}: " if batch > 1 else ""
                raise ValueError(
                    f"{where}points do not look like a sweep in scan order: the scan order gives {beams} beams, "
                    f"expected {height}. For shuffled or ego-motion corrected points pass beam_ids, or use "
                    "RangeProjector(..., sensor=..., beam_source='table')."
                )
        # Median elevation per (sweep, beam), compared through z |z| / (x^2 + y^2) = tan(elevation) |tan(elevation)|:
        # a monotone map, so the medians keep their order (torch's median is an element, the lower middle one),
        # without an atan2 or a square root per point. Points without a return (0 / 0) and NaN points give NaN,
        # which nanmedian skips; a point at infinity gives what it gives, one value among a beam's thousands.
        # Scan-order ids never decrease within a sweep, so the groups are contiguous runs: a padded
        # (groups, longest run) table and one nanmedian, no sort of the sweep.
        # The medians are taken over every _CHECK_STRIDE-th point: a KITTI beam holds ~2000, and a quarter of them
        # orders the beams as surely at a quarter of the cost (the step is a plausibility test, not a measurement).
        xyz = pts[::_CHECK_STRIDE, :3]
        if xyz.dtype not in (torch.float32, torch.float64):
            xyz = xyz.float()
        group = ids.clone() if batch > 1 else ids
        for b, (start, stop) in enumerate(spans[1:], 1):
            group[start:stop] += b * height
        group = group[::_CHECK_STRIDE]
        if on_host(xyz):
            table = _run_table_host(xyz.detach().numpy(), group.numpy(), batch * height)
        else:
            x, y, z = xyz.unbind(1)
            slope = z * z.abs() / (x * x + y * y)
            sizes = torch.bincount(group, minlength=batch * height).tolist()
            table = torch.nn.utils.rnn.pad_sequence(list(slope.split(sizes)), batch_first=True, padding_value=math.nan)
        # The (B, height) medians go to the host for the verdict (read there anyway): numpy's ops on them cost a
        # microsecond each, torch's several.
        medians = table.nanmedian(dim=1).values.reshape(batch, height).cpu().numpy()
        step = medians[:, 1:] < medians[:, :-1]
        bad = ~(step | np.isnan(medians[:, 1:]) | np.isnan(medians[:, :-1])).all(1)
        if bad.any():
            b = int(np.flatnonzero(bad)[0])
            where = f"sweep {b}: " if batch > 1 else ""
            raise ValueError(
                f"{where}points do not look like a sweep in scan order: the median elevations of the recovered beams "
                "do not decrease from beam 0 (top) down. Pass beam_ids or use sensor=... with beam_source='table'."
            )


def _in_view(x: Any, y: Any, mid: float, half: float) -> Any:
    """Whether points (x, y arrays or tensors alike) lie within ``half`` of the azimuth ``mid`` (radians, < 90 deg)."""
    if mid == 0.0:  # KITTI's front view: the frame is the sensor's
        forward, across = x, y
    else:
        cos_mid, sin_mid = math.cos(mid), math.sin(mid)
        forward, across = x * cos_mid + y * sin_mid, y * cos_mid - x * sin_mid
    # >= keeps the points on the z axis (forward = across = 0), whose azimuth is a convention of atan2
    return (forward >= 0) & (abs(across) <= forward * math.tan(half))


def _run_table_host(xyz: np.ndarray, group: np.ndarray, groups: int) -> Tensor:
    """The scan-order check's ``(groups, longest run)`` table of ``z |z| / (x^2 + y^2)`` on the host, NaN-padded:
    row g holds the run of points whose non-decreasing ``group`` is g. numpy computes the slopes on contiguous
    planes (one transposed copy; each pass over a strided column would cost several times a contiguous one) and
    fills each row with one slice copy (pad_sequence's per-run tensors cost more than the fill)."""
    x, y, z = np.ascontiguousarray(xyz.T)
    # IEEE results without warnings, as torch gives them: 0 / 0 (no return) is the NaN that nanmedian skips, and an
    # absurd coordinate overflows to inf
    with np.errstate(all="ignore"):
        slope = z * np.abs(z) / (x * x + y * y)
    bounds = np.searchsorted(group, np.arange(groups + 1)).tolist()  # group is sorted: each run's first index
    longest = max(b - a for a, b in itertools.pairwise(bounds))
    table = np.full((groups, longest), np.nan, dtype=slope.dtype)
    for g, (a, b) in enumerate(itertools.pairwise(bounds)):
        table[g, : b - a] = slope[a:b]
    return torch.from_numpy(table)


def _xy_planes(pts: Tensor) -> Tensor:
    """``(2, T)`` contiguous x and y of ``(T, C)`` points (float32 or float64) for the passes over the whole sweep
    (scan order, field of view): a column of the row-major points is strided, and each of those passes over it
    costs several times one over a contiguous plane. On the host numpy makes the copy (half the cost of torch's
    transposed copy); half types are widened, exactly, to float32 (numpy has no bfloat16)."""
    xy = pts[:, :2].detach()
    if xy.dtype not in (torch.float32, torch.float64):
        xy = xy.float()
    if on_host(xy):
        return torch.from_numpy(np.ascontiguousarray(xy.numpy().T))
    return xy.T.contiguous()


def _flatten_points(
    points: PointsInput, lengths: Tensor | np.ndarray | Sequence[int] | None, batched: bool
) -> tuple[Tensor, Tensor, Tensor, int]:
    """``(T, 4)`` concatenated points, ``(B,)`` start offsets, ``(B,)`` counts and the longest sweep's length."""
    if batched:
        sweeps = _split_points(points, lengths)  # a list's or a padded batch's checks, in one place
        dtype = torch.promote_types(sweeps[0].dtype, torch.float32)
        for s in sweeps[1:]:
            dtype = torch.promote_types(dtype, s.dtype)
        flat = torch.cat([s.to(dtype) for s in sweeps], 0) if len(sweeps) > 1 else sweeps[0]
        counts = torch.tensor([s.shape[0] for s in sweeps], dtype=torch.int64, device=flat.device)
    else:
        flat = _check_points(as_tensor(points, "points"), "points")
        counts = torch.tensor([flat.shape[0]], dtype=torch.int64, device=flat.device)
    if flat.shape[1] == 3:
        flat = torch.cat([flat, flat.new_zeros(flat.shape[0], 1)], 1)
    starts = torch.cumsum(counts, 0) - counts
    return flat, starts, counts, int(counts.max())


def _device_of(points: PointsInput) -> torch.device:
    first = points[0] if isinstance(points, (list, tuple)) and points else points
    return first.device if isinstance(first, Tensor) else torch.device("cpu")


def _split_points(points: PointsInput, lengths: Tensor | np.ndarray | Sequence[int] | None) -> list[Tensor]:
    """The sweeps of a list or a padded batch as ``(N_b, C)`` tensors (views, no copy), checked."""
    if isinstance(points, (list, tuple)):
        if lengths is not None:
            raise ValueError("lengths is for a padded (B, N, 4) batch; a list of sweeps gives its own lengths")
        if not points:
            raise ValueError("points must hold at least one sweep, got an empty list")
        sweeps = [_check_points(as_tensor(p, f"points[{i}]"), f"points[{i}]") for i, p in enumerate(points)]
        devices = {s.device for s in sweeps}
        if len(devices) > 1:
            raise ValueError(f"the sweeps of points must share one device, got {devices}")
        return sweeps
    pts = as_tensor(points, "points")
    if pts.shape[-1] not in (3, 4):
        raise ValueError(f"Invalid shape for points, expected BxNx4 (x, y, z, intensity). Got {tuple(pts.shape)}")
    if pts.shape[0] == 0:
        raise ValueError("points must hold at least one sweep, got a batch of 0")
    _check_points(pts[0], "points")
    batch, num = pts.shape[:2]
    if lengths is None:
        counts = [num] * batch
    elif isinstance(lengths, Tensor):  # on any device: np.asarray cannot read a CUDA tensor
        counts = [int(n) for n in lengths.reshape(-1).tolist()]
    else:
        counts = [int(n) for n in np.asarray(lengths).reshape(-1)]
    if len(counts) != batch or any(n < 0 or n > num for n in counts):
        raise ValueError(f"lengths must be ({batch},) counts in [0, {num}], got {counts}")
    return [pts[b, :n] for b, n in enumerate(counts)]


def _split_beam_ids(beam_ids: Tensor | np.ndarray | Sequence[Tensor | np.ndarray], lengths: list[int]) -> list[Tensor]:
    if isinstance(beam_ids, (list, tuple)):
        if len(beam_ids) != len(lengths):
            raise ValueError(f"beam_ids must be a list of one (N_b,) array per sweep ({len(lengths)})")
        return [_check_ids(as_tensor(v, f"beam_ids[{i}]"), f"beam_ids[{i}]", n) for i, (v, n) in
                enumerate(zip(beam_ids, lengths))]  # fmt: skip
    ids = as_tensor(beam_ids, "beam_ids")
    if ids.ndim != 2 or ids.shape[0] != len(lengths) or ids.shape[1] < max(lengths, default=0):
        raise ValueError(
            f"Invalid shape for beam_ids, expected ({len(lengths)}, N) like points. Got {tuple(ids.shape)}"
        )
    return [_check_ids(ids[b, :n], "beam_ids", n) for b, n in enumerate(lengths)]


def _check_points(pts: Tensor, name: str) -> Tensor:
    if pts.ndim != 2 or pts.shape[1] not in (3, 4):
        raise ValueError(f"Invalid shape for {name}, expected Nx4 (x, y, z, intensity). Got {tuple(pts.shape)}")
    if not pts.is_floating_point():
        raise TypeError(f"{name} must be floating point, got {pts.dtype}")
    return pts


def _flatten_beam_ids(
    beam_ids: Tensor | np.ndarray | Sequence[Tensor | np.ndarray],
    counts: Tensor,
    batched: bool,
    device: torch.device,
) -> Tensor:
    """``(T,)`` int64 beam ids of the concatenated sweeps, checked like the points they belong to."""
    lengths = counts.tolist()
    if not batched:
        if isinstance(beam_ids, (list, tuple)):
            raise ValueError(f"beam_ids must be one ({lengths[0]},) array for one sweep, got a list")
        return _check_ids(as_tensor(beam_ids, "beam_ids"), "beam_ids", lengths[0]).to(device)
    parts = [part.to(device) for part in _split_beam_ids(beam_ids, lengths)]
    return torch.cat(parts) if len(parts) > 1 else parts[0]


def _check_ids(ids: Tensor, name: str, num: int) -> Tensor:
    if ids.shape != (num,):
        raise ValueError(f"Invalid shape for {name}, expected ({num},). Got {tuple(ids.shape)}")
    if ids.is_floating_point() or ids.is_complex() or ids.dtype == torch.bool:
        raise TypeError(f"{name} must be an integer tensor, got {ids.dtype}")
    return ids.to(torch.int64)


def _spans(starts: Tensor, counts: Tensor) -> list[tuple[int, int]]:
    """``[(start, stop)]`` of each sweep in the concatenation, as Python ints."""
    return [(a, a + n) for a, n in zip(starts.tolist(), counts.tolist())]


def _pad_pixels(pixel: Tensor, counts: Tensor, num_max: int) -> Tensor:
    batch = int(counts.shape[0])
    out = torch.empty((batch, num_max, 2), dtype=torch.int64, device=pixel.device)
    start = 0
    for b, n in enumerate(counts.tolist()):  # slice copies: a boolean-mask scatter costs more than the loop
        out[b, :n] = pixel[start : start + n]
        out[b, n:] = -1
        start += n
    return out
