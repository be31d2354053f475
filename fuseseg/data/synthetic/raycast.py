"""Ray casting against a scene (a z-buffer over parts) and the HDL-64E-like LiDAR sweep.

:func:`cast` loops over the scene's *parts* (about 100-200), never over rays: each part is intersected with only
the rays that can reach it (``candidates``, from an angular bounding test done by the caller), in one vectorised
call, and the nearest hit per ray is kept. This culling is what makes a sweep of ~134k rays and a camera image
cheap enough for "well under a second per sample".

The sweep follows KITTI's point order: beam by beam from the top beam down, each beam one full turn starting just
above azimuth 0 and increasing (to the left) through +-180 deg back to just below 0. ``fuseseg_geo``'s
``beam_ids_from_scan_order`` therefore recovers the generator's beam ids exactly, as it does on real sweeps.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from fuseseg.data.synthetic.materials import reflectance
from fuseseg.data.synthetic.objects import Part
from fuseseg.data.synthetic.primitives import dot
from fuseseg.data.synthetic.scene import Scene

__all__ = ["LidarConfig", "LidarSweep", "cast", "hits_by_part", "scan"]


def cast(
    parts: Sequence[Part], origins: np.ndarray, directions: np.ndarray, candidates: Sequence[np.ndarray | None]
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit of every ray among ``parts``.

    Args:
        parts: the scene's parts.
        origins: ``(R, 3)`` ray origins, or ``(1, 3)`` for a common origin (a camera).
        directions: ``(R, 3)`` ray directions; ``t`` is measured in units of their length.
        candidates: per part, the ``(K,)`` int64 indices of the rays that may hit it, or ``None`` for all rays.

    Returns:
        ``t`` ``(R,)`` float64 (``inf`` on a miss) and ``part`` ``(R,)`` int64 index of the part hit (-1 on a miss).
    """
    num = directions.shape[0]
    shared = origins.shape[0] == 1
    t_best = np.full(num, np.inf)
    part_best = np.full(num, -1, dtype=np.int64)
    for p, (part, idx) in enumerate(zip(parts, candidates)):
        if idx is None:
            t = part.shape.intersect(origins, directions)
            closer = t < t_best
            t_best[closer], part_best[closer] = t[closer], p
        elif idx.size:
            t = part.shape.intersect(origins if shared else origins[idx], directions[idx])
            closer = t < t_best[idx]
            hit = idx[closer]
            t_best[hit], part_best[hit] = t[closer], p
    return t_best, part_best


def hits_by_part(part: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """``(p, indices)`` for every part ``p >= 0`` in ``part`` ``(R,)``, ascending, with its rays' ascending indices.

    The same groups as ``np.flatnonzero(part == p)`` for each ``p`` in ``np.unique(part)``, from one stable sort
    (by radix on 16-bit ids) instead of one full pass per part: a frame hits 100-200 parts.
    """
    keys = part.astype(np.int16) if part.size and part.min() >= -(2**15) and part.max() < 2**15 else part
    order = np.argsort(keys, kind="stable")
    ordered = part[order]
    cuts = np.flatnonzero(ordered[1:] != ordered[:-1]) + 1
    starts, ends = np.concatenate([[0], cuts]), np.concatenate([cuts, [ordered.size]])
    return [(int(ordered[a]), order[a:b]) for a, b in zip(starts.tolist(), ends.tolist()) if a < b and ordered[a] >= 0]


@dataclass(frozen=True)
class LidarConfig:
    """The simulated HDL-64E.

    Args:
        azimuth_steps: rays per beam and turn (2088: 0.172 deg, the HDL-64E at 10 Hz).
        max_range_m: no return beyond this range.
        range_noise_m: standard deviation of the Gaussian range noise.
        dropout: probability that any return is lost (on top of the material's and grazing-angle dropout).
        intensity_noise: relative standard deviation of the intensity.
    """

    azimuth_steps: int = 2088
    max_range_m: float = 100.0
    range_noise_m: float = 0.015
    dropout: float = 0.04
    intensity_noise: float = 0.2


@dataclass(frozen=True)
class LidarSweep:
    """A simulated sweep in KITTI's point order.

    Attributes:
        points: ``(N, 4)`` float32 x, y, z, intensity (LiDAR frame), with range noise.
        beam: ``(N,)`` int64 beam id (0 = top beam) of every point.
        part: ``(N,)`` int64 index into ``scene.parts`` of the surface each point was reflected by.
        label: ``(N,)`` int64 class id of that part.
        surface: ``(N, 3)`` float64 the noise-free surface point (on ``part``'s shape).
    """

    points: np.ndarray
    beam: np.ndarray
    part: np.ndarray
    label: np.ndarray
    surface: np.ndarray


def _candidates(parts: Sequence[Part], incl: np.ndarray, heights: np.ndarray, steps: int) -> list[np.ndarray | None]:
    """Per part, the indices ``beam * steps + column`` of the rays within its bounding sphere's angles."""
    step = 2.0 * np.pi / steps
    out: list[np.ndarray | None] = []
    all_beams = np.arange(incl.size)
    for part in parts:
        center, radius = part.shape.bounding_sphere()
        dist = float(np.hypot(center[0], center[1]))
        if not np.isfinite(radius) or dist <= radius + 0.5:
            out.append(None)  # the ground, or a shape around the sensor: every ray
            continue
        half = np.arcsin(radius / dist) + step
        az = np.arctan2(center[1], center[0])
        cols = np.arange(int(np.floor((az - half) / step)) - 1, int(np.ceil((az + half) / step)) + 1) % steps
        # Elevation of the sphere from each beam's own origin (beams sit 0.12-0.21 m above the sensor origin).
        rise = center[2] - heights
        angular = np.arcsin(np.minimum(1.0, radius / np.hypot(dist, rise))) + 0.01
        beams = all_beams[np.abs(incl - np.arctan2(rise, dist)) <= angular]
        out.append((beams[:, None] * steps + cols[None, :]).ravel())
    return out


def scan(
    scene: Scene,
    inclinations_deg: Sequence[float],
    heights_m: Sequence[float],
    rng: np.random.Generator,
    config: LidarConfig | None = None,
) -> LidarSweep:
    """Simulate one LiDAR sweep of ``scene``.

    Args:
        scene: the scene.
        inclinations_deg: ``(B,)`` beam inclinations, top beam first (``SensorSpec.inclinations_deg``).
        heights_m: ``(B,)`` height of each beam's origin above the sensor origin (``SensorSpec.heights_m``).
        rng: random generator for the per-beam azimuth offsets, noise and dropouts.
        config: sensor settings; defaults to :class:`LidarConfig`.

    Returns:
        the :class:`LidarSweep`, points in KITTI's scan order.
    """
    cfg = config or LidarConfig()
    incl = np.radians(np.asarray(inclinations_deg, dtype=np.float64))
    heights = np.asarray(heights_m, dtype=np.float64)
    beams, steps = incl.size, cfg.azimuth_steps
    step = 2.0 * np.pi / steps
    # Each laser fires at its own small azimuth offset, so each beam's first ray lies just above 0.
    start = rng.uniform(0.05, 0.95, size=(beams, 1)) * step
    azimuth = start + step * np.arange(steps)[None, :]
    azimuth = np.where(azimuth > np.pi, azimuth - 2.0 * np.pi, azimuth)  # through +180 deg to -180 deg
    cos_i = np.cos(incl)[:, None]
    directions = np.stack(
        [cos_i * np.cos(azimuth), cos_i * np.sin(azimuth), np.broadcast_to(np.sin(incl)[:, None], azimuth.shape)],
        axis=-1,
    ).reshape(-1, 3)
    origins = np.zeros((beams * steps, 3))
    origins[:, 2] = np.repeat(heights, steps)
    # Every random draw covers all rays, so the noise of a ray does not depend on what other rays hit.
    u_drop, noise, i_noise = rng.random(beams * steps), rng.normal(size=beams * steps), rng.normal(size=beams * steps)

    t, part = cast(scene.parts, origins, directions, _candidates(scene.parts, incl, heights, steps))
    hit = np.flatnonzero(t <= cfg.max_range_m)  # ascending: keeps the scan order
    t, part = t[hit], part[hit]
    surface = origins[hit] + t[:, None] * directions[hit]

    normal = np.empty_like(surface)
    refl = np.empty(hit.size)
    for p, sel in hits_by_part(part):  # per part hit, not per ray; the rest runs once over all hits
        normal[sel] = scene.parts[p].shape.normal(surface[sel])
        refl[sel] = reflectance(scene.parts[p].material, surface[sel])
    cosine = np.abs(dot(normal, directions[hit]))
    drop_p = cfg.dropout + np.array([p.material.dropout for p in scene.parts], dtype=np.float64)[part]
    drop_p += np.where(cosine < 0.1, 0.4, 0.0) + 0.5 * np.clip((t - 60.0) / 40.0, 0.0, 1.0)  # grazing and far
    keep = u_drop[hit] >= drop_p

    intensity = refl * (0.5 + 0.5 * cosine) * (1.0 + cfg.intensity_noise * i_noise[hit])
    intensity = np.round(np.clip(intensity, 0.0, 0.99), 2)  # KITTI stores reflectance in steps of 0.01
    measured = t + cfg.range_noise_m * noise[hit]
    points = origins[hit] + measured[:, None] * directions[hit]
    xyzi = np.concatenate([points, intensity[:, None]], axis=1)[keep].astype(np.float32)
    labels = np.array([p.label for p in scene.parts], dtype=np.int64)[part[keep]]
    return LidarSweep(xyzi, hit[keep] // steps, part[keep], labels, surface[keep])
