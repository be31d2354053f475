"""Beam (ring) ids of a sweep recovered from the order in which the sensor emitted its points.

KITTI's ``.bin`` sweeps store no ring index, but they store the points beam by beam: each beam sweeps one full
turn that starts and ends at the front (azimuth near 0) with the azimuth increasing (x forward, y left), so a new
beam starts where the azimuth crosses from negative to non-negative. Jitter of the azimuth near the crossing can
cross it more than once; a crossing therefore only opens a new beam once the current beam has reached the back
half of the turn (|azimuth| > 90 deg) since it started. Beam 0 is the first beam in the file, the top one.

This fails, by construction, on points that were re-ordered (shuffled, ego-motion corrected as in SemanticKITTI):
use :meth:`fuseseg_geo.SensorSpec.assign_beams` there.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from fuseseg_geo._checks import numpy_xyz

__all__ = ["beam_ids_from_scan_order", "median_beam_elevations"]


def beam_ids_from_scan_order(points: Tensor | np.ndarray) -> Tensor | np.ndarray:
    r"""Beam id of every point of a sweep stored in the sensor's scan order (KITTI ``.bin``).

    Args:
        points: :math:`(N, C)` with :math:`C \ge 3`, columns x, y, z (LiDAR frame, x forward, y left, z up).

    Returns:
        :math:`(N,)` int64 beam ids, 0 for the first (top) beam, of the same kind (tensor or array) as ``points``;
        a tensor keeps ``points``' device. An empty sweep gives an empty result.

    Points with a non-finite azimuth (NaN coordinates) never open a beam; they take the id of the beam they sit in.

    Example:
        >>> import numpy as np
        >>> turn = np.linspace(0.01, 2 * np.pi - 0.01, 8)
        >>> az = np.concatenate([turn, turn])  # two beams of 8 points each
        >>> xyz = np.stack([np.cos(az), np.sin(az), np.zeros_like(az)], 1)
        >>> beam_ids_from_scan_order(xyz).tolist()
        [0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 1, 1, 1]
    """
    xyz = numpy_xyz(points)
    num = xyz.shape[0]
    ids = np.zeros(num, dtype=np.int64)
    if num > 1:
        azimuth = np.arctan2(xyz[:, 1], xyz[:, 0])
        finite = np.isfinite(azimuth)
        # A crossing is a step from a negative to a non-negative azimuth between two finite neighbours.
        crossing = np.flatnonzero(finite[:-1] & finite[1:] & (azimuth[:-1] < 0) & (azimuth[1:] >= 0)) + 1
        in_back = finite & (np.abs(np.where(finite, azimuth, 0.0)) > math.pi / 2)
        back_seen = np.concatenate([[0], np.cumsum(in_back)])  # back_seen[i]: back-half points before i
        starts = []
        last = 0
        for c in crossing.tolist():
            if back_seen[c] - back_seen[last] > 0:
                starts.append(c)
                last = c
        if starts:
            step = np.zeros(num, dtype=np.int64)
            step[np.asarray(starts)] = 1
            ids = np.cumsum(step)
    if isinstance(points, Tensor):
        return torch.from_numpy(ids).to(points.device)
    return ids


def median_beam_elevations(points: Tensor | np.ndarray, beam_ids: Tensor | np.ndarray) -> np.ndarray:
    """Median elevation ``atan2(z, hypot(x, y))`` in degrees of each beam, ``(num_beams,)`` (NaN for empty)."""
    xyz = numpy_xyz(points)
    ids = beam_ids.detach().cpu().numpy() if isinstance(beam_ids, Tensor) else np.asarray(beam_ids)
    if ids.shape != (xyz.shape[0],):
        raise ValueError(f"Invalid shape for beam_ids, expected ({xyz.shape[0]},). Got {ids.shape}")
    num_beams = int(ids.max()) + 1 if ids.size else 0
    elevation = np.degrees(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))
    out = np.full(num_beams, np.nan)
    order = np.argsort(ids, kind="stable")
    bounds = np.searchsorted(ids[order], np.arange(num_beams + 1))
    for b in range(num_beams):
        values = elevation[order[bounds[b] : bounds[b + 1]]]
        values = values[np.isfinite(values)]
        if values.size:
            out[b] = np.median(values)
    return out
