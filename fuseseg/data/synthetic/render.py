"""The camera: a pinhole from a KITTI calibration, a ray-cast renderer and the true visibility of LiDAR points.

The camera is exactly the one the calibration describes: with ``M = P2 @ R0_rect @ Tr_velo_to_cam`` (3 x 4),
its centre in the LiDAR frame is ``C = -M[:, :3]^-1 M[:, 3]`` and the ray through pixel ``(u, v)`` is
``C + t * M[:, :3]^-1 (u, v, 1)``, where ``t`` is the camera depth. Rendering and the LiDAR therefore see the
same scene through the same geometry that ``fuseseg_geo`` projects with. For the bundled KITTI calibration the
camera sits 0.33 m ahead of, 0.04 m left of and 0.06 m below the LiDAR: this parallax hides some LiDAR points
from the camera (400-1100 of the ~18k correspondences of a synthetic frame).

Shading is Lambertian under a sun plus sky ambient with a distance haze, no shadows; colour comes from the
materials' procedural textures.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from fuseseg.data.synthetic.materials import albedo
from fuseseg.data.synthetic.objects import Part
from fuseseg.data.synthetic.primitives import dot, linear
from fuseseg.data.synthetic.raycast import cast, hits_by_part
from fuseseg.data.synthetic.scene import Scene

__all__ = ["Camera", "camera_visibility", "footprints", "render"]

_NEAR = 0.1  # metres; parts entirely nearer than this to the image plane (or behind it) are not seen
_SKY_HORIZON = np.array([0.78, 0.84, 0.90])
_SKY_ZENITH = np.array([0.35, 0.55, 0.85])


@dataclass(frozen=True)
class Camera:
    """A pinhole camera given by its ``(3, 4)`` LiDAR-to-pixel projection and its image size ``(H, W)``.

    Pixel coordinates are KITTI's (the centre of the top-left pixel is ``(0, 0)``), as
    ``LidarCameraCalibration.project``.
    """

    projection: np.ndarray
    size: tuple[int, int]

    @property
    def inverse(self) -> np.ndarray:
        """``(3, 3)`` inverse of the projection's left block: pixel ``(u, v, 1)`` -> ray direction."""
        return np.linalg.inv(self.projection[:, :3])

    @property
    def center(self) -> np.ndarray:
        """``(3,)`` camera centre in the LiDAR frame."""
        return -self.inverse @ self.projection[:, 3]

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(R, 3)`` LiDAR points -> ``uv`` ``(R, 2)`` pixel coordinates and ``depth`` ``(R,)``."""
        homo = linear(points, self.projection[:, :3]) + self.projection[:, 3]
        depth = homo[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            return homo[:, :2] / depth[:, None], depth

    def pixel_rays(self, scale: float) -> np.ndarray:
        """Ray directions ``(h * w, 3)`` (row-major) through the pixel centres of the image resized by ``scale``.

        A pixel ``j`` of the resized image has its centre at ``u = (j + 0.5) / scale - 0.5`` (OpenCV's resize
        convention), so rendering small and resizing with ``cv2.resize`` puts every surface at the right place.
        """
        h, w = _scaled(self.size, scale)
        u = (np.arange(w) + 0.5) / scale - 0.5
        v = (np.arange(h) + 0.5) / scale - 0.5
        uu, vv = np.meshgrid(u, v)
        pix = np.stack([uu.ravel(), vv.ravel(), np.ones(h * w)], axis=1)
        return linear(pix, self.inverse)

    def footprint(self, part: Part) -> tuple[float, float, float, float] | None:
        """Pixel rectangle ``(u0, u1, v0, v1)`` containing the part's image, ``None`` if it is not seen at all.

        Conservative: the bounding box of the projected corners of a box around the part (the projection of a
        convex body lies inside the projection of its corners' hull), the whole image plane when the part
        straddles the camera plane.
        """
        _, radius = part.shape.bounding_sphere()
        if not np.isfinite(radius):
            return (-np.inf, np.inf, -np.inf, np.inf)
        uv, depth = self.project(part.shape.corners())
        if (depth < _NEAR).all():
            return None
        if (depth < _NEAR).any():
            return (-np.inf, np.inf, -np.inf, np.inf)
        u0, v0 = uv.min(axis=0)
        u1, v1 = uv.max(axis=0)
        h, w = self.size
        if u1 < -0.5 or v1 < -0.5 or u0 > w - 0.5 or v0 > h - 0.5:
            return None
        return (float(u0), float(u1), float(v0), float(v1))


def _scaled(size: tuple[int, int], scale: float) -> tuple[int, int]:
    return max(1, round(size[0] * scale)), max(1, round(size[1] * scale))


def footprints(camera: Camera, parts: Sequence[Part]) -> list[tuple[float, float, float, float] | None]:
    """:meth:`Camera.footprint` of every part: :func:`render` and :func:`camera_visibility` of one frame share it."""
    return [camera.footprint(part) for part in parts]


def _grid_candidates(
    camera: Camera, boxes: Sequence[tuple[float, float, float, float] | None], scale: float
) -> list[np.ndarray | None]:
    """Per part footprint, the row-major indices of the resized image's pixels inside it."""
    h, w = _scaled(camera.size, scale)
    out: list[np.ndarray | None] = []
    for box in boxes:
        if box is None:
            out.append(np.zeros(0, dtype=np.int64))
            continue
        # Pixel centre u_j = (j + 0.5) / scale - 0.5  <=>  j = (u + 0.5) * scale - 0.5; one pixel of margin.
        c0, c1, r0, r1 = np.clip((np.asarray(box) + 0.5) * scale - 0.5, -2.0, max(h, w) + 2.0).tolist()
        cols = np.arange(max(0, int(np.floor(c0)) - 1), min(w, int(np.ceil(c1)) + 2))
        rows = np.arange(max(0, int(np.floor(r0)) - 1), min(h, int(np.ceil(r1)) + 2))
        out.append(None if cols.size == w and rows.size == h else (rows[:, None] * w + cols[None, :]).ravel())
    return out


_GEOMETRY_CACHE: dict[tuple[bytes, tuple[int, int], float], tuple[np.ndarray, ...]] = {}


def _pixel_geometry(camera: Camera, scale: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per pixel of the render (read-only, cached per camera and scale: every sample of a data set shares them):
    ray directions ``(R, 3)``, unit directions ``(R, 3)``, direction lengths ``(R, 1)`` and the sky colour
    ``(R, 3)``."""
    key = (camera.projection.tobytes(), tuple(camera.size), float(scale))
    entry = _GEOMETRY_CACHE.get(key)
    if entry is None:
        directions = camera.pixel_rays(scale)
        length = np.linalg.norm(directions, axis=1, keepdims=True)
        unit = directions / length
        up = np.clip(unit[:, 2], 0.0, 1.0)[:, None] ** 0.5
        sky = _SKY_HORIZON * (1.0 - up) + _SKY_ZENITH * up
        for array in (directions, unit, length, sky):
            array.flags.writeable = False
        if len(_GEOMETRY_CACHE) >= 4:  # a few cameras / scales at most (10 MB each at half resolution)
            _GEOMETRY_CACHE.pop(next(iter(_GEOMETRY_CACHE)), None)
        entry = _GEOMETRY_CACHE[key] = (directions, unit, length, sky)
    directions, unit, length, sky = entry
    return directions, unit, length, sky


def render(
    scene: Scene,
    camera: Camera,
    rng: np.random.Generator,
    scale: float = 0.5,
    noise: float = 0.01,
    boxes: Sequence[tuple[float, float, float, float] | None] | None = None,
) -> np.ndarray:
    """Render the camera image of ``scene``.

    Args:
        scene: the scene.
        camera: the camera.
        rng: random generator of the sensor noise.
        scale: render at ``scale`` times the camera's resolution, then resize to it (bilinear); 1 renders every
            pixel. The models see the image through stride-8+ features, so 0.5 loses nothing they use.
        noise: standard deviation of the additive Gaussian pixel noise.
        boxes: the parts' :func:`footprints` in ``camera``, if already computed.

    Returns:
        ``(H, W, 3)`` float32 RGB in [0, 1].
    """
    h, w = _scaled(camera.size, scale)
    directions, unit, length, sky = _pixel_geometry(camera, scale)
    origin = camera.center[None, :]
    boxes = footprints(camera, scene.parts) if boxes is None else boxes
    t, part = cast(scene.parts, origin, directions, _grid_candidates(camera, boxes, scale))

    color = sky.copy()
    # Only the normal and the texture depend on the part; the shading runs once over every hit pixel.
    hit = np.flatnonzero(part >= 0)
    points = origin + t[hit, None] * directions[hit]
    normal = np.empty_like(points)
    colour = np.empty_like(points)
    for p, sel in hits_by_part(part[hit]):
        normal[sel] = scene.parts[p].shape.normal(points[sel])
        colour[sel] = albedo(scene.parts[p].material, points[sel])
    facing = np.sign(-dot(normal, unit[hit]))[:, None]  # light the side the camera sees
    normal *= np.where(facing == 0, 1.0, facing)
    diffuse = np.clip(linear(normal, scene.sun[None, :]), 0.0, None)
    ambient = 0.45 + 0.15 * normal[:, 2:3]  # the sky lights up-facing surfaces more
    lit = colour * (ambient + 0.7 * diffuse)
    distance = t[hit, None] * length[hit]
    haze = 1.0 - np.exp(-distance / 400.0)
    color[hit] = lit * (1.0 - haze) + _SKY_HORIZON * haze
    image = color.reshape(h, w, 3).astype(np.float32)
    if (h, w) != tuple(camera.size):
        image = cv2.resize(image, (camera.size[1], camera.size[0]), interpolation=cv2.INTER_LINEAR)
    if noise > 0:
        image = image + rng.normal(0.0, noise, size=image.shape).astype(np.float32)
    return np.clip(image, 0.0, 1.0)


def camera_visibility(
    scene: Scene,
    camera: Camera,
    surface: np.ndarray,
    measured: np.ndarray | None = None,
    tolerance_m: float = 2e-3,
    boxes: Sequence[tuple[float, float, float, float] | None] | None = None,
) -> np.ndarray:
    """True camera visibility of LiDAR returns.

    A point is visible when it projects into the image in front of the camera and the camera ray to its true
    surface point meets no surface before it (the first surface the ray hits is the point's own, within
    ``tolerance_m``). The LiDAR saw every point; the camera, 0.3 m away, may not (parallax at depth
    discontinuities).

    Args:
        scene: the scene.
        camera: the camera.
        surface: ``(N, 3)`` float64 noise-free surface points (``LidarSweep.surface``): the occlusion test.
        measured: ``(N, 3)`` the points as measured (with range noise), for the in-image test; defaults to
            ``surface``. Passing the measured points makes the in-image test agree exactly with
            ``LidarCameraCalibration.correspondences``, so among valid correspondences "not visible" means
            "occluded" and nothing else.
        tolerance_m: how much nearer than the point a hit may be and still count as the point itself.
        boxes: the parts' :func:`footprints` in ``camera``, if already computed.

    Returns:
        ``(N,)`` bool.
    """
    uv, depth = camera.project(surface if measured is None else np.asarray(measured, dtype=np.float64))
    h, w = camera.size
    # The corner-convention test of fuseseg_geo: 0 <= uv + 0.5 < (W, H).
    inside = (depth > 0) & (uv[:, 0] + 0.5 >= 0) & (uv[:, 0] + 0.5 < w) & (uv[:, 1] + 0.5 >= 0) & (uv[:, 1] + 0.5 < h)
    idx = np.flatnonzero(inside)
    origin = camera.center[None, :]
    directions = surface[idx] - origin  # t = 1 at the point
    uv_in = camera.project(surface[idx])[0]  # culling follows the ray, which ends at the true point
    candidates: list[np.ndarray | None] = []
    for box in footprints(camera, scene.parts) if boxes is None else boxes:
        if box is None:
            candidates.append(np.zeros(0, dtype=np.int64))
        elif not np.isfinite(box[0]):
            candidates.append(None)
        else:
            u0, u1, v0, v1 = box
            ok = (uv_in[:, 0] >= u0) & (uv_in[:, 0] <= u1) & (uv_in[:, 1] >= v0) & (uv_in[:, 1] <= v1)
            candidates.append(np.flatnonzero(ok))
    t, _ = cast(scene.parts, origin, directions, candidates)
    length = np.linalg.norm(directions, axis=1)
    visible = np.zeros(surface.shape[0], dtype=bool)
    visible[idx] = t * length >= length - tolerance_m
    return visible
