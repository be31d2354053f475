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

__all__ = ["beam_ids_from_scan_order", "median_beam_elevations", "scan_order_beam_ids", "scan_order_ids_from_xy"]


def beam_ids_from_scan_order(points: Tensor | np.ndarray) -> Tensor | np.ndarray:
    r"""Beam id of every point of a sweep stored in the sensor's scan order (KITTI ``.bin``).

    Args:
        points: :math:`(N, C)` with :math:`C \ge 3`, columns x, y, z (LiDAR frame, x forward, y left, z up).

    Returns:
        :math:`(N,)` int64 beam ids, 0 for the first (top) beam, of the same kind (tensor or array) as ``points``;
        a tensor keeps ``points``' device. An empty sweep gives an empty result.

    Points without an azimuth (NaN coordinates, or on the z axis such as the (0, 0, 0) that sensors write for "no
    return") never open a beam; they take the id of the beam they sit in (and get no pixel in a range image).

    Example:
        >>> import numpy as np
        >>> turn = np.linspace(0.01, 2 * np.pi - 0.01, 8)
        >>> az = np.concatenate([turn, turn])  # two beams of 8 points each
        >>> xyz = np.stack([np.cos(az), np.sin(az), np.zeros_like(az)], 1)
        >>> beam_ids_from_scan_order(xyz).tolist()
        [0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 1, 1, 1]
    """
    xyz = torch.from_numpy(numpy_xyz(points))
    ids = scan_order_ids_from_xy(xyz[:, 0], xyz[:, 1])
    if isinstance(points, Tensor):
        return ids.to(points.device)
    return ids.numpy()


def scan_order_beam_ids(azimuth: Tensor, has_azimuth: Tensor, sweep_starts: Tensor | None = None) -> Tensor:
    """Beam ids of one or several concatenated sweeps from their azimuths (:func:`beam_ids_from_scan_order` on
    azimuths computed elsewhere).

    Args:
        azimuth: ``(N,)`` float azimuth ``atan2(y, x)`` of every point, sweeps one after the other.
        has_azimuth: ``(N,)`` bool, false for points without an azimuth (they never open a beam).
        sweep_starts: ``(B,)`` int64 index of the first point of each sweep, increasing, starting at 0; default
            one sweep.

    Returns:
        ``(N,)`` int64 beam ids, counted from 0 in each sweep, on ``azimuth``'s device.
    """
    return _scan_order_ids(azimuth < 0, azimuth.abs() > math.pi / 2, has_azimuth, sweep_starts)


def scan_order_ids_from_xy(x: Tensor, y: Tensor, sweep_starts: Tensor | None = None) -> Tensor:
    """:func:`scan_order_beam_ids` from the coordinates, without computing an azimuth: the rule only asks which
    side of the x axis a point is on (``atan2(y, x) < 0``: ``y < 0``, or ``y = -0.0`` with ``x < 0``) and whether
    it is behind the sensor (``|atan2(y, x)| > 90 deg``: ``x < 0``).

    Args:
        x, y: ``(N,)`` float coordinates, sweeps one after the other.
        sweep_starts: as for :func:`scan_order_beam_ids`.

    Returns:
        ``(N,)`` int64 beam ids, counted from 0 in each sweep, on ``x``'s device.
    """
    has_azimuth = ~(torch.isnan(x) | torch.isnan(y)) & ((x != 0) | (y != 0))
    behind = x < 0
    negative = (y < 0) | (torch.signbit(y) & behind)
    return _scan_order_ids(negative, behind, has_azimuth, sweep_starts)


def _scan_order_ids(negative: Tensor, behind: Tensor, has_azimuth: Tensor, sweep_starts: Tensor | None) -> Tensor:
    """The rule of the module docstring on ``(N,)`` bools: azimuth negative, azimuth in the back half, azimuth
    defined."""
    num = negative.shape[0]
    device = negative.device
    if num == 0:
        return torch.zeros(0, dtype=torch.int64, device=device)
    if sweep_starts is None:
        sweep_starts = torch.zeros(1, dtype=torch.int64, device=device)
    starts_host = sweep_starts.tolist()
    # A crossing is a step from a negative to a non-negative azimuth between two consecutive points that have an
    # azimuth (points without one in between are skipped: they neither open nor hide a crossing).
    if bool(has_azimuth.all()):  # the usual sweep: no subset to gather
        step_at = torch.nonzero(negative[:-1] & ~negative[1:]).squeeze(1)
        crossing, previous = step_at + 1, step_at
    else:
        with_azimuth = torch.nonzero(has_azimuth).squeeze(1)
        valid_negative = negative[with_azimuth]
        step_at = torch.nonzero(valid_negative[:-1] & ~valid_negative[1:]).squeeze(1)
        crossing, previous = with_azimuth[step_at + 1], with_azimuth[step_at]
    in_back = has_azimuth & behind
    back_seen = torch.empty(num + 1, dtype=torch.int32, device=device)  # back-half points before index i
    back_seen[0] = 0
    torch.cumsum(in_back, 0, dtype=torch.int32, out=back_seen[1:])
    # The rule is sequential over the few crossings (tens to hundreds per sweep): decide them on the host.
    sweep_of = (torch.searchsorted(sweep_starts, crossing, right=True) - 1).tolist()
    # a step from the last point of one sweep to the first of the next is no crossing
    same_sweep = (torch.searchsorted(sweep_starts, previous, right=True) - 1).tolist()
    crossing_host = crossing.tolist()
    seen_at = back_seen[crossing].tolist()
    seen_at_start = back_seen[sweep_starts].tolist()
    opened = []
    sweep, last_seen = -1, 0
    for c, b, b_previous, seen in zip(crossing_host, sweep_of, same_sweep, seen_at):
        if b != sweep:
            sweep, last_seen = b, seen_at_start[b]
        if b_previous != b:
            continue
        if seen - last_seen > 0:
            opened.append(c)
            last_seen = seen
    # Beam b runs from its opening crossing to the next one: one repeat of the beam numbers, no (N,) cumsum.
    bounds = torch.tensor([0, *opened, num], dtype=torch.int64, device=device)
    ids = torch.repeat_interleave(torch.arange(len(opened) + 1, device=device), torch.diff(bounds), output_size=num)
    if len(starts_host) > 1:
        lengths = torch.diff(sweep_starts, append=sweep_starts.new_tensor([num]))
        at_start = torch.cat([ids, ids[-1:]])[sweep_starts]  # an empty last sweep starts at N
        ids = ids - torch.repeat_interleave(at_start, lengths)
    return ids


def median_beam_elevations(points: Tensor | np.ndarray, beam_ids: Tensor | np.ndarray) -> np.ndarray:
    """Median elevation ``atan2(z, hypot(x, y))`` in degrees of each beam, ``(num_beams,)`` (NaN for empty)."""
    xyz = numpy_xyz(points)
    ids = beam_ids.detach().cpu().numpy() if isinstance(beam_ids, Tensor) else np.asarray(beam_ids)
    if ids.shape != (xyz.shape[0],):
        raise ValueError(f"Invalid shape for beam_ids, expected ({xyz.shape[0]},). Got {ids.shape}")
    if ids.size and int(ids.min()) < 0:
        raise ValueError(f"beam_ids must be >= 0 (a beam per point), got a minimum of {int(ids.min())}")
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
