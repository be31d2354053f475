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
from typing import Any

import numpy as np
import torch
from torch import Tensor

from fuseseg_geo._checks import numpy_xyz, on_host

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
    if on_host(x):  # numpy has no half types: those are widened (exactly) to float32
        xs, ys = (_host_floats(v) for v in (x, y))
        starts = None if sweep_starts is None else sweep_starts.numpy()
        with np.errstate(all="ignore"):  # |x| + |y| of absurd coordinates overflows to inf silently, as in torch
            sides = _sides(xs, ys, np)
        return torch.from_numpy(_scan_order_ids_host(*sides, starts))
    return _scan_order_ids(*_sides(x, y, torch), sweep_starts)


def _host_floats(values: Tensor) -> np.ndarray:
    values = values.detach()
    return (values.float() if values.dtype in (torch.float16, torch.bfloat16) else values).numpy()


def _sides(x: Any, y: Any, xp: Any) -> tuple[Any, Any, Any]:
    """``(negative, behind, has_azimuth)`` bools of the module's rule, for numpy arrays (``xp = np``) or tensors
    (``xp = torch``): the two spell these operations alike."""
    behind = x < 0
    negative = (y < 0) | (xp.signbit(y) & behind)
    # |x| + |y| > 0 is false exactly for NaN and for x = y = 0 (two non-negative terms cannot cancel, and a
    # subnormal one cannot round the sum to zero): the test of isnan(x), isnan(y), x != 0 and y != 0 in 4 passes.
    has_azimuth = (xp.abs(x) + xp.abs(y)) > 0
    return negative, behind, has_azimuth


def _scan_order_ids(negative: Tensor, behind: Tensor, has_azimuth: Tensor, sweep_starts: Tensor | None) -> Tensor:
    """The rule of the module docstring on ``(N,)`` bools: azimuth negative, azimuth in the back half, azimuth
    defined. Tensors on any device; :func:`_scan_order_ids_host` is its numpy twin, step for step."""
    num = negative.shape[0]
    device = negative.device
    if num == 0:
        return torch.zeros(0, dtype=torch.int64, device=device)
    if sweep_starts is None:
        sweep_starts = torch.zeros(1, dtype=torch.int64, device=device)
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
    back_seen = torch.empty(num + 1, dtype=torch.int32, device=device)  # back-half points before index i
    back_seen[0] = 0
    torch.cumsum(has_azimuth & behind, 0, dtype=torch.int32, out=back_seen[1:])
    opened = _open_beams(
        crossing.tolist(),
        (torch.searchsorted(sweep_starts, crossing, right=True) - 1).tolist(),
        (torch.searchsorted(sweep_starts, previous, right=True) - 1).tolist(),
        back_seen[crossing].tolist(),
        back_seen[sweep_starts].tolist(),
    )
    # Beam b runs from its opening crossing to the next one: one repeat of the beam numbers, no (N,) cumsum.
    bounds = torch.tensor([0, *opened, num], dtype=torch.int64, device=device)
    ids = torch.repeat_interleave(torch.arange(len(opened) + 1, device=device), torch.diff(bounds), output_size=num)
    if sweep_starts.shape[0] > 1:
        lengths = torch.diff(sweep_starts, append=sweep_starts.new_tensor([num]))
        at_start = torch.cat([ids, ids[-1:]])[sweep_starts]  # an empty last sweep starts at N
        ids = ids - torch.repeat_interleave(at_start, lengths)
    return ids


def _scan_order_ids_host(
    negative: np.ndarray, behind: np.ndarray, has_azimuth: np.ndarray, sweep_starts: np.ndarray | None
) -> np.ndarray:
    """:func:`_scan_order_ids` on numpy arrays: the same steps, in the same order."""
    num = negative.shape[0]
    if num == 0:
        return np.zeros(0, np.int64)
    if sweep_starts is None:
        sweep_starts = np.zeros(1, np.int64)
    if has_azimuth.all():
        step_at = np.flatnonzero(negative[:-1] & ~negative[1:])
        crossing, previous = step_at + 1, step_at
    else:
        with_azimuth = np.flatnonzero(has_azimuth)
        valid_negative = negative[with_azimuth]
        step_at = np.flatnonzero(valid_negative[:-1] & ~valid_negative[1:])
        crossing, previous = with_azimuth[step_at + 1], with_azimuth[step_at]
    back_seen = np.zeros(num + 1, np.int32)
    np.cumsum(has_azimuth & behind, dtype=np.int32, out=back_seen[1:])
    opened = _open_beams(
        crossing.tolist(),
        (np.searchsorted(sweep_starts, crossing, side="right") - 1).tolist(),
        (np.searchsorted(sweep_starts, previous, side="right") - 1).tolist(),
        back_seen[crossing].tolist(),
        back_seen[sweep_starts].tolist(),
    )
    ids = np.repeat(np.arange(len(opened) + 1, dtype=np.int64), np.diff(np.array([0, *opened, num])))
    if sweep_starts.shape[0] > 1:
        lengths = np.diff(sweep_starts, append=num)
        at_start = np.append(ids, ids[-1:])[sweep_starts]  # an empty last sweep starts at N
        ids = ids - np.repeat(at_start, lengths)
    return ids


def _open_beams(
    crossing: list[int], sweep_of: list[int], same_sweep: list[int], seen_at: list[int], seen_at_start: list[int]
) -> list[int]:
    """The crossings that open a beam, from each crossing's sweep, its predecessor's sweep and the back-half
    points seen before it. The rule is sequential over the few crossings (tens to hundreds per sweep): it runs on
    the host."""
    opened = []
    sweep, last_seen = -1, 0
    for c, b, b_previous, seen in zip(crossing, sweep_of, same_sweep, seen_at):
        if b != sweep:
            sweep, last_seen = b, seen_at_start[b]
        if b_previous != b:  # a step from the last point of one sweep to the first of the next is no crossing
            continue
        if seen - last_seen > 0:
            opened.append(c)
            last_seen = seen
    return opened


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
