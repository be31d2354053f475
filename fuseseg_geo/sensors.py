"""Spinning LiDAR sensors as per-beam tables of inclination and height.

Convention:
    Beam ``b`` (0 = top beam) leaves the sensor at height ``heights_m[b]`` above the sensor origin with the
    inclination ``inclinations_deg[b]``, so a return at horizontal distance ``rho = hypot(x, y)`` has
    ``z = h_b + rho * tan(incl_b)``. The height matters: the HDL-64E's lasers sit 0.12-0.21 m above the origin, so
    ``atan2(z, rho)`` alone spreads 1-2.4 degrees within one beam near the sensor and mixes neighbouring beams.
    A point belongs to the beam minimising ``|incl_b - atan2(z - h_b, rho)|``.

    Rows and rings: the table lists beams top to bottom (row 0 = top beam, as in a range image); ``rings[row]`` is
    the sensor's own ring number of that row, for sensors whose point clouds carry a ring column in another order
    (nuScenes' HDL-32E numbers its rings from the bottom). Without ``rings`` the ring number is the row.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from fuseseg_geo._checks import numpy_xyz

__all__ = ["SensorSpec"]

# Fitted on the two bundled KITTI object frames (000000, 000001) with `SensorSpec.fit` on the scan-order beam ids
# (least squares per beam with one outlier-rejection pass). Agrees with RangeDet's published KITTI table within
# 1.2 mm and 0.012 deg; assigns 99.9996% of the bundled points to their scan-order beam.
_KITTI_HDL64E_INCLINATIONS = (
    1.9367, 1.5739, 1.3048, 0.8716, 0.5788, 0.1806, -0.0888, -0.4518, -0.8031, -1.2012, -1.4939, -1.8332,
    -2.2075, -2.5466, -2.8738, -3.2359, -3.5393, -3.9358, -4.2155, -4.5881, -4.9138, -5.2507, -5.6106, -5.9583,
    -6.3289, -6.6757, -6.9990, -7.2872, -7.6787, -8.0580, -8.3104, -8.7115, -9.0259, -9.5732, -10.0625,
    -10.4708, -10.9570, -11.5992, -12.1150, -12.5620, -13.0408, -13.4846, -14.0485, -14.5976, -15.1888,
    -15.6570, -16.1767, -16.5541, -17.1877, -17.7296, -18.3231, -18.7976, -19.3203, -19.7363, -20.2226,
    -20.7886, -21.3179, -21.9351, -22.4378, -22.8562, -23.3225, -23.9715, -24.5062, -24.9991,
)  # fmt: skip
_KITTI_HDL64E_HEIGHTS = (
    0.2091, 0.2086, 0.2083, 0.2077, 0.2073, 0.2068, 0.2065, 0.2060, 0.2056, 0.2051, 0.2048, 0.2044, 0.2039,
    0.2036, 0.2032, 0.2028, 0.2025, 0.2021, 0.2018, 0.2015, 0.2011, 0.2008, 0.2005, 0.2001, 0.1998, 0.1995,
    0.1992, 0.1990, 0.1986, 0.1984, 0.1981, 0.1978, 0.1258, 0.1254, 0.1251, 0.1248, 0.1244, 0.1240, 0.1236,
    0.1232, 0.1229, 0.1226, 0.1223, 0.1219, 0.1215, 0.1213, 0.1209, 0.1207, 0.1204, 0.1199, 0.1196, 0.1194,
    0.1191, 0.1188, 0.1186, 0.1183, 0.1179, 0.1176, 0.1174, 0.1171, 0.1169, 0.1166, 0.1163, 0.1160,
)  # fmt: skip

_OS1_64_ALTITUDES = (
    16.611, 16.084, 15.557, 15.029, 14.502, 13.975, 13.447, 12.920, 12.393, 11.865, 11.338, 10.811, 10.283, 9.756,
    9.229, 8.701, 8.174, 7.646, 7.119, 6.592, 6.064, 5.537, 5.010, 4.482, 3.955, 3.428, 2.900, 2.373, 1.846, 1.318,
    0.791, 0.264, -0.264, -0.791, -1.318, -1.846, -2.373, -2.900, -3.428, -3.955, -4.482, -5.010, -5.537, -6.064,
    -6.592, -7.119, -7.646, -8.174, -8.701, -9.229, -9.756, -10.283, -10.811, -11.338, -11.865, -12.393, -12.920,
    -13.447, -13.975, -14.502, -15.029, -15.557, -16.084, -16.611,
)  # fmt: skip


@dataclass(frozen=True)
class SensorSpec:
    """A spinning LiDAR as a table of beams, top to bottom.

    Args:
        name: human-readable sensor name.
        inclinations_deg: ``(num_beams,)`` beam inclinations in degrees, strictly decreasing (top beam first).
        heights_m: ``(num_beams,)`` height of each beam's origin above the sensor origin, in metres.
        rings: ``(num_beams,)`` the sensor's ring number of each row (a permutation of ``0 .. num_beams - 1``), or
            None when ring numbers are rows.

    Example:
        >>> spec = SensorSpec.hdl64e()
        >>> spec.num_beams, round(spec.inclinations_deg[0], 2), round(spec.inclinations_deg[-1], 2)
        (64, 1.94, -25.0)
    """

    name: str
    inclinations_deg: tuple[float, ...]
    heights_m: tuple[float, ...]
    rings: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        incl = np.asarray(self.inclinations_deg, dtype=np.float64)
        heights = np.asarray(self.heights_m, dtype=np.float64)
        if incl.ndim != 1 or incl.size == 0:
            raise ValueError(f"inclinations_deg must be a non-empty 1-D sequence, got shape {incl.shape}")
        if heights.shape != incl.shape:
            raise ValueError(f"heights_m must have one entry per beam ({incl.size}), got shape {heights.shape}")
        if not (np.isfinite(incl).all() and np.isfinite(heights).all()):
            raise ValueError(f"SensorSpec {self.name!r}: inclinations and heights must be finite")
        if incl.size > 1 and not np.all(np.diff(incl) < 0):
            raise ValueError(f"SensorSpec {self.name!r}: inclinations_deg must be strictly decreasing (top beam first)")
        object.__setattr__(self, "inclinations_deg", tuple(float(v) for v in incl))
        object.__setattr__(self, "heights_m", tuple(float(v) for v in heights))
        if self.rings is not None:
            rings = tuple(int(r) for r in self.rings)
            if sorted(rings) != list(range(incl.size)):
                raise ValueError(
                    f"SensorSpec {self.name!r}: rings must be a permutation of 0..{incl.size - 1} (one ring number "
                    f"per row), got {list(self.rings)}"
                )
            object.__setattr__(self, "rings", None if rings == tuple(range(incl.size)) else rings)

    @property
    def num_beams(self) -> int:
        return len(self.inclinations_deg)

    def ring_to_row(self) -> Tensor:
        """``(num_beams,)`` int64: the range-image row of each ring number (the inverse of ``rings``)."""
        if self.rings is None:
            return torch.arange(self.num_beams, dtype=torch.int64)
        rows = torch.empty(self.num_beams, dtype=torch.int64)
        rows[torch.tensor(self.rings)] = torch.arange(self.num_beams)
        return rows

    # ----------------------------------------------------------------------------------------------- presets
    @classmethod
    def hdl64e(cls) -> SensorSpec:
        """Velodyne HDL-64E as mounted in KITTI, fitted on the bundled KITTI frames (see module source)."""
        return cls("Velodyne HDL-64E (KITTI)", _KITTI_HDL64E_INCLINATIONS, _KITTI_HDL64E_HEIGHTS)

    @classmethod
    def vlp16(cls) -> SensorSpec:
        """Velodyne VLP-16 (Puck): VLP-16 User Manual, table 9-1 (= velodyne driver ``VLP16db.yaml``).

        Vertical angles +15..-15 deg in 2 deg steps; the manual's vertical correction (mm) is the beam height.
        """
        incl = tuple(float(a) for a in range(15, -16, -2))
        offsets_mm = (-11.2, -9.7, -8.1, -6.6, -5.1, -3.7, -2.2, -0.7, 0.7, 2.2, 3.7, 5.1, 6.6, 8.1, 9.7, 11.2)
        return cls("Velodyne VLP-16", incl, tuple(v / 1000.0 for v in offsets_mm))

    @classmethod
    def vlp32c(cls) -> SensorSpec:
        """Velodyne VLP-32C (Ultra Puck): VLP-32C User Manual, table 9-6 (= VeloView ``VLP-32C.yaml``).

        The manual lists no vertical offsets (the driver's ``vert_offset_correction`` is 0): heights are zero.
        """
        incl = (
            15.0, 10.333, 7.0, 4.667, 3.333, 2.333, 1.667, 1.333, 1.0, 0.667, 0.333, 0.0, -0.333, -0.667, -1.0,
            -1.333, -1.667, -2.0, -2.333, -2.667, -3.0, -3.333, -3.667, -4.0, -4.667, -5.333, -6.148, -7.254,
            -8.843, -11.31, -15.639, -25.0,
        )  # fmt: skip
        return cls("Velodyne VLP-32C", incl, (0.0,) * len(incl))

    @classmethod
    def os1_64(cls) -> SensorSpec:
        """Ouster OS1-64 (Gen 1): nominal ``beam_altitude_angles`` of ouster-sdk (``os1_util.cpp``).

        The nominal table spans +16.611 to -16.611 deg in uniform 0.527 deg steps; Ouster's beams share one
        origin on the sensor axis (``lidar_origin_to_beam_origin`` is radial, not vertical): heights are zero.
        Real units carry their own calibrated ``beam_altitude_angles``: fit or pass those for best results.
        """
        return cls("Ouster OS1-64", _OS1_64_ALTITUDES, (0.0,) * len(_OS1_64_ALTITUDES))

    @classmethod
    def nuscenes(cls) -> SensorSpec:
        """nuScenes' LIDAR_TOP, a Velodyne HDL-32E: 32 beams from +10.67 to -30.67 deg in 4/3 deg steps
        (HDL-32E User's Manual, vertical angles), heights zero (one origin).

        nuScenes' ring column numbers the beams from the *bottom* (ring 0 is -30.67 deg): ``rings`` maps row 0 (top)
        to ring 31. On the bundled nuScenes sweep the median elevation of every ring lies within 0.1 deg of its
        table row (see tests/geo/test_sensors.py).
        """
        incl = tuple(round(10.0 + 2.0 / 3.0 - k * 4.0 / 3.0, 4) for k in range(32))
        return cls("Velodyne HDL-32E (nuScenes)", incl, (0.0,) * 32, tuple(range(31, -1, -1)))

    # --------------------------------------------------------------------------------------------- fitting
    @classmethod
    def fit(
        cls,
        points: Tensor | np.ndarray,
        beam_ids: Tensor | np.ndarray,
        name: str = "fitted",
        num_beams: int | None = None,
        fit_heights: bool = True,
    ) -> SensorSpec:
        r"""Fit a beam table from a sweep whose beam ids are known (from the scan order, or a ring column).

        The fitted rows are the beams sorted top to bottom; when the ids are not already in that order (a ring
        column numbered from the bottom, or in firing order) the table records them as ``rings``.
        Per beam, least squares of ``z = h_b + rho * tan(incl_b)``, then one refit on the points whose residual
        is below three median absolute residuals (+2 cm), which removes the few returns that the scan-order rule
        attributes to a neighbouring beam at its start or end.

        Args:
            points: :math:`(N, C)`, :math:`C \ge 3`, columns x, y, z.
            beam_ids: :math:`(N,)` integer beam (ring) ids in ``[0, num_beams)``.
            name: the name of the fitted sensor.
            num_beams: number of beams; defaults to ``max(beam_ids) + 1``.
            fit_heights: fit each beam's height; False gives zero heights and the median elevation as the
                inclination, for sensors whose beams share one origin or sweeps where a beam sees little else than
                flat ground at one distance (nuScenes' lower beams), which leaves height and inclination unresolved.
                Where the fitted heights order the beams otherwise than their median elevations do (such an
                unresolved beam; the order a range image's rows are checked against), the table is fitted without
                heights instead, with a warning naming the beams.

        Raises:
            ValueError: ids outside ``[0, num_beams)``, a beam with fewer than 2 finite points, or two beams with
                the same fitted inclination.
        """
        # Lists are welcome here (a table typed by hand): numpy_xyz itself takes tensors and arrays only.
        xyz = numpy_xyz(points if isinstance(points, (Tensor, np.ndarray)) else np.asarray(points))
        ids = beam_ids.detach().cpu().numpy() if isinstance(beam_ids, Tensor) else np.asarray(beam_ids)
        if ids.shape != (xyz.shape[0],):
            raise ValueError(f"Invalid shape for beam_ids, expected ({xyz.shape[0]},). Got {ids.shape}")
        if ids.dtype.kind not in "iu":
            raise TypeError(f"beam_ids must be integers, got dtype {ids.dtype}")
        num_beams = int(ids.max()) + 1 if num_beams is None and ids.size else (num_beams or 0)
        if ids.size and (ids.min() < 0 or ids.max() >= num_beams):
            raise ValueError(f"beam_ids must lie in [0, {num_beams}), got values {int(ids.min())}..{int(ids.max())}")
        rho = np.hypot(xyz[:, 0], xyz[:, 1])
        finite = np.isfinite(xyz).all(1) & (rho > 0)
        incl, heights, medians = [], [], []
        for b in range(num_beams):
            sel = finite & (ids == b)
            if sel.sum() < 2:
                raise ValueError(f"beam {b} has {int(sel.sum())} finite points; at least 2 are needed to fit it")
            medians.append(float(np.degrees(np.median(np.arctan2(xyz[sel, 2], rho[sel])))))
            if not fit_heights:
                heights.append(0.0)
                incl.append(medians[-1])
                continue
            design = np.stack([np.ones(sel.sum()), rho[sel]], 1)
            coef = np.linalg.lstsq(design, xyz[sel, 2], rcond=None)[0]
            resid = np.abs(xyz[sel, 2] - design @ coef)
            keep = resid < 3 * np.median(resid) + 0.02
            if keep.sum() >= 2:
                coef = np.linalg.lstsq(design[keep], xyz[sel, 2][keep], rcond=None)[0]
            heights.append(float(coef[0]))
            incl.append(float(np.degrees(np.arctan(coef[1]))))
        order = np.argsort(-np.asarray(incl), kind="stable")  # rows top to bottom
        by_median = np.argsort(-np.asarray(medians), kind="stable")
        if fit_heights and not np.array_equal(order, by_median):
            moved = sorted(int(b) for b, m in zip(order, by_median) if b != m)
            warnings.warn(
                f"SensorSpec.fit: the fitted heights order beams {moved} otherwise than their median elevations "
                "(a beam that sees little else than flat ground leaves its height and inclination unresolved); "
                "the table is fitted without heights",
                UserWarning,
                stacklevel=2,
            )
            incl, heights, order = medians, [0.0] * num_beams, by_median
        return cls(
            name,
            tuple(incl[i] for i in order),
            tuple(heights[i] for i in order),
            tuple(int(i) for i in order),
        )

    def assign_beams(self, points: Tensor | np.ndarray) -> Tensor | np.ndarray:
        r"""Beam id of every point from the table (for points that carry no scan order).

        Args:
            points: :math:`(N, C)`, :math:`C \ge 3`, columns x, y, z.

        Returns:
            :math:`(N,)` int64, the beam minimising ``|incl_b - atan2(z - h_b, rho)|``; -1 for non-finite points.
            Same kind (tensor / array) and device as ``points``.
        """
        is_tensor = isinstance(points, Tensor)
        xyz = _torch_xyz(points, "points")
        incl = torch.tensor(self.inclinations_deg, dtype=torch.float64, device=xyz.device).deg2rad()
        heights = torch.tensor(self.heights_m, dtype=torch.float64, device=xyz.device)
        rho = torch.hypot(xyz[:, 0], xyz[:, 1])
        ids = torch.empty(xyz.shape[0], dtype=torch.int64, device=xyz.device)
        chunk = 1 << 16  # bounds the (chunk, num_beams) temporary
        for start in range(0, xyz.shape[0], chunk):
            z, r = xyz[start : start + chunk, 2:3], rho[start : start + chunk, None]
            elevation = torch.atan2(z - heights, r)
            ids[start : start + chunk] = (elevation - incl).abs().argmin(1)
        ids[~torch.isfinite(xyz).all(1)] = -1
        return ids if is_tensor else ids.numpy()


def _torch_xyz(points: Tensor | np.ndarray | Sequence[Sequence[float]], name: str) -> Tensor:
    tensor = points if isinstance(points, Tensor) else torch.as_tensor(np.asarray(points))
    if tensor.ndim != 2 or tensor.shape[1] < 3:
        raise ValueError(f"Invalid shape for {name}, expected Nx3 or wider (x, y, z, ...). Got {tuple(tensor.shape)}")
    return tensor[:, :3].to(torch.float64)
