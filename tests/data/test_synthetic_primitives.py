"""Ray intersection of the synthetic scenes' primitives against closed-form answers and a ray-marching check."""

from __future__ import annotations

import numpy as np
import pytest

from fuseseg.data.synthetic.primitives import Box, Cylinder, Ellipsoid, GroundPlane, Shape, dot


def _one(shape: Shape, origin: tuple[float, ...], direction: tuple[float, ...]) -> float:
    return float(shape.intersect(np.array([origin], float), np.array([direction], float))[0])


def _inside(shape: Shape, points: np.ndarray) -> np.ndarray:
    """Independent inside test (closed-form implicit functions, not the shapes' own code)."""
    if isinstance(shape, Box):
        c, s = np.cos(shape.yaw), np.sin(shape.yaw)
        rel = points - shape.center
        local = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], 1)
        return (np.abs(local) < shape.half).all(1)
    if isinstance(shape, Cylinder):
        radial = np.hypot(points[:, 0] - shape.x, points[:, 1] - shape.y)
        return (radial < shape.radius) & (points[:, 2] > shape.z0) & (points[:, 2] < shape.z1)
    assert isinstance(shape, Ellipsoid)
    c, s = np.cos(shape.yaw), np.sin(shape.yaw)
    rel = points - shape.center
    local = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], 1)
    return ((local / shape.radii) ** 2).sum(1) < 1.0


def test_sphere_box_cylinder_plane_closed_form() -> None:
    sphere = Ellipsoid(np.array([5.0, 0.0, 0.0]), np.ones(3))
    assert _one(sphere, (0, 0, 0), (1, 0, 0)) == pytest.approx(4.0)
    assert _one(sphere, (0, 0, 0), (2, 0, 0)) == pytest.approx(2.0)  # t in units of the direction's length
    assert _one(sphere, (5, 0, 0), (1, 0, 0)) == pytest.approx(1.0)  # from inside: the exit
    assert np.isinf(_one(sphere, (0, 0, 0), (0, 1, 0)))
    assert np.isinf(_one(sphere, (0, 0, 0), (-1, 0, 0)))  # behind the origin
    np.testing.assert_allclose(sphere.normal(np.array([[4.0, 0, 0]])), [[-1, 0, 0]], atol=1e-12)

    box = Box(np.array([10.0, 0.0, 0.0]), np.array([2.0, 1.0, 1.0]), yaw=np.pi / 2)  # long side along y
    assert _one(box, (0, 0, 0), (1, 0, 0)) == pytest.approx(9.0)
    assert _one(box, (10, -5, 0), (0, 1, 0)) == pytest.approx(3.0)
    assert np.isinf(_one(box, (0, 0, 1.5), (1, 0, 0)))
    np.testing.assert_allclose(box.normal(np.array([[9.0, 0.3, 0.2]])), [[-1, 0, 0]], atol=1e-12)

    cylinder = Cylinder(5.0, 0.0, -1.0, 1.0, 0.5)
    assert _one(cylinder, (0, 0, 0), (1, 0, 0)) == pytest.approx(4.5)
    assert _one(cylinder, (5, 0, 5), (0, 0, -1)) == pytest.approx(4.0)  # the top cap
    assert np.isinf(_one(cylinder, (0, 0, 2), (1, 0, 0)))
    np.testing.assert_allclose(cylinder.normal(np.array([[5.0, 0.1, 1.0]])), [[0, 0, 1]], atol=1e-12)

    ground = GroundPlane(-1.73)
    assert _one(ground, (0, 0, 0), (1, 0, -1)) == pytest.approx(1.73)
    assert np.isinf(_one(ground, (0, 0, 0), (1, 0, 0.1)))


def test_wheel_hole_lets_rays_through() -> None:
    wheel = Ellipsoid(np.array([5.0, 0.0, 0.0]), np.array([0.34, 0.025, 0.34]), yaw=0.0, hole=0.82)
    assert np.isinf(_one(wheel, (5, -3, 0), (0, 1, 0)))  # through the spokes
    assert _one(wheel, (5, -3, 0.32), (0, 1, 0)) < 3.0  # the tyre ring
    solid = Ellipsoid(wheel.center, wheel.radii)
    assert _one(solid, (5, -3, 0), (0, 1, 0)) == pytest.approx(3.0 - 0.025)


SHAPES = [
    Box(np.array([6.0, 1.0, 0.5]), np.array([1.5, 0.8, 0.6]), yaw=0.7),
    Box(np.array([6.0, -1.0, 0.0]), np.array([0.3, 2.0, 1.0])),
    Cylinder(5.0, -0.5, -1.0, 1.5, 0.7),
    Ellipsoid(np.array([5.0, 0.5, 0.3]), np.array([1.2, 0.5, 0.8]), yaw=-0.4),
]


@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: type(s).__name__)
def test_random_rays_hit_the_surface_first(shape: Shape) -> None:
    rng = np.random.default_rng(0)
    center, radius = shape.bounding_sphere()
    targets = center + rng.uniform(-1, 1, (400, 3)) * radius
    origins = rng.normal(0, 0.3, (400, 3))
    directions = targets - origins
    t = shape.intersect(origins, directions)
    hit = np.isfinite(t)
    assert 0.3 < hit.mean() < 1.0  # both hits and misses are exercised
    points = origins[hit] + t[hit, None] * directions[hit]
    assert shape.distance(points).max() < 1e-9  # the hit lies on the surface
    np.testing.assert_allclose(np.linalg.norm(shape.normal(points), axis=1), 1.0, atol=1e-9)
    # Ray marching: no point strictly before the hit is inside; misses never enter the shape.
    steps = np.linspace(0.0, 1.0, 300)[None, :, None]
    before = origins[hit, None] + steps * (t[hit, None, None] * 0.999) * directions[hit, None]
    assert not _inside(shape, before.reshape(-1, 3)).any()
    along = origins[~hit, None] + np.linspace(0.0, 3.0, 600)[None, :, None] * directions[~hit, None]
    assert not _inside(shape, along.reshape(-1, 3)).any()


def test_dot_has_the_bits_of_the_reduction() -> None:
    rng = np.random.default_rng(0)
    a = rng.normal(size=(100_000, 3)) * rng.uniform(0.01, 100.0, size=(100_000, 3))
    b = rng.normal(size=(100_000, 3))
    np.testing.assert_array_equal(dot(a, b), (a * b).sum(axis=1))
    np.testing.assert_array_equal(dot(a[::3], a[::3]), (a[::3] * a[::3]).sum(axis=1))  # strided rows too
