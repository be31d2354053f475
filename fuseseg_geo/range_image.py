"""Range images of a LiDAR sweep: the beam-id image of FuseSeg / LaserNet and SqueezeSeg's spherical image.

Convention:
    Points are in the LiDAR frame, x forward, y left, z up; azimuth ``phi = atan2(y, x)`` (positive to the left),
    elevation ``atan2(z, hypot(x, y))``. Column 0 is the leftmost azimuth ``fov_deg[1]`` (+45 deg, the car's
    left, as SqueezeSeg), ``col = floor((fov_deg[1] - phi) / (fov_deg[1] - fov_deg[0]) * width)``. Row 0 is the
    top beam (``mode="beam"``) or the top zenith bin (``mode="spherical"``). A pixel ``(row, col)`` spans
    ``[col, col + 1) x [row, row + 1)`` of the range frame; its centre is ``(col + 0.5, row + 0.5)``.

    When several points fall into one pixel, the one whose azimuth is nearest the pixel's centre azimuth wins
    (docs/paper.md "LiDAR geometry"); ties go to the lower point index, so the winner never depends on scatter order.

    Points that are not finite or have zero range (sensors write (0, 0, 0) for "no return") get no pixel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from fuseseg_geo._checks import as_tensor
from fuseseg_geo.beams import beam_ids_from_scan_order, median_beam_elevations
from fuseseg_geo.sensors import SensorSpec

__all__ = ["RangeImage", "RangeProjector"]

CHANNELS = ("x", "y", "z", "range", "intensity")


@dataclass
class RangeImage:
    """A range image and the index maps between its pixels and the points of the sweep.

    Attributes:
        data: ``(5, H, W)`` float32 channels x, y, z, range, intensity; zero where empty.
        mask: ``(H, W)`` bool, true where a point is shown.
        index: ``(H, W)`` int64 index of the input point shown in each pixel, -1 where empty.
        pixel: ``(N, 2)`` int64 ``(row, col)`` of every input point, -1 for points outside the field of view
            (or not finite, or at the origin). Several points may share a pixel; only ``index`` says which won.
    """

    data: Tensor
    mask: Tensor
    index: Tensor
    pixel: Tensor

    @property
    def height(self) -> int:
        return int(self.data.shape[-2])

    @property
    def width(self) -> int:
        return int(self.data.shape[-1])

    @property
    def num_points(self) -> int:
        return int(self.pixel.shape[0])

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
        if values.shape[0] != self.num_points:
            raise ValueError(f"values must have one row per point ({self.num_points}), got {tuple(values.shape)}")
        index = self.index.to(values.device)
        picked = values[index.clamp_min(0)]  # (H, W) or (H, W, C)
        fill_t = torch.as_tensor(fill, dtype=values.dtype, device=values.device)
        if values.ndim == 1:
            return torch.where(index >= 0, picked, fill_t)
        return torch.where((index >= 0)[..., None], picked, fill_t).permute(2, 0, 1)

    def to(self, device: torch.device | str) -> RangeImage:
        return RangeImage(self.data.to(device), self.mask.to(device), self.index.to(device), self.pixel.to(device))


class RangeProjector:
    """Project a sweep onto a range image.

    Args:
        height: rows; in ``"beam"`` mode the number of beams of the sensor.
        width: azimuth bins over ``fov_deg``.
        fov_deg: ``(min, max)`` horizontal field of view in degrees (azimuth, positive left); ``(-180, 180)``
            is a full turn. Column 0 is ``max``.
        mode: ``"beam"`` (rows are beam ids, FuseSeg) or ``"spherical"`` (uniform elevation bins, SqueezeSeg).
        vertical_fov_deg: ``(min, max)`` elevation range for ``"spherical"`` mode; defaults to the HDL-64E's
            ``(-25.0, 2.0)`` as mounted in KITTI. Row 0 is ``max``.
        sensor: beam table used to validate recovered beam ids and to assign beams when ``beam_source="table"``.
        beam_source: where ``"beam"`` mode takes missing beam ids from: ``"scan_order"`` (KITTI ``.bin``
            order, :func:`beam_ids_from_scan_order`) or ``"table"`` (``sensor.assign_beams``, for re-ordered
            points).

    Example:
        >>> import torch
        >>> points = torch.tensor([[10.0, 0.0, -1.0, 0.5], [10.0, 5.0, -1.0, 0.2]])
        >>> image = RangeProjector(64, 512)(points, beam_ids=torch.tensor([40, 40]))
        >>> image.pixel.tolist()
        [[40, 256], [40, 104]]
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
    ) -> None:
        if mode not in ("beam", "spherical"):
            raise ValueError(f"mode must be 'beam' or 'spherical', got {mode!r}")
        if beam_source not in ("scan_order", "table"):
            raise ValueError(f"beam_source must be 'scan_order' or 'table', got {beam_source!r}")
        if not (isinstance(height, int) and height > 0 and isinstance(width, int) and width > 0):
            raise ValueError(f"height and width must be positive ints, got height={height!r}, width={width!r}")
        low, high = (float(v) for v in fov_deg)
        if not (-180.0 <= low < high <= 180.0):
            raise ValueError(f"fov_deg must be (min, max) with -180 <= min < max <= 180, got {fov_deg}")
        vlow, vhigh = (float(v) for v in vertical_fov_deg)
        if not (-90.0 <= vlow < vhigh <= 90.0):
            raise ValueError(f"vertical_fov_deg must be (min, max) with -90 <= min < max <= 90, got {vertical_fov_deg}")
        if sensor is None and mode == "beam":
            sensor = SensorSpec.hdl64e() if height == 64 else None
        if sensor is not None and mode == "beam" and sensor.num_beams != height:
            raise ValueError(f"sensor {sensor.name!r} has {sensor.num_beams} beams but height={height}")
        if beam_source == "table" and sensor is None:
            raise ValueError("beam_source='table' needs a sensor whose beam count equals height")
        self.height, self.width = height, width
        self.fov_deg = (low, high)
        self.vertical_fov_deg = (vlow, vhigh)
        self.mode = mode
        self.sensor = sensor
        self.beam_source = beam_source

    def __repr__(self) -> str:
        return (
            f"RangeProjector(height={self.height}, width={self.width}, fov_deg={self.fov_deg}, "
            f"mode={self.mode!r}, beam_source={self.beam_source!r})"
        )

    def __call__(self, points: Tensor | np.ndarray, beam_ids: Tensor | np.ndarray | None = None) -> RangeImage:
        """Project ``points`` ``(N, 4)`` (x, y, z, intensity) to a :class:`RangeImage`.

        Args:
            points: ``(N, 4)`` float tensor or array; ``(N, 3)`` is accepted and gives zero intensity.
            beam_ids: ``(N,)`` beam ids for ``"beam"`` mode; recovered per ``beam_source`` when missing.
                Ignored in ``"spherical"`` mode.

        Raises:
            ValueError: malformed input, or (``"beam"`` mode without ``beam_ids``) the scan order does not give
                ``height`` beams with decreasing elevations, as for shuffled or ego-motion corrected points.
        """
        pts = as_tensor(points, "points")
        if pts.ndim != 2 or pts.shape[1] not in (3, 4):
            raise ValueError(f"Invalid shape for points, expected Nx4 (x, y, z, intensity). Got {tuple(pts.shape)}")
        if not pts.is_floating_point():
            raise TypeError(f"points must be floating point, got {pts.dtype}")
        if pts.shape[1] == 3:
            pts = torch.cat([pts, pts.new_zeros(pts.shape[0], 1)], 1)
        xyz = pts[:, :3].to(torch.float64)
        rng = xyz.norm(dim=1)
        usable = torch.isfinite(xyz).all(1) & (rng > 0)

        azimuth = torch.atan2(xyz[:, 1], xyz[:, 0])
        low, high = (math.radians(v) for v in self.fov_deg)
        bins = (high - azimuth) / (high - low) * self.width
        col = torch.floor(bins)
        if self.fov_deg == (-180.0, 180.0):
            col = col.clamp_(0, self.width - 1)  # azimuth == -pi lands on the right edge of a full turn
        inside = usable & (col >= 0) & (col < self.width)
        # azimuth distance to the centre of the column, the tie-break of docs/paper.md ("nearest the pixel centre wins")
        centre_distance = (bins - col - 0.5).abs()

        if self.mode == "beam":
            row = self._beam_rows(pts, beam_ids)
        else:
            elevation = torch.atan2(xyz[:, 2], xyz[:, :2].norm(dim=1))
            vlow, vhigh = (math.radians(v) for v in self.vertical_fov_deg)
            row = torch.floor((vhigh - elevation) / (vhigh - vlow) * self.height).to(torch.int64)
        inside &= (row >= 0) & (row < self.height)

        col = torch.where(inside, col, torch.zeros_like(col)).to(torch.int64)
        row = torch.where(inside, row, torch.zeros_like(row))
        pixel = torch.where(
            inside[:, None], torch.stack([row, col], 1), torch.full_like(torch.stack([row, col], 1), -1)
        )

        index = self._winners(row, col, centre_distance, inside)
        shown = index >= 0
        picked = index.clamp_min(0).reshape(-1)
        channels = torch.stack([xyz[:, 0], xyz[:, 1], xyz[:, 2], rng, pts[:, 3].to(torch.float64)], 0)
        if channels.shape[1] == 0:  # an empty sweep: nothing to gather from
            channels = channels.new_zeros(5, 1)
        data = channels[:, picked].reshape(5, self.height, self.width)
        data = torch.where(shown, data, torch.zeros((), dtype=data.dtype, device=data.device)).to(torch.float32)
        return RangeImage(data=data, mask=shown, index=index, pixel=pixel)

    def _beam_rows(self, points: Tensor, beam_ids: Tensor | np.ndarray | None) -> Tensor:
        num = points.shape[0]
        if beam_ids is not None:
            ids = as_tensor(beam_ids, "beam_ids").to(points.device)
            if ids.shape != (num,):
                raise ValueError(f"Invalid shape for beam_ids, expected ({num},). Got {tuple(ids.shape)}")
            if ids.is_floating_point() or ids.dtype == torch.bool:
                raise TypeError(f"beam_ids must be an integer tensor, got {ids.dtype}")
            return ids.to(torch.int64)
        if num == 0:
            return torch.zeros(0, dtype=torch.int64, device=points.device)
        if self.beam_source == "table":
            assert self.sensor is not None
            return self.sensor.assign_beams(points)  # type: ignore[return-value]
        ids = beam_ids_from_scan_order(points)
        assert isinstance(ids, Tensor)
        self._check_scan_order(points, ids)
        return ids

    def _check_scan_order(self, points: Tensor, ids: Tensor) -> None:
        found = int(ids.max()) + 1
        if found != self.height:
            raise ValueError(
                f"points do not look like a sweep in scan order: the scan order gives {found} beams, expected "
                f"{self.height}. For shuffled or ego-motion corrected points pass beam_ids, or use "
                "RangeProjector(..., beam_source='table')."
            )
        medians = median_beam_elevations(points, ids)
        if not bool(np.all(medians[1:] < medians[:-1])):
            raise ValueError(
                "points do not look like a sweep in scan order: the median elevations of the recovered beams do "
                "not decrease from beam 0 (top) down. Pass beam_ids or use beam_source='table'."
            )

    def _winners(self, row: Tensor, col: Tensor, centre_distance: Tensor, inside: Tensor) -> Tensor:
        """``(H, W)`` index of the winning point per pixel, -1 where empty; deterministic (see module doc)."""
        index = torch.full((self.height * self.width,), -1, dtype=torch.int64, device=row.device)
        candidates = torch.nonzero(inside).squeeze(1)
        if candidates.numel():
            linear = row[candidates] * self.width + col[candidates]
            # Two stable sorts give the lexicographic order (pixel, distance, point index): the first point of
            # each pixel run wins. Scatter with repeated indices would leave the winner to write order.
            by_distance = torch.argsort(centre_distance[candidates], stable=True)
            by_pixel = by_distance[torch.argsort(linear[by_distance], stable=True)]
            sorted_linear = linear[by_pixel]
            first = torch.ones_like(sorted_linear, dtype=torch.bool)
            first[1:] = sorted_linear[1:] != sorted_linear[:-1]
            index[sorted_linear[first]] = candidates[by_pixel[first]]
        return index.reshape(self.height, self.width)
