"""Camera: smoke, exceptions, shapes, values against OpenCV and kornia, gradients, torch.compile.

References: ``cv2.projectPoints`` (OpenCV's own distortion model, float64) for the distorted camera, on synthetic
lenses and on the bundled OpenCalib camera; kornia's ``PinholeCamera.project`` and ``project_points`` for the
pinhole camera; and, for :meth:`Camera.correspondences`, the visibility rule of the module docstring (in front,
``0 <= uv + 0.5 < (W, H)``) applied to OpenCV's pixels of a hand-made range image.

Gradients flow from the pixels to the points, the intrinsics, the extrinsic and the distortion coefficients; the
visibility of a correspondence is piecewise constant (a boolean). Under ``--dtype bfloat16`` / ``float16`` the
points are in that dtype and the camera in float32: a half-precision rotation is off orthonormal by more than the
camera's 1e-4 tolerance, and the projection computes in the points' dtype anyway.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch
from kornia.geometry.camera import PinholeCamera
from kornia.geometry.camera.perspective import project_points
from kornia.geometry.linalg import transform_points

from fuseseg_geo import Camera, RangeImage

K = np.array([[700.0, 0.0, 330.25], [0.0, 690.0, 241.5], [0.0, 0.0, 1.0]])
SIZE = (480, 640)
# A LiDAR of KITTI's axes (x forward, y left, z up), the camera yawed by 10 degrees and offset.
_YAW = np.radians(10.0)
LIDAR_TO_CAMERA = np.array(
    [
        [np.sin(_YAW), -np.cos(_YAW), 0.0, 0.05],
        [0.0, 0.0, -1.0, -0.1],
        [np.cos(_YAW), np.sin(_YAW), 0.0, 0.2],
        [0.0, 0.0, 0.0, 1.0],
    ]
)
DISTORTION = {
    4: np.array([-0.28, 0.07, 1e-3, -1.5e-3]),
    5: np.array([-0.28, 0.07, 1e-3, -1.5e-3, 0.01]),
    8: np.array([-0.28, 0.07, 1e-3, -1.5e-3, 0.01, 0.02, -0.01, 0.004]),
}


def _points(n: int, seed: int = 0, spread: float = 0.5) -> np.ndarray:
    """Points 2..30 m ahead of the camera within about ``spread`` of the normalised plane (plus the offset)."""
    rng = np.random.default_rng(seed)
    depth = rng.uniform(2.0, 30.0, n)
    camera = np.stack([rng.uniform(-spread, spread, n) * depth, rng.uniform(-spread, spread, n) * depth, depth], 1)
    inverse = np.linalg.inv(LIDAR_TO_CAMERA)
    return camera @ inverse[:3, :3].T + inverse[:3, 3]


def _opencv(intrinsics: np.ndarray, extrinsic: np.ndarray, distortion: np.ndarray | None, xyz: np.ndarray):
    # The points go to the camera frame in numpy and OpenCV projects them with a zero pose: Rodrigues would
    # replace a file's rounded (not exactly orthonormal) rotation by the nearest rotation.
    camera = xyz.astype(np.float64) @ extrinsic[:3, :3].T + extrinsic[:3, 3]
    uv, _ = cv2.projectPoints(camera, np.zeros(3), np.zeros(3), intrinsics, distortion)
    return uv[:, 0]


def _matrix_dtype(dtype: torch.dtype) -> torch.dtype:
    """The camera's own dtype for points in ``dtype``: half-precision matrices are refused (their rounded rotation
    is off orthonormal by more than the 1e-4 tolerance), and :meth:`Camera.project` computes in the points' dtype
    whatever the camera's."""
    return dtype if dtype in (torch.float32, torch.float64) else torch.float32


def _pixel_atol(dtype: torch.dtype) -> float:
    """Absolute pixel tolerance: about ten roundings of ``dtype`` at pixel coordinates of up to ~2000."""
    return 1e-6 if dtype == torch.float64 else 1e4 * torch.finfo(dtype).eps


def _camera(count: int | None = None, dtype: torch.dtype = torch.float64) -> Camera:
    dist = None if count is None else torch.tensor(DISTORTION[count], dtype=dtype)
    return Camera(torch.tensor(K, dtype=dtype), torch.tensor(LIDAR_TO_CAMERA, dtype=dtype), SIZE, dist)


def _range_image(xyz: np.ndarray, mask: np.ndarray) -> RangeImage:
    """A ``(5, H, W)`` range image that shows ``xyz`` (row-major) in the true pixels of ``mask``."""
    height, width = mask.shape
    data = torch.zeros(5, height, width)
    rows, cols = np.nonzero(mask)
    data[:3, rows, cols] = torch.from_numpy(xyz[: len(rows)].T).float()
    data[3, rows, cols] = torch.from_numpy(np.linalg.norm(xyz[: len(rows)], axis=1)).float()
    index = torch.full((height, width), -1, dtype=torch.int64)
    index[rows, cols] = torch.arange(len(rows))
    pixel = torch.from_numpy(np.stack([rows, cols], 1)).long()
    return RangeImage(data, torch.from_numpy(mask), index, pixel)


class TestCamera:
    @pytest.mark.parametrize("count", [None, 5])
    def test_smoke(self, count: int | None, device: torch.device, dtype: torch.dtype) -> None:
        camera = _camera(count).to(device)
        xyz = torch.from_numpy(_points(4)).to(device, dtype)
        uv, depth = camera.project(xyz)
        assert uv.shape == (4, 2) and depth.shape == (4,)
        assert uv.dtype == depth.dtype == dtype and uv.device.type == device.type
        assert camera.visible(uv, depth).dtype == torch.bool
        pinhole = camera.to_kornia()
        assert isinstance(pinhole, PinholeCamera) and pinhole.batch_size == 1
        assert Camera.from_kornia(pinhole).image_size == SIZE

    @pytest.mark.parametrize(
        ("kwargs", "name"),
        [
            ({"intrinsics": np.eye(4)}, "intrinsics"),
            ({"intrinsics": K.tolist()}, "intrinsics"),
            ({"intrinsics": K * np.array([[1.0], [1.0], [2.0]])}, "intrinsics"),
            ({"intrinsics": K * np.array([[-1.0], [1.0], [1.0]])}, "intrinsics"),
            ({"intrinsics": np.where(np.eye(3) == 1, np.nan, K)}, "intrinsics"),
            ({"lidar_to_camera": LIDAR_TO_CAMERA[:3]}, "lidar_to_camera"),
            ({"lidar_to_camera": LIDAR_TO_CAMERA * np.array([1.01, 1.0, 1.0, 1.0])}, "lidar_to_camera"),
            ({"lidar_to_camera": LIDAR_TO_CAMERA @ np.diag([1.0, -1.0, 1.0, 1.0])}, "lidar_to_camera"),
            ({"lidar_to_camera": np.full((4, 4), np.inf)}, "lidar_to_camera"),
            ({"image_size": (0, 640)}, "image_size"),
            ({"image_size": (480,)}, "image_size"),
            ({"image_size": (480.0, 640)}, "image_size"),
            ({"distortion": np.zeros(6)}, "distortion"),
            ({"distortion": np.zeros((1, 4))}, "distortion"),
            ({"distortion": np.array([0.1, np.nan, 0.0, 0.0])}, "distortion"),
        ],
    )
    def test_exception_constructor(self, kwargs: dict, name: str) -> None:
        args = {"intrinsics": K, "lidar_to_camera": LIDAR_TO_CAMERA, "image_size": SIZE, **kwargs}
        with pytest.raises((ValueError, TypeError), match=name):
            Camera(**args)

    @pytest.mark.parametrize("half", [torch.float16, torch.bfloat16])
    def test_exception_half_precision_camera(self, half: torch.dtype) -> None:
        # Refused by name, not as a "not rigid" extrinsic: the rounded rotation really is off orthonormal by more
        # than the 1e-4 tolerance, while float32 keeps it within it. Half-precision points still project.
        rotation = torch.tensor(LIDAR_TO_CAMERA[:3, :3])
        for dtype, rigid in ((half, False), (torch.float32, True)):
            rounded = rotation.to(dtype).double()
            error = float((rounded.T @ rounded - torch.eye(3, dtype=torch.float64)).abs().max())
            assert (error <= 1e-4) == rigid, (dtype, error)
        with pytest.raises(ValueError, match=f"intrinsics is {half}: half-precision cameras are not supported"):
            _camera().to(dtype=half)
        with pytest.raises(ValueError, match=f"lidar_to_camera is {half}: half-precision"):
            Camera(K, torch.tensor(LIDAR_TO_CAMERA, dtype=half), SIZE)
        with pytest.raises(ValueError, match=f"distortion is {half}: half-precision"):
            Camera(K, LIDAR_TO_CAMERA, SIZE, torch.tensor(DISTORTION[5], dtype=half))
        camera = _camera(5).to(dtype=torch.float32)
        xyz = torch.from_numpy(_points(20, seed=9))
        uv, depth = camera.project(xyz.to(half))
        assert uv.dtype == depth.dtype == half
        reference = torch.from_numpy(_opencv(K, LIDAR_TO_CAMERA, DISTORTION[5], xyz.to(half).double().numpy()))
        torch.testing.assert_close(uv.double(), reference, rtol=0, atol=_pixel_atol(half))

    @pytest.mark.parametrize("xyz", [np.zeros((5, 2)), np.zeros(3), [[1.0, 2.0, 3.0]]], ids=["N2", "1d", "list"])
    def test_exception_project(self, xyz: object) -> None:
        with pytest.raises((ValueError, TypeError), match="xyz"):
            _camera().project(xyz)

    def test_exception_correspondences_and_kornia(self) -> None:
        camera = _camera()
        image = _range_image(_points(4), np.eye(4, 6, dtype=bool))
        with pytest.raises(ValueError, match="image_size"):
            camera.correspondences(image, (479, 640))
        batched = RangeImage(image.data[None], image.mask[None], image.index[None], image.pixel[None])
        with pytest.raises(ValueError, match="range_image.data"):
            camera.correspondences(batched)
        one = camera.to_kornia()
        two = PinholeCamera(*(torch.cat([t, t]) for t in (one.intrinsics, one.extrinsics, one.height, one.width)))
        with pytest.raises(ValueError, match="pinhole"):
            Camera.from_kornia(two)
        half = camera.to_kornia()
        half.height[0] = 479.5
        with pytest.raises(ValueError, match="pinhole"):
            Camera.from_kornia(half)

    @pytest.mark.parametrize("lead", [(), (1,), (3,), (2, 4)])
    @pytest.mark.parametrize("num", [0, 1, 17])
    @pytest.mark.parametrize("count", [None, 8])
    def test_cardinality_project(
        self, lead: tuple[int, ...], num: int, count: int | None, device: torch.device
    ) -> None:
        camera = _camera(count).to(device)
        size = int(np.prod(lead, dtype=np.int64)) * num
        xyz = torch.from_numpy(_points(size)).reshape(*lead, num, 3).to(device, torch.float32)
        uv, depth = camera.project(xyz)
        assert uv.shape == (*lead, num, 2) and depth.shape == (*lead, num)
        assert camera.visible(uv, depth).shape == (*lead, num)
        assert torch.isfinite(uv).all()  # points within the lens' radius

    def test_cardinality_integer_points_are_float64(self) -> None:
        uv, depth = _camera().project(np.array([[10, 1, 0], [20, -2, 1]]))
        assert uv.dtype == depth.dtype == torch.float64

    @pytest.mark.parametrize("count", [None, 4])
    def test_cardinality_behind_the_camera(self, count: int | None) -> None:
        # Documented: a point behind the camera gets the pixel of its mirror image through the camera centre, a
        # negative depth, and is never visible.
        camera = _camera(count)
        ahead = torch.from_numpy(_points(20, seed=1, spread=0.3))
        camera_xyz = transform_points(camera.lidar_to_camera, ahead)
        mirrored = transform_points(torch.linalg.inv(camera.lidar_to_camera), -camera_xyz)
        uv, depth = camera.project(ahead)
        back_uv, back_depth = camera.project(mirrored)
        torch.testing.assert_close(back_depth, -depth)
        torch.testing.assert_close(back_uv, uv, rtol=0, atol=1e-8)
        assert camera.visible(uv, depth).any() and not camera.visible(back_uv, back_depth).any()

    def test_cardinality_depth_zero_and_folded_points_are_not_finite(self) -> None:
        on_plane = torch.tensor([[1.0, 2.0, 0.0], [0.0, 0.0, 0.0]], dtype=torch.float64)  # depth exactly 0
        for dist in (None, DISTORTION[5]):
            camera = Camera(K, np.eye(4), SIZE, dist)
            uv, depth = camera.project(on_plane)
            assert (depth == 0).all() and not torch.isfinite(uv).any() and not camera.visible(uv, depth).any()
        barrel = Camera(K, LIDAR_TO_CAMERA, SIZE, np.array([-0.5, 0.0, 0.0, 0.0]))  # turns back at r ~ 0.82
        wide = torch.from_numpy(_points(200, seed=2, spread=2.0))
        camera_xyz = transform_points(barrel.lidar_to_camera, wide)
        radius = (camera_xyz[:, :2] / camera_xyz[:, 2:]).norm(dim=1)
        uv, depth = barrel.project(wide)
        folded = radius > barrel.max_radius
        assert folded.any() and (~folded).any()
        assert torch.isnan(uv[folded]).all() and torch.isfinite(uv[~folded]).all()
        assert not barrel.visible(uv, depth)[folded].any()
        # in correspondences: never valid, and no image position (zero)
        corr = barrel.correspondences(_range_image(wide.numpy(), np.ones((10, 20), bool)))
        stored_uv, _ = barrel.project(wide.float().double())  # the range image holds float32
        folded = torch.isnan(stored_uv).any(1)
        assert folded.any() and not corr.valid[folded].any() and (corr.image_xy[folded] == 0).all()
        assert corr.valid.any()

    def test_cardinality_folding_beyond_radius_20_is_never_visible(self) -> None:
        # k1 = 0.1, k2 = -1e-4: r (1 + k1 r^2 + k2 r^4) grows up to r ~ 24.5, then falls through 0 at r ~ 31.78
        k1, k2 = 0.1, -1e-4
        root = math.sqrt((k1 + math.sqrt(k1 * k1 - 4 * k2)) / (-2 * k2))
        camera = Camera(K, np.eye(4), SIZE, np.array([k1, k2, 0.0, 0.0, 0.0]))
        folded = torch.tensor([[root - 1e-3, 0.0, 1.0]], dtype=torch.float64)  # 88.2 degrees off the axis
        reference = _opencv(K, np.eye(4), np.array([k1, k2, 0.0, 0.0, 0.0]), folded.numpy())
        assert 0 <= reference[0, 0] < SIZE[1]  # the model itself puts it inside the image
        uv, depth = camera.project(folded)
        assert not camera.visible(uv, depth).any()

    @pytest.mark.parametrize("count", [5, 8])
    def test_feature_max_radius_against_brute_force(self, count: int) -> None:
        # The first radius where r * radial(r) stops growing (or the radial factor turns non-positive: a pole of the
        # rational model), found here on a fine geometric grid of radii out to 1e4 (89.99 degrees off the axis).
        rng = np.random.default_rng(count)
        radii = np.geomspace(1e-4, 1e4, 400_001)
        step = radii[1] / radii[0] - 1  # relative grid spacing
        finite = 0
        for _ in range(12):
            k = np.zeros(8)
            k[[0, 1, 4]] = rng.normal(0.0, [0.3, 0.1, 0.03])
            if count == 8:
                k[5:] = rng.normal(0.0, [0.5, 0.1, 0.03])
            s = radii * radii
            radial = (1 + k[0] * s + k[1] * s**2 + k[4] * s**3) / (1 + k[5] * s + k[6] * s**2 + k[7] * s**3)
            distorted = radii * radial
            turn = np.flatnonzero((np.diff(distorted) <= 0) | ~np.isfinite(distorted[1:]) | (radial[1:] <= 0))
            max_radius = Camera(K, np.eye(4), SIZE, k[:count]).max_radius
            if turn.size == 0:
                assert max_radius == math.inf or max_radius > radii[-1], k
            else:
                finite += 1
                assert max_radius == pytest.approx(radii[turn[0]], rel=3 * step), k
        assert finite >= 4  # the draws exercise the turning points, not only lenses that always grow

    def test_feature_max_radius_by_hand(self) -> None:
        # r (1 + k1 r^2 + k2 r^4) turns where 1 + 3 k1 r^2 + 5 k2 r^4 = 0; r / (1 + k4 r^2) where 1 - k4 r^2 = 0;
        # r / (1 - r^2 / 4) runs into its pole at r = 2 while still growing; r (1 + r^2) / (1 + r^2) never turns.
        k1, k2 = 0.1, -1e-4
        lenses = [
            ([k1, k2, 0.0, 0.0, 0.0], math.sqrt((-3 * k1 - math.sqrt(9 * k1 * k1 - 20 * k2)) / (10 * k2))),
            ([0.0, 0.0, 0.0, 0.0, 0.0, 0.25, 0.0, 0.0], 2.0),
            ([0.0, 0.0, 0.0, 0.0, 0.0, -0.25, 0.0, 0.0], 2.0),
            ([1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0], math.inf),
            ([0.2, 0.05, 0.0, 0.0], math.inf),
        ]
        for dist, expected in lenses:
            assert Camera(K, np.eye(4), SIZE, np.array(dist)).max_radius == pytest.approx(expected, rel=1e-12), dist

    @pytest.mark.parametrize("count", [4, 5, 8])
    def test_feature_against_opencv(self, count: int, dtype: torch.dtype, tolerance: object) -> None:
        camera = _camera(count, _matrix_dtype(dtype))
        xyz = torch.from_numpy(_points(300, seed=count)).to(dtype)
        uv, _ = camera.project(xyz)
        expected = _opencv(K, LIDAR_TO_CAMERA, DISTORTION[count], xyz.double().numpy())
        rtol, _ = tolerance(dtype)
        torch.testing.assert_close(uv.double(), torch.from_numpy(expected), rtol=rtol, atol=_pixel_atol(dtype))

    def test_feature_against_opencv_real_camera(self, opencalib: object, dtype: torch.dtype, tolerance: object) -> None:
        # Every point in front of the bundled distorted 1920 x 1200 camera within 63 degrees of its axis (normalised
        # radius 2), not only those that land in the image.
        camera = opencalib.camera.to(dtype=_matrix_dtype(dtype))
        xyz = torch.from_numpy(opencalib.xyz).to(dtype)
        uv, depth = camera.project(xyz)
        camera_xyz = transform_points(opencalib.camera.lidar_to_camera, xyz.double())
        kept = (depth > 0) & ((camera_xyz[:, :2] / camera_xyz[:, 2:]).norm(dim=1) < 2.0)
        assert int(kept.sum()) > 30000 and int(camera.visible(uv, depth).sum()) < 0.5 * int(kept.sum())
        extrinsic = opencalib.camera.lidar_to_camera.double().numpy()
        distortion = opencalib.camera.distortion.double().numpy()
        expected = _opencv(opencalib.camera.intrinsics.double().numpy(), extrinsic, distortion, xyz.double().numpy())
        rtol, _ = tolerance(dtype)
        torch.testing.assert_close(
            uv[kept].double(), torch.from_numpy(expected)[kept], rtol=rtol, atol=_pixel_atol(dtype)
        )

    def test_feature_pinhole_against_kornia(self, dtype: torch.dtype, tolerance: object) -> None:
        camera = _camera(dtype=_matrix_dtype(dtype))
        xyz = torch.from_numpy(_points(200, seed=3))
        uv, depth = camera.project(xyz.to(dtype))
        assert uv.dtype == depth.dtype == dtype
        rtol, atol = tolerance(dtype)
        camera_xyz = transform_points(torch.tensor(LIDAR_TO_CAMERA), xyz)
        reference = project_points(camera_xyz, torch.tensor(K))
        torch.testing.assert_close(uv.double(), reference, rtol=rtol, atol=_pixel_atol(dtype))
        torch.testing.assert_close(depth.double(), camera_xyz[:, 2], rtol=rtol, atol=atol)
        kornia_uv = camera.to_kornia().project(xyz.to(camera.dtype)[None])[0]
        torch.testing.assert_close(kornia_uv.double(), reference, rtol=rtol, atol=_pixel_atol(camera.dtype))
        # and against OpenCV without distortion
        expected = torch.from_numpy(_opencv(K, LIDAR_TO_CAMERA, None, xyz.numpy()))
        torch.testing.assert_close(uv.double(), expected, rtol=rtol, atol=_pixel_atol(dtype))

    def test_feature_skew_by_hand(self) -> None:
        # OpenCV and kornia's project_points take fx, fy, cx, cy only: a skewed K is checked against K x / z.
        skewed = K + np.array([[0.0, 3.5, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
        xyz = _points(50, seed=12)
        camera_xyz = xyz @ LIDAR_TO_CAMERA[:3, :3].T + LIDAR_TO_CAMERA[:3, 3]
        homogeneous = camera_xyz @ skewed.T
        uv, _ = Camera(skewed, LIDAR_TO_CAMERA, SIZE).project(xyz)
        np.testing.assert_allclose(uv.numpy(), homogeneous[:, :2] / homogeneous[:, 2:], rtol=1e-12)

    @pytest.mark.parametrize("count", [None, 5])
    def test_feature_kornia_round_trip(self, count: int | None) -> None:
        camera = _camera(count)
        pinhole = camera.to_kornia()
        # kornia's pinhole has no distortion: to_kornia drops it, from_kornia takes it back as an argument.
        np.testing.assert_array_equal(pinhole.intrinsics[0, :3, :3].numpy(), K)
        np.testing.assert_array_equal(pinhole.extrinsics[0].numpy(), LIDAR_TO_CAMERA)
        assert (int(pinhole.height[0]), int(pinhole.width[0])) == SIZE
        xyz = torch.from_numpy(_points(100, seed=4))
        torch.testing.assert_close(pinhole.project(xyz[None])[0], camera.pinhole().project(xyz)[0])
        back = Camera.from_kornia(pinhole, None if count is None else DISTORTION[count])
        assert back.image_size == camera.image_size
        assert torch.equal(back.project(xyz)[0], camera.project(xyz)[0])

    @pytest.mark.parametrize("count", [None, 5])
    def test_feature_correspondences_against_opencv(self, count: int | None) -> None:
        rng = np.random.default_rng(5)
        mask = rng.random((6, 40)) < 0.7
        xyz = _points(int(mask.sum()), seed=6, spread=0.6)  # some land outside the 640 x 480 image
        xyz[::7] = 2 * np.linalg.inv(LIDAR_TO_CAMERA)[:3, 3] - xyz[::7]  # and some behind the camera
        camera = _camera(count)
        corr = camera.correspondences(_range_image(xyz, mask))
        stored = xyz.astype(np.float32).astype(np.float64)  # the range image holds float32
        uv = _opencv(K, LIDAR_TO_CAMERA, DISTORTION.get(count), stored) + 0.5
        depth = (stored @ LIDAR_TO_CAMERA[:3, :3].T + LIDAR_TO_CAMERA[:3, 3])[:, 2]
        inside = (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < SIZE[1]) & (uv[:, 1] >= 0) & (uv[:, 1] < SIZE[0])
        assert inside.any() and not inside.all() and (depth < 0).any()
        rows, cols = np.nonzero(mask)
        np.testing.assert_array_equal(corr.range_xy.numpy(), np.stack([cols, rows], 1) + 0.5)
        np.testing.assert_array_equal(corr.valid.numpy(), inside)
        np.testing.assert_allclose(corr.image_xy.numpy()[depth > 0], uv[depth > 0], rtol=1e-6, atol=1e-3)
        assert (corr.image_xy[torch.from_numpy(depth < 0)] == 0).all()  # documented: zero behind the camera
        np.testing.assert_allclose(corr.depth.numpy(), depth, rtol=1e-6, atol=1e-5)

    def test_cardinality_correspondences_of_an_empty_range_image(self) -> None:
        corr = _camera(5).correspondences(_range_image(np.zeros((0, 3)), np.zeros((4, 8), bool)))
        assert corr.range_xy.shape == corr.image_xy.shape == (0, 2) and corr.valid.shape == corr.depth.shape == (0,)
        assert corr.image_xy.dtype == corr.depth.dtype == torch.float32 and corr.valid.dtype == torch.bool

    @pytest.mark.parametrize("count", [None, 4, 8])
    def test_gradcheck_points(self, count: int | None) -> None:
        camera = _camera(count)
        xyz = torch.from_numpy(_points(6, seed=7)).requires_grad_()
        assert torch.autograd.gradcheck(lambda p: camera.project(p), (xyz,), fast_mode=True)

    @pytest.mark.parametrize("count", [None, 5])
    def test_gradcheck_parameters(self, count: int | None) -> None:
        # Intrinsics as (fx, fy, cx, cy, skew): perturbing the zeros of K would make it fail its triangular check.
        xyz = torch.from_numpy(_points(5, seed=8))
        params = torch.tensor([K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]], requires_grad=True)
        extrinsic = torch.tensor(LIDAR_TO_CAMERA, requires_grad=True)
        dist = torch.tensor(DISTORTION[count] if count else np.zeros(4), requires_grad=True)

        def project(p: torch.Tensor, e: torch.Tensor, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            zero, one = p.new_zeros(()), p.new_ones(())
            rows = [(p[0], p[4], p[2]), (zero, p[1], p[3]), (zero, zero, one)]
            k = torch.stack([torch.stack(row) for row in rows])
            return Camera(k, e, SIZE, d if count else None).project(xyz)

        inputs = (params, extrinsic, dist)
        assert torch.autograd.gradcheck(project, inputs, fast_mode=True, check_undefined_grad=False)

    def test_gradcheck_to_kornia(self) -> None:
        xyz = torch.from_numpy(_points(5, seed=9))
        extrinsic = torch.tensor(LIDAR_TO_CAMERA, requires_grad=True)
        fn = lambda e: Camera(torch.tensor(K), e, SIZE).to_kornia().project(xyz[None])  # noqa: E731
        assert torch.autograd.gradcheck(fn, (extrinsic,), fast_mode=True)

    def test_gradcheck_visibility_is_piecewise_constant(self) -> None:
        xyz = torch.from_numpy(_points(50, seed=10, spread=0.6)).requires_grad_()
        camera = _camera(5)
        uv, depth = camera.project(xyz)
        visible = camera.visible(uv, depth)
        assert uv.requires_grad and not visible.requires_grad and visible.any() and not visible.all()

    @pytest.mark.parametrize("count", [None, 5])
    def test_dynamo(self, count: int | None, device: torch.device) -> None:
        camera = _camera(count).to(device, torch.float32)
        torch._dynamo.reset()
        compiled = torch.compile(camera.project, fullgraph=True, backend="aot_eager")
        xyz = torch.from_numpy(_points(40, seed=11)).to(device, torch.float32)
        for got, expected in zip(compiled(xyz), camera.project(xyz)):
            torch.testing.assert_close(got, expected, rtol=0, atol=0)
