"""Surface materials: what the camera sees (albedo, procedural texture) and what the LiDAR sees (reflectance).

The two are deliberately separate fields. Colour is free to differ between objects that the LiDAR cannot tell
apart (pedestrians and mannequins share one reflectance distribution but not one palette), which is how the
synthetic data makes colour carry information that geometry and intensity do not (:mod:`fuseseg.data.synthetic`).

Textures are closed-form functions of the 3D surface point (sums of sinusoids, stripes, window grids, lane
markings), so a texture costs a few vectorised numpy operations per pixel and is identical from any viewpoint.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fuseseg.data.synthetic.primitives import linear

__all__ = ["TEXTURES", "Material", "albedo", "reflectance"]

RGB = tuple[float, float, float]

TEXTURES = ("plain", "noise", "stripes", "facade", "road", "foliage")
"""``plain``: one colour; ``noise``: low-contrast mottling (paint, asphalt, bark); ``stripes``: horizontal
bands of ``color`` and ``color2`` of period ``scale`` (clothing); ``facade``: a wall with a grid of windows in
``color2`` (buildings); ``road``: asphalt with lane markings and pavement (the ground, ``params`` = road centre y,
road half width); ``foliage``: strong green mottling (trees, bushes, hedges)."""

# Fixed, incommensurate spatial frequencies (rad / m along x, y, z) of the sinusoid noise. Fixed, not random, so
# a material's look depends only on its colour, scale and phase.
_NOISE_FREQ = np.array([[1.7, 2.9, 0.6], [-3.1, 1.3, 2.3], [0.7, -2.2, 3.7], [5.3, 4.1, -1.9]])


@dataclass(frozen=True)
class Material:
    """Appearance of a surface to the camera and to the LiDAR.

    Args:
        color: base albedo, RGB in [0, 1].
        reflectance: LiDAR reflectance at normal incidence in [0, 1] (KITTI intensities are mostly 0-0.5).
        dropout: extra probability that a LiDAR ray hitting this surface returns nothing (dark rubber, glass,
            thin bicycle tubes).
        texture: one of :data:`TEXTURES`.
        color2: second colour of the texture (stripes, windows, pavement).
        scale: texture period in metres (stripes, windows) or noise wavelength multiplier.
        amplitude: texture contrast in [0, 1].
        phase: per-object texture offset, so that two objects of one material do not look identical.
        params: texture-specific numbers (``road``: road centre y, road half width).
    """

    color: RGB
    reflectance: float
    dropout: float = 0.0
    texture: str = "plain"
    color2: RGB = (0.0, 0.0, 0.0)
    scale: float = 1.0
    amplitude: float = 0.0
    phase: float = 0.0
    params: tuple[float, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        if self.texture not in TEXTURES:
            raise ValueError(f"texture must be one of {TEXTURES}, got {self.texture!r}")


def _noise(points: np.ndarray, scale: float, phase: float) -> np.ndarray:
    """``(R,)`` smooth pseudo-noise in [-1, 1] of ``(R, 3)`` points: a mean of four oriented sinusoids."""
    arg = linear(points, _NOISE_FREQ / max(scale, 1e-6)) + phase * np.arange(1, 5)
    waves = np.sin(arg, out=arg)
    # The mean by columns, in the order mean(axis=1) adds them: a reduction over a length-4 axis is slow.
    return (((waves[:, 0] + waves[:, 1]) + waves[:, 2]) + waves[:, 3]) / 4


def _road_layout(material: Material, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Boolean ``(R,)`` masks (lane marking, pavement) of ground points for the ``road`` texture."""
    center, half = material.params
    lateral = points[:, 1] - center
    pavement = np.abs(lateral) > half
    edge_line = np.abs(np.abs(lateral) - (half - 0.35)) < 0.075
    # Dashed centre line: 3 m dashes every 9 m, as on German / Karlsruhe roads.
    centre_line = (np.abs(lateral) < 0.06) & (np.mod(points[:, 0] + material.phase, 9.0) < 3.0)
    return (edge_line | centre_line) & ~pavement, pavement


def albedo(material: Material, points: np.ndarray) -> np.ndarray:
    """Texture colour of ``material`` at surface points.

    Args:
        material: the surface's material.
        points: ``(R, 3)`` float64 surface points in the LiDAR frame.

    Returns:
        ``(R, 3)`` float64 RGB albedo in [0, 1].
    """
    base = np.broadcast_to(np.asarray(material.color, dtype=np.float64), points.shape).copy()
    second = np.asarray(material.color2, dtype=np.float64)
    kind = material.texture
    if kind == "plain":
        return base
    if kind in ("noise", "foliage"):
        amp = material.amplitude if kind == "noise" else max(material.amplitude, 0.45)
        factor = 1.0 + amp * _noise(points, material.scale, material.phase)
        return np.clip(base * factor[:, None], 0.0, 1.0)
    if kind == "stripes":
        band = np.sin(2.0 * np.pi * points[:, 2] / material.scale + material.phase) > 0.3
        base[band] = second
        return base
    if kind == "facade":
        # Facades run along x or y; x + y is then an along-the-wall coordinate on every face.
        along = (points[:, 0] + points[:, 1]) / material.scale + material.phase
        storey = (points[:, 2] - material.params[0]) / 3.0
        window = (np.abs(np.mod(along, 1.0) - 0.5) < 0.22) & (np.abs(np.mod(storey, 1.0) - 0.55) < 0.22)
        base[window & (storey > 0.3)] = second
        return np.clip(base * (1.0 + 0.08 * _noise(points, 0.5, material.phase))[:, None], 0.0, 1.0)
    # road
    marking, pavement = _road_layout(material, points)
    asphalt = 1.0 + 0.12 * _noise(points, 0.3, material.phase)
    base *= asphalt[:, None]
    tiles = (np.mod(points[:, 0], 0.6) < 0.03) | (np.mod(points[:, 1], 0.6) < 0.03)  # paving joints
    base[pavement] = second * np.where(tiles[pavement], 0.8, 1.0)[:, None]
    base[marking] = (0.85, 0.85, 0.82)
    return np.clip(base, 0.0, 1.0)


def reflectance(material: Material, points: np.ndarray) -> np.ndarray:
    """LiDAR reflectance of ``material`` at ``(R, 3)`` surface points, ``(R,)`` in [0, 1].

    Only the road varies over its surface (worn patches; retro-reflective paint on lane markings returns
    strongly, as in KITTI); every other material has one reflectance. Clothing stripes and window panes are
    colour only: the LiDAR must not see what the design wants only the camera to see.
    """
    out = np.full(points.shape[0], material.reflectance, dtype=np.float64)
    if material.texture == "road":
        # Worn and patched asphalt: large, smooth variations, as the broad intensity spread of KITTI's roads.
        out *= 1.0 + 0.5 * _noise(points, 2.0, material.phase)
        marking, pavement = _road_layout(material, points)
        out[pavement] = material.reflectance * 1.3
        out[marking] = 0.75
    return out
