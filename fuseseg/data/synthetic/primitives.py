"""Analytic shapes of the synthetic scenes and their vectorised ray intersection.

Every shape answers, for a batch of rays ``origin + t * direction``, the smallest ``t > 0`` at which the ray
enters it (``inf`` on a miss), and, for points on its surface, the outward normal. Rays are never looped over
in Python: one call handles all the rays a shape might be hit by (the caller culls the rest, see
:mod:`fuseseg.data.synthetic.raycast`).

Shapes are expressed in the LiDAR frame (x forward, y left, z up). Boxes and ellipsoids may be rotated about the
vertical axis (``yaw``), which is all a street scene needs (cars, bicycles and people stand upright); cylinders are
vertical (poles, trunks, legs). The ground is the horizontal plane ``z = height``.

Each shape also has ``distance(points)``, an exact (box, cylinder, plane) or first-order (ellipsoid) distance to
its surface; the tests use it to check that a labelled LiDAR point lies on its object.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Box", "Cylinder", "Ellipsoid", "GroundPlane", "Shape", "dot", "linear"]

# Rays parallel to a slab or axis would divide by zero; a tiny direction component keeps the arithmetic finite
# and gives the same answer (the ray meets the slab at a huge t, i.e. not at all).
_TINY = 1e-12
# Hits closer than this to the ray origin are ignored, so a ray cast *from* a surface point does not re-hit it.
_T_MIN = 1e-6


def linear(points: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """``points @ matrix.T`` for ``(R, 3)`` points and a ``(K, 3)`` matrix, as ``(R, K)``.

    Broadcast column by column instead of ``@``: a multithreaded BLAS on such skinny products gains nothing and,
    with the CPU shared (data-loader workers, parallel tests), its spinning threads made a sample several times
    slower.
    """
    return points[:, 0:1] * matrix[:, 0] + points[:, 1:2] * matrix[:, 1] + points[:, 2:3] * matrix[:, 2]


def dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot products ``(R,)`` of ``(R, 3)`` arrays: ``(a * b).sum(axis=1)`` added in the same order (so the
    same bits), without numpy's slow reduction over a length-3 axis."""
    return (a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1]) + a[:, 2] * b[:, 2]


def _safe(d: np.ndarray) -> np.ndarray:
    return np.where(np.abs(d) < _TINY, np.where(d < 0, -_TINY, _TINY), d)


def _to_local(points: np.ndarray, center: np.ndarray, yaw: float) -> np.ndarray:
    """Rotate ``(R, 3)`` points (or directions, with ``center = 0``) into a frame yawed by ``yaw``."""
    rel = points - center
    if yaw == 0.0:  # buildings, hedges: skip the rotation
        return rel
    c, s = np.cos(yaw), np.sin(yaw)
    out = np.empty_like(rel)
    out[:, 0] = c * rel[:, 0] + s * rel[:, 1]
    out[:, 1] = -s * rel[:, 0] + c * rel[:, 1]
    out[:, 2] = rel[:, 2]
    return out


def _to_world(vectors: np.ndarray, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    out = np.empty_like(vectors)
    out[:, 0] = c * vectors[:, 0] - s * vectors[:, 1]
    out[:, 1] = s * vectors[:, 0] + c * vectors[:, 1]
    out[:, 2] = vectors[:, 2]
    return out


def _nearest_positive(t0: np.ndarray, t1: np.ndarray) -> np.ndarray:
    """The smaller root above ``_T_MIN``, else the larger one, else ``inf`` (inputs may hold NaN for misses)."""
    t = np.where(t0 > _T_MIN, t0, np.where(t1 > _T_MIN, t1, np.inf))
    return np.where(np.isnan(t), np.inf, t)


@dataclass(frozen=True)
class Shape:
    """Common interface; see the module docstring."""

    def intersect(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Ray parameter of the first hit.

        Args:
            origins: ``(R, 3)`` (or ``(1, 3)``, broadcast) float64 ray origins.
            directions: ``(R, 3)`` float64 ray directions (any length; ``t`` is in units of their length).

        Returns:
            ``(R,)`` float64 ``t`` of the entry point, ``inf`` where the ray misses.
        """
        raise NotImplementedError

    def normal(self, points: np.ndarray) -> np.ndarray:
        """``(R, 3)`` unit outward normals at ``(R, 3)`` surface points."""
        raise NotImplementedError

    def distance(self, points: np.ndarray) -> np.ndarray:
        """``(R,)`` unsigned distance of ``(R, 3)`` points to the surface (see the module docstring)."""
        raise NotImplementedError

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        """``(center (3,), radius)`` of a sphere enclosing the shape, for culling."""
        raise NotImplementedError

    def corners(self) -> np.ndarray:
        """``(8, 3)`` corners of a box enclosing the shape, for culling in the camera image."""
        raise NotImplementedError


@dataclass(frozen=True)
class GroundPlane(Shape):
    """The plane ``z = height`` (infinite; the sensors' maximum range bounds it)."""

    height: float

    def intersect(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        dz = _safe(directions[:, 2])
        t = (self.height - origins[:, 2]) / dz
        return np.where(t > _T_MIN, t, np.inf)

    def normal(self, points: np.ndarray) -> np.ndarray:
        out = np.zeros_like(points)
        out[:, 2] = 1.0
        return out

    def distance(self, points: np.ndarray) -> np.ndarray:
        return np.abs(points[:, 2] - self.height)

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        return np.zeros(3), np.inf

    def corners(self) -> np.ndarray:
        raise ValueError("the ground plane is unbounded; it is never culled")


@dataclass(frozen=True)
class Box(Shape):
    """A box of half extents ``half`` (along its own x, y, z) centred at ``center``, yawed by ``yaw``."""

    center: np.ndarray
    half: np.ndarray
    yaw: float = 0.0

    def intersect(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        o = _to_local(origins, self.center, self.yaw)
        d = _to_local(directions, np.zeros(3), self.yaw)
        # Slab method, one axis at a time: numpy reductions over a length-3 axis are slow on big batches.
        t_near = np.full(d.shape[0], -np.inf)
        t_far = np.full(d.shape[0], np.inf)
        for axis in range(3):  # the three slabs, not the rays
            inv = 1.0 / _safe(d[:, axis])
            t_a = (-self.half[axis] - o[:, axis]) * inv
            t_b = (self.half[axis] - o[:, axis]) * inv
            np.maximum(t_near, np.minimum(t_a, t_b), out=t_near)  # enter the last slab, leave the first
            np.minimum(t_far, np.maximum(t_a, t_b), out=t_far)
        hit = (t_far >= t_near) & (t_far > _T_MIN)
        return np.where(hit, np.where(t_near > _T_MIN, t_near, t_far), np.inf)

    def normal(self, points: np.ndarray) -> np.ndarray:
        p = _to_local(points, self.center, self.yaw)
        # The face a surface point lies on is the axis where it is closest to the half extent (relative).
        axis = np.argmax(np.abs(p) / self.half, axis=1)
        local = np.zeros_like(p)
        rows = np.arange(p.shape[0])
        local[rows, axis] = np.sign(p[rows, axis])
        return _to_world(local, self.yaw)

    def distance(self, points: np.ndarray) -> np.ndarray:
        q = np.abs(_to_local(points, self.center, self.yaw)) - self.half
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
        inside = np.minimum(q.max(axis=1), 0.0)
        return np.abs(outside + inside)

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        return self.center, float(np.linalg.norm(self.half))

    def corners(self) -> np.ndarray:
        signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=np.float64)
        return _to_world(signs * self.half, self.yaw) + self.center


@dataclass(frozen=True)
class Cylinder(Shape):
    """A vertical cylinder of ``radius`` around ``(x, y)`` from ``z0`` to ``z1`` (with caps)."""

    x: float
    y: float
    z0: float
    z1: float
    radius: float

    def intersect(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        ox, oy, oz = origins[:, 0] - self.x, origins[:, 1] - self.y, origins[:, 2]
        dx, dy, dz = directions[:, 0], directions[:, 1], _safe(directions[:, 2])
        a = np.maximum(dx * dx + dy * dy, _TINY)
        b = ox * dx + oy * dy
        c = ox * ox + oy * oy - self.radius**2
        disc = b * b - a * c
        with np.errstate(invalid="ignore"):
            root = np.sqrt(disc)
        t_side0, t_side1 = (-b - root) / a, (-b + root) / a
        # Keep side hits within the height range; NaN (no real root) compares false and drops out.
        t_side = np.full_like(a, np.inf)
        for t_s in (t_side1, t_side0):  # two roots, not a loop over rays; the nearer root is written last
            z = oz + t_s * directions[:, 2]
            ok = (t_s > _T_MIN) & (z >= self.z0) & (z <= self.z1)
            t_side = np.where(ok & (t_s < t_side), t_s, t_side)
        t_cap = np.full_like(a, np.inf)
        for z_cap in (self.z0, self.z1):
            t_c = (z_cap - oz) / dz
            rx, ry = ox + t_c * dx, oy + t_c * dy
            ok = (t_c > _T_MIN) & (rx * rx + ry * ry <= self.radius**2)
            t_cap = np.where(ok & (t_c < t_cap), t_c, t_cap)
        return np.minimum(t_side, t_cap)

    def normal(self, points: np.ndarray) -> np.ndarray:
        rx, ry = points[:, 0] - self.x, points[:, 1] - self.y
        rho = np.maximum(np.hypot(rx, ry), _TINY)
        side_gap = np.abs(rho - self.radius)
        cap_gap = np.minimum(np.abs(points[:, 2] - self.z0), np.abs(points[:, 2] - self.z1))
        on_cap = cap_gap < side_gap
        up = np.where(np.abs(points[:, 2] - self.z1) < np.abs(points[:, 2] - self.z0), 1.0, -1.0)
        out = np.stack([rx / rho, ry / rho, np.zeros_like(rho)], axis=1)
        out[on_cap] = 0.0
        out[on_cap, 2] = up[on_cap]
        return out

    def distance(self, points: np.ndarray) -> np.ndarray:
        radial = np.hypot(points[:, 0] - self.x, points[:, 1] - self.y) - self.radius
        mid, half = 0.5 * (self.z0 + self.z1), 0.5 * (self.z1 - self.z0)
        axial = np.abs(points[:, 2] - mid) - half
        outside = np.hypot(np.maximum(radial, 0.0), np.maximum(axial, 0.0))
        inside = np.minimum(np.maximum(radial, axial), 0.0)
        return np.abs(outside + inside)

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        center = np.array([self.x, self.y, 0.5 * (self.z0 + self.z1)])
        return center, float(np.hypot(self.radius, 0.5 * (self.z1 - self.z0)))

    def corners(self) -> np.ndarray:
        r = self.radius
        return np.array(
            [[self.x + i * r, self.y + j * r, z] for i in (-1, 1) for j in (-1, 1) for z in (self.z0, self.z1)]
        )


@dataclass(frozen=True)
class Ellipsoid(Shape):
    """An ellipsoid of semi-axes ``radii`` (its own x, y, z) centred at ``center``, yawed by ``yaw``.

    ``hole`` > 0 makes a wheel of a thin ellipsoid (small ``radii[1]``): rays meeting it within ``hole`` times the
    radius of its centre in its own x-z plane pass through, as through the spokes of a bicycle wheel, so both
    sensors see only the tyre ring.
    """

    center: np.ndarray
    radii: np.ndarray
    yaw: float = 0.0
    hole: float = 0.0

    def intersect(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        # In coordinates scaled by the radii the ellipsoid is the unit sphere; t is unchanged by the scaling.
        o = _to_local(origins, self.center, self.yaw) / self.radii
        d = _to_local(directions, np.zeros(3), self.yaw) / self.radii
        a = np.maximum(dot(d, d), _TINY)
        b = dot(o, d)
        c = dot(o, o) - 1.0
        disc = b * b - a * c
        with np.errstate(invalid="ignore"):
            root = np.sqrt(disc)
        t0, t1 = (-b - root) / a, (-b + root) / a
        if self.hole > 0.0:
            for t in (t0, t1):  # entry and exit point, not a loop over rays
                q = o + np.where(np.isfinite(t), t, 0.0)[:, None] * d
                t[q[:, 0] ** 2 + q[:, 2] ** 2 < self.hole**2] = np.nan
        return _nearest_positive(t0, t1)

    def normal(self, points: np.ndarray) -> np.ndarray:
        grad = _to_local(points, self.center, self.yaw) / self.radii**2
        grad /= np.maximum(np.linalg.norm(grad, axis=1, keepdims=True), _TINY)
        return _to_world(grad, self.yaw)

    def distance(self, points: np.ndarray) -> np.ndarray:
        # First-order distance |f| / |grad f| of f = |p / r| - 1: exact on the surface, good within millimetres.
        p = _to_local(points, self.center, self.yaw)
        scaled = np.maximum(np.linalg.norm(p / self.radii, axis=1), _TINY)
        grad = np.linalg.norm(p / self.radii**2, axis=1) / scaled
        return np.abs(scaled - 1.0) / np.maximum(grad, _TINY)

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        return self.center, float(self.radii.max())

    def corners(self) -> np.ndarray:
        signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=np.float64)
        return _to_world(signs * self.radii, self.yaw) + self.center
