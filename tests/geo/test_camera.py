import json
import math

import cv2
import numpy as np
import pytest
import torch
from kornia.geometry.camera import PinholeCamera
from kornia.geometry.camera.perspective import project_points
from kornia.geometry.linalg import transform_points

from fuseseg_geo import Camera, LidarCameraCalibration, RangeProjector, samples

CALIB = samples.kitti_object_root() / "training" / "calib"
K = np.array([[800.0, 0.0, 640.5], [0.0, 780.0, 360.25], [0.0, 0.0, 1.0]])
# LiDAR x forward, y left, z up -> camera x right, y down, z forward
LIDAR_TO_CAMERA = np.array([[0.0, -1.0, 0.0, 0.1], [0.0, 0.0, -1.0, -0.2], [1.0, 0.0, 0.0, 0.3], [0.0, 0.0, 0.0, 1.0]])


def _cv2_project(camera: Camera, xyz: np.ndarray) -> np.ndarray:
    extrinsic = camera.lidar_to_camera.detach().double().numpy()
    rvec, _ = cv2.Rodrigues(extrinsic[:3, :3])
    dist = None if camera.distortion is None else camera.distortion.detach().double().numpy()
    uv, _ = cv2.projectPoints(xyz, rvec, extrinsic[:3, 3], camera.intrinsics.double().numpy(), dist)
    return uv[:, 0]


def _random_points(n: int = 2000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack([rng.uniform(2, 40, n), rng.uniform(-20, 20, n), rng.uniform(-3, 3, n)], 1)


class TestKitti:
    def test_camera_equals_the_calibration(self, frame):
        camera = frame.calibration.camera((375, 1242))
        xyz = torch.from_numpy(frame.points[:, :3].astype(np.float64))
        expected, depth = frame.calibration.project(xyz)
        uv, camera_depth = camera.project(xyz)
        front = depth > 0
        assert float((uv[front] - expected[front]).abs().max()) < 1e-6
        torch.testing.assert_close(camera_depth, depth, rtol=0, atol=1e-9)
        assert camera.distortion is None and camera.image_size == (375, 1242)

    def test_correspondences_equal_the_calibration(self, frame):
        camera = Camera.from_kitti_object(CALIB / f"{frame.name}.txt", (375, 1242))
        corr = camera.correspondences(frame.range_image)
        assert torch.equal(corr.valid, frame.correspondences.valid)
        torch.testing.assert_close(corr.image_xy, frame.correspondences.image_xy, rtol=0, atol=1e-4)
        assert torch.equal(corr.range_xy, frame.correspondences.range_xy)

    def test_calibration_without_image_size(self, frame):
        with pytest.raises(ValueError, match="image_size"):
            frame.calibration.camera()


class TestOpenCalib:
    def test_equals_opencv_with_distortion(self, opencalib):
        camera = opencalib.camera
        assert camera.distortion is not None and camera.image_size == (1200, 1920)
        uv, depth = camera.project(opencalib.xyz)
        visible = camera.visible(uv, depth)
        reference = _cv2_project(camera, opencalib.xyz)
        assert int(visible.sum()) > 5000
        error = np.abs(uv.numpy()[visible.numpy()] - reference[visible.numpy()]).max()
        assert error < 0.01
        # the same points are inside the image by OpenCV's positions
        inside = (reference[:, 0] >= -0.5) & (reference[:, 0] < 1919.5) & (reference[:, 1] >= -0.5)
        inside &= (reference[:, 1] < 1199.5) & (depth.numpy() > 0)
        assert (inside == visible.numpy()).mean() > 0.9999

    def test_distortion_matters(self, opencalib):
        uv, depth = opencalib.camera.project(opencalib.xyz)
        pinhole_uv, _ = opencalib.camera.pinhole().project(opencalib.xyz)
        visible = opencalib.camera.visible(uv, depth)
        shift = (uv - pinhole_uv)[visible].norm(dim=1)
        assert float(shift.median()) > 1.0  # ignoring the lens moves points by pixels
        # undistorting the distorted pixels gives back the pinhole pixels
        back = opencalib.camera.undistort_points(uv[visible][None])[0]
        assert float((back - pinhole_uv[visible]).abs().max()) < 1e-3

    def test_json_pair_equals_the_text_form(self, opencalib, tmp_path):
        camera = opencalib.camera
        matrix = lambda a: {"rows": a.shape[0], "cols": a.shape[1], "type": 6, "continuous": True,  # noqa: E731
                            "data": a.tolist()}  # fmt: skip
        intrinsic = {
            "center_camera-intrinsic": {
                "sensor_name": "center_camera",
                "param_type": "intrinsic",
                "param": {
                    "img_dist_w": 1920,
                    "img_dist_h": 1200,
                    "cam_K": matrix(camera.intrinsics.numpy()),
                    "cam_dist": matrix(camera.distortion.numpy()[None]),
                },
            }
        }
        extrinsic = {
            "top_center_lidar-to-center_camera-extrinsic": {
                "param_type": "extrinsic",
                "param": {"time_lag": 0, "sensor_calib": matrix(camera.lidar_to_camera.numpy())},
            }
        }
        (tmp_path / "center_camera-intrinsic.json").write_text(json.dumps(intrinsic))
        (tmp_path / "lidar-to-center_camera-extrinsic.json").write_text(json.dumps(extrinsic))
        loaded = Camera.from_opencalib(
            tmp_path / "center_camera-intrinsic.json", tmp_path / "lidar-to-center_camera-extrinsic.json"
        )
        assert loaded.image_size == camera.image_size
        torch.testing.assert_close(loaded.project(opencalib.xyz[:500])[0], camera.project(opencalib.xyz[:500])[0])

    def test_text_form_errors(self, tmp_path):
        path = tmp_path / "calib.txt"
        path.write_text("K: 1 0 0 0 1 0 0 0 1\nT: " + "0 " * 12 + "\n")
        with pytest.raises(ValueError, match="missing entry 'D'"):
            Camera.from_opencalib(path, image_size=(10, 10))
        path.write_text("K: 1 0 0 0 1 0 0 0 1\nD: 0 0 0\nT: " + "0 " * 12 + "\n")
        with pytest.raises(ValueError, match="'D' must hold 4 or 5 or 8"):
            Camera.from_opencalib(path, image_size=(10, 10))
        path.write_text("K: 1 0 0 0 1 0 0 0 1\nD: 0 0 0 0\nT: 1 0 0 0 0 1 0 0 0 0 1 0\n")
        with pytest.raises(FileNotFoundError, match="image_size"):
            Camera.from_opencalib(path)
        png = tmp_path / "calib.png"
        cv2.imwrite(str(png), np.zeros((4, 4, 3), np.uint8))
        with pytest.raises(ValueError, match="calib.png"):
            Camera.from_opencalib(png)
        assert Camera.from_opencalib(path).image_size == (4, 4)  # the image beside the file gives the size


class TestModel:
    @pytest.mark.parametrize("count", [4, 5, 8])
    def test_distortion_models_equal_opencv(self, count):
        dist = np.array([-0.21, 0.05, 1e-3, -2e-3, 0.01, 0.02, -0.01, 0.005])[:count]
        camera = Camera(K, LIDAR_TO_CAMERA, (720, 1280), dist)
        xyz = _random_points()
        uv, depth = camera.project(xyz)
        visible = camera.visible(uv, depth).numpy()
        assert visible.sum() > 500
        np.testing.assert_allclose(uv.numpy()[visible], _cv2_project(camera, xyz)[visible], atol=1e-6, rtol=0)

    def test_pinhole_is_k_times_the_camera_point(self):
        camera = Camera(K, LIDAR_TO_CAMERA, (720, 1280))
        xyz = _random_points(50)
        cam = xyz @ LIDAR_TO_CAMERA[:3, :3].T + LIDAR_TO_CAMERA[:3, 3]
        homo = cam @ K.T
        uv, depth = camera.project(xyz)
        np.testing.assert_allclose(uv.numpy(), homo[:, :2] / homo[:, 2:], rtol=1e-12)
        np.testing.assert_allclose(depth.numpy(), cam[:, 2], rtol=1e-12)
        batched, _ = camera.project(torch.from_numpy(xyz).float()[None].expand(3, -1, -1))
        assert batched.shape == (3, 50, 2) and batched.dtype == torch.float32

    def test_folded_points_are_never_visible(self):
        # a strong barrel lens whose radial polynomial turns back at r = 1 / sqrt(3 * 0.5)
        camera = Camera(K, LIDAR_TO_CAMERA, (720, 1280), np.array([-0.5, 0.0, 0.0, 0.0]))
        assert camera.max_radius == pytest.approx(1 / math.sqrt(1.5), abs=2e-3)
        wide = np.array([[1.0, -2.0, 0.0]])  # normalised radius ~2 (camera x = 2 at z = 1)
        uv, depth = camera.project(wide)
        assert torch.isnan(uv).all() and not camera.visible(uv, depth).any()
        opencv = _cv2_project(camera, wide)
        assert 0 <= opencv[0, 0] < 1280  # OpenCV folds it into the image

    def test_gradients_reach_the_extrinsic_and_the_points(self):
        extrinsic = torch.tensor(LIDAR_TO_CAMERA, requires_grad=True)
        points = torch.tensor(_random_points(20), requires_grad=True)
        camera = Camera(torch.tensor(K), extrinsic, (720, 1280), torch.tensor([-0.2, 0.05, 1e-3, 1e-3]))
        uv, depth = camera.project(points)
        (uv.square().mean() + depth.mean()).backward()
        assert extrinsic.grad is not None and bool(torch.isfinite(extrinsic.grad).all())
        assert float(extrinsic.grad[:3].abs().sum()) > 0 and float(points.grad.abs().sum()) > 0
        assert torch.autograd.gradcheck(
            lambda e: Camera(torch.tensor(K), e, (720, 1280), torch.tensor([-0.2, 0.05, 1e-3, 1e-3])).project(
                points.detach()[:4]
            )[0],
            (torch.tensor(LIDAR_TO_CAMERA, requires_grad=True),),
            fast_mode=True,
            check_undefined_grad=False,
        )

    def test_kornia_round_trip_and_project_points(self):
        camera = Camera(K, LIDAR_TO_CAMERA, (720, 1280))
        pinhole = camera.to_kornia()
        assert isinstance(pinhole, PinholeCamera)
        xyz = torch.from_numpy(_random_points(100))
        uv, _ = camera.project(xyz)
        torch.testing.assert_close(pinhole.project(xyz[None])[0], uv, rtol=1e-10, atol=1e-9)
        reference = project_points(transform_points(torch.tensor(LIDAR_TO_CAMERA), xyz), torch.tensor(K))
        torch.testing.assert_close(reference, uv, rtol=1e-10, atol=1e-9)
        back = Camera.from_kornia(pinhole)
        assert back.image_size == (720, 1280)
        torch.testing.assert_close(back.project(xyz)[0], uv)

    def test_hflip_mirrors_the_pixels(self):
        camera = Camera(K, LIDAR_TO_CAMERA, (720, 1280), np.array([-0.2, 0.05, 1e-3, 2e-3, 0.01]))
        xyz = _random_points(300)
        uv, depth = camera.project(xyz)
        flipped_uv, flipped_depth = camera.hflip().project(xyz * np.array([1.0, -1.0, 1.0]))
        torch.testing.assert_close(flipped_uv[:, 0], 1279 - uv[:, 0], rtol=0, atol=1e-9)
        torch.testing.assert_close(flipped_uv[:, 1], uv[:, 1], rtol=0, atol=1e-9)
        torch.testing.assert_close(flipped_depth, depth)

    def test_resized_scales_corner_coordinates(self):
        camera = Camera(K, LIDAR_TO_CAMERA, (720, 1280), np.array([-0.2, 0.05, 0.0, 0.0]))
        half = camera.resized((360, 640))
        xyz = _random_points(100)
        uv, _ = camera.project(xyz)
        half_uv, _ = half.project(xyz)
        torch.testing.assert_close(half_uv + 0.5, (uv + 0.5) / 2, rtol=0, atol=1e-9)

    def test_check_image(self):
        camera = Camera(K, LIDAR_TO_CAMERA, (720, 1280))
        camera.check_image(torch.zeros(3, 720, 1280))
        camera.check_image(np.zeros((720, 1280, 3), np.uint8), channels_last=True)
        with pytest.raises(ValueError, match=r"frame.png is 640 x 360 \(W x H\) but its camera expects 1280 x 720"):
            camera.check_image(torch.zeros(3, 360, 640), name="frame.png")

    def test_correspondences_of_a_range_image(self, frame):
        camera = frame.calibration.camera((375, 1242))
        with pytest.raises(ValueError, match="differs"):
            camera.correspondences(frame.range_image, (370, 1242))
        image = RangeProjector()(frame.points)
        assert int(camera.correspondences(image).valid.sum()) == int(frame.correspondences.valid.sum())


class TestBadInput:
    @pytest.mark.parametrize("count", [3, 6, 12, 14])
    def test_distortion_count(self, count):
        with pytest.raises(ValueError, match="distortion"):
            Camera(K, LIDAR_TO_CAMERA, (720, 1280), np.zeros(count))

    @pytest.mark.parametrize(
        "intrinsics",
        [
            np.array([[800.0, 0.0, 640.0], [5.0, 780.0, 360.0], [0.0, 0.0, 1.0]]),
            np.array([[-800.0, 0.0, 640.0], [0.0, 780.0, 360.0], [0.0, 0.0, 1.0]]),
            np.array([[800.0, 0.0, 640.0], [0.0, 0.0, 360.0], [0.0, 0.0, 1.0]]),
            np.array([[800.0, 0.0, 640.0], [0.0, 780.0, 360.0], [0.0, 0.0, 2.0]]),
        ],
    )
    def test_intrinsics(self, intrinsics):
        with pytest.raises(ValueError, match="intrinsics"):
            Camera(intrinsics, LIDAR_TO_CAMERA, (720, 1280))

    def test_non_rigid_extrinsic(self):
        scaled = LIDAR_TO_CAMERA.copy()
        scaled[:3, :3] *= 1.001
        with pytest.raises(ValueError, match="lidar_to_camera is not rigid"):
            Camera(K, scaled, (720, 1280))
        mirrored = LIDAR_TO_CAMERA @ np.diag([1.0, -1.0, 1.0, 1.0])
        with pytest.raises(ValueError, match="reflection"):
            Camera(K, mirrored, (720, 1280))
        bottom = LIDAR_TO_CAMERA.copy()
        bottom[3, 0] = 1.0
        with pytest.raises(ValueError, match="bottom row"):
            Camera(K, bottom, (720, 1280))
        nearly = LIDAR_TO_CAMERA.copy()
        nearly[:3, :3] *= 1 + 2e-5  # within the tolerance: accepted
        Camera(K, nearly, (720, 1280))

    def test_shapes_and_sizes(self):
        with pytest.raises(ValueError, match="intrinsics"):
            Camera(np.eye(4), LIDAR_TO_CAMERA, (720, 1280))
        with pytest.raises(ValueError, match="lidar_to_camera"):
            Camera(K, LIDAR_TO_CAMERA[:3], (720, 1280))
        with pytest.raises(ValueError, match="image_size"):
            Camera(K, LIDAR_TO_CAMERA, (720,))
        with pytest.raises(ValueError, match="xyz"):
            Camera(K, LIDAR_TO_CAMERA, (720, 1280)).project(np.zeros((5, 2)))

    def test_kitti_calibration_is_not_text(self, tmp_path):
        png = tmp_path / "000000.png"
        cv2.imwrite(str(png), np.full((8, 8, 3), 200, np.uint8))
        with pytest.raises(ValueError, match="000000.png.*not a text calibration file"):
            LidarCameraCalibration.from_kitti_object(png)
