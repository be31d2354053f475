"""LidarCameraCalibration and read_calibration_file: smoke, exceptions, shapes, values by hand, gradients, compile.

References: the bundled KITTI calibration files parsed here with plain string splitting, and ``x = P2 R0 Tr X``
written out point by point in Python floats (KITTI's devkit convention: ``u = x0 / x2``, ``v = x1 / x2``, depth
``x2``) on real points of the bundled sweeps; the visibility rule of the module docstring (``depth > 0`` and
``0 <= uv + 0.5 < (W, H)``) for the correspondences.

The projection is differentiable in the points and in the three matrices. :func:`read_calibration_file` reads
text into numpy arrays: it has no gradient and nothing to compile, which its gradcheck case states.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from fuseseg_geo import LidarCameraCalibration, RangeImage, read_calibration_file, samples

CALIB = samples.kitti_object_root() / "training" / "calib"
VELODYNE = samples.kitti_object_root() / "training" / "velodyne"
IMAGE_SIZE = (375, 1242)


def _parse(path: Path) -> dict[str, list[float]]:
    """The ``key: numbers`` lines of a KITTI calibration file, by string splitting."""
    entries = {}
    for line in path.read_text().splitlines():
        if line.strip():
            key, values = line.split(":", 1)
            entries[key.strip()] = [float(v) for v in values.split()]
    return entries


def _rows(values: list[float], columns: int) -> list[list[float]]:
    return [values[i : i + columns] for i in range(0, len(values), columns)]


def _hand_projection(name: str) -> list[list[float]]:
    """``P2 @ [R0 0; 0 1] @ [Tr; 0 0 0 1]`` by explicit sums."""
    entries = _parse(CALIB / f"{name}.txt")
    p2, r0, tr = _rows(entries["P2"], 4), _rows(entries["R0_rect"], 3), _rows(entries["Tr_velo_to_cam"], 4)
    r0_h = [[*row, 0.0] for row in r0] + [[0.0, 0.0, 0.0, 1.0]]
    tr_h = [*tr, [0.0, 0.0, 0.0, 1.0]]
    product = lambda a, b: [[sum(a[i][k] * b[k][j] for k in range(4)) for j in range(4)] for i in range(len(a))]  # noqa: E731
    return product(p2, product(r0_h, tr_h))


def _hand_project(projection: list[list[float]], point: list[float]) -> tuple[float, float, float]:
    x = [sum(projection[i][j] * v for j, v in enumerate([*point, 1.0])) for i in range(3)]
    return x[0] / x[2], x[1] / x[2], x[2]


def _real_points(name: str, count: int, seed: int = 0) -> np.ndarray:
    points = np.fromfile(VELODYNE / f"{name}.bin", dtype=np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
    return points[np.random.default_rng(seed).choice(len(points), count, replace=False)]


def _calibration(name: str = "000000") -> LidarCameraCalibration:
    return LidarCameraCalibration.from_kitti_object(CALIB / f"{name}.txt")


def _matrices(name: str = "000000") -> dict[str, np.ndarray]:
    entries = _parse(CALIB / f"{name}.txt")
    return {
        "p_rect": np.array(entries["P2"]).reshape(3, 4),
        "r_rect": np.array(entries["R0_rect"]).reshape(3, 3),
        "velo_to_cam": np.array(entries["Tr_velo_to_cam"]).reshape(3, 4),
    }


class TestLidarCameraCalibration:
    def test_smoke(self, device: torch.device, dtype: torch.dtype) -> None:
        calibration = _calibration()
        xyz = torch.from_numpy(_real_points("000000", 5)).to(device, dtype)
        uv, depth = calibration.project(xyz)
        assert uv.shape == (5, 2) and depth.shape == (5,)
        assert uv.dtype == depth.dtype == dtype and uv.device.type == device.type
        assert calibration.projection.shape == (3, 4) and calibration.projection.dtype == torch.float64
        assert calibration.lidar_to_rect.shape == (4, 4) and calibration.image_size is None

    @pytest.mark.parametrize(
        ("kwargs", "name"),
        [
            ({"p_rect": np.eye(3)}, "p_rect"),
            ({"p_rect": np.full((3, 4), np.nan)}, "p_rect"),
            ({"p_rect": [[1.0] * 4] * 3}, "p_rect"),
            ({"r_rect": np.eye(4)}, "r_rect"),
            ({"r_rect": np.diag([1.0, np.inf, 1.0])}, "r_rect"),
            ({"velo_to_cam": np.eye(4)}, "velo_to_cam"),
            ({"velo_to_cam": np.full((3, 4), np.nan)}, "velo_to_cam"),
            ({"image_size": (0, 1242)}, "image_size"),
            ({"image_size": (375,)}, "image_size"),
        ],
    )
    def test_exception_constructor(self, kwargs: dict, name: str) -> None:
        with pytest.raises((ValueError, TypeError), match=name):
            LidarCameraCalibration(**{**_matrices(), **kwargs})

    @pytest.mark.parametrize("xyz", [np.zeros((4, 2)), np.zeros(3), [[1.0, 2.0, 3.0]]], ids=["N2", "1d", "list"])
    def test_exception_project(self, xyz: object) -> None:
        with pytest.raises((ValueError, TypeError), match="xyz"):
            _calibration().project(xyz)

    def test_exception_files(self, tmp_path: Path) -> None:
        with pytest.raises(FileNotFoundError, match="absent.txt"):
            LidarCameraCalibration.from_kitti_object(tmp_path / "absent.txt")
        with pytest.raises(ValueError, match=r"000000\.txt: missing entry 'P4'"):
            LidarCameraCalibration.from_kitti_object(CALIB / "000000.txt", camera=4)
        empty_entry = tmp_path / "empty_p2.txt"
        empty_entry.write_text((CALIB / "000000.txt").read_text().replace("P2:", "P2:\nP2_old:"))
        with pytest.raises(ValueError, match=r"empty_p2\.txt: entry 'P2' must hold 12 numbers, got 0"):
            LidarCameraCalibration.from_kitti_object(empty_entry)
        cam, velo = tmp_path / "calib_cam_to_cam.txt", tmp_path / "calib_velo_to_cam.txt"
        m = _matrices()
        text = lambda a: " ".join(map(repr, a.ravel().tolist()))  # noqa: E731
        cam.write_text(f"S_rect_02: 1242\nR_rect_00: {text(m['r_rect'])}\nP_rect_02: {text(m['p_rect'])}\n")
        velo.write_text(f"R: {text(m['velo_to_cam'][:, :3])}\nT: {text(m['velo_to_cam'][:, 3])}\n")
        with pytest.raises(ValueError, match=r"calib_cam_to_cam\.txt: entry 'S_rect_02' must hold 2"):
            LidarCameraCalibration.from_kitti_raw(cam, velo)
        velo.write_text(f"R: {text(m['velo_to_cam'][:, :3])}\n")
        with pytest.raises(ValueError, match=r"calib_velo_to_cam\.txt: missing entry 'T'"):
            LidarCameraCalibration.from_kitti_raw(cam, velo)

    def test_exception_camera_and_correspondences(self, frame: object) -> None:
        with pytest.raises(ValueError, match="image_size"):
            frame.calibration.camera()
        with pytest.raises(ValueError, match="image_size"):
            frame.calibration.correspondences(frame.range_image, (375, 0))
        image = frame.range_image
        batched = RangeImage(image.data[None], image.mask[None], image.index[None], image.pixel[None])
        with pytest.raises(ValueError, match="range_image.data"):
            frame.calibration.correspondences(batched, IMAGE_SIZE)

    @pytest.mark.parametrize("lead", [(), (1,), (2,), (2, 3)])
    @pytest.mark.parametrize("num", [0, 1, 9])
    def test_cardinality_project(self, lead: tuple[int, ...], num: int, device: torch.device) -> None:
        size = int(np.prod(lead, dtype=np.int64)) * num
        xyz = torch.from_numpy(_real_points("000001", size)).reshape(*lead, num, 3).to(device, torch.float32)
        uv, depth = _calibration("000001").project(xyz)
        assert uv.shape == (*lead, num, 2) and depth.shape == (*lead, num) and uv.dtype == torch.float32

    def test_cardinality_integer_points_and_degenerate_depths(self) -> None:
        calibration = _calibration()
        uv, depth = calibration.project(np.array([[10, 0, 0], [-10, 0, 0]]))
        assert uv.dtype == torch.float64
        assert depth[0] > 0 > depth[1]  # behind the camera: negative depth (the caller checks it)
        # A point on the principal plane: P2 = K [I | t] gives it depth z_rect + t_z = 0, and pixels that are
        # not finite (or, after the round-off of the frame change, astronomically far out).
        rect = torch.tensor([2.0, 1.0, -float(calibration.p_rect[2, 3]), 1.0], dtype=torch.float64)
        on_plane = torch.linalg.solve(calibration.lidar_to_rect, rect)
        uv, depth = calibration.project(on_plane[None, :3])
        assert abs(float(depth[0])) < 1e-12
        assert not bool(torch.isfinite(uv).all()) or float(uv.abs().min()) > 1e9
        uv, depth = LidarCameraCalibration(np.eye(3, 4), np.eye(3), np.eye(3, 4)).project(np.array([[1.0, 2.0, 0.0]]))
        assert float(depth[0]) == 0.0 and not bool(torch.isfinite(uv).any())

    def test_cardinality_correspondences(self, frame: object) -> None:
        corr = frame.correspondences
        valid_pixels = int(frame.range_image.mask.sum())
        assert corr.range_xy.shape == corr.image_xy.shape == (valid_pixels, 2)
        assert corr.valid.shape == corr.depth.shape == (valid_pixels,) and corr.valid.dtype == torch.bool
        empty = RangeImage(
            torch.zeros(5, 4, 8), torch.zeros(4, 8, dtype=torch.bool), torch.full((4, 8), -1), torch.zeros(0, 2).long()
        )
        none = frame.calibration.correspondences(empty, IMAGE_SIZE)
        assert none.range_xy.shape == (0, 2) and none.valid.shape == (0,) and none.depth.dtype == torch.float32

    @pytest.mark.parametrize("name", samples.KITTI_OBJECT_FRAMES)
    def test_feature_project_by_hand(self, name: str, dtype: torch.dtype, tolerance: object) -> None:
        projection = _hand_projection(name)
        xyz = _real_points(name, 12, seed=int(name))
        expected = torch.tensor([_hand_project(projection, point) for point in xyz.tolist()], dtype=torch.float64)
        uv, depth = _calibration(name).project(torch.from_numpy(xyz).to(dtype))
        assert (expected[:, 2] > 0).any() and (expected[:, 2] < 0).any()  # points in front of and behind it
        rtol, atol = tolerance(dtype)
        torch.testing.assert_close(depth.double(), expected[:, 2], rtol=rtol, atol=atol)
        pixel_atol = 1e-6 if dtype == torch.float64 else 1e4 * torch.finfo(dtype).eps  # pixels of a few hundred
        torch.testing.assert_close(uv.double(), expected[:, :2], rtol=rtol, atol=pixel_atol)
        np.testing.assert_allclose(_calibration(name).projection.numpy(), projection, rtol=1e-12)

    def test_feature_camera_equals_the_hand_projection(self, frame: object) -> None:
        projection = _hand_projection(frame.name)
        xyz = _real_points(frame.name, 50, seed=1)
        expected = np.array([_hand_project(projection, point) for point in xyz.tolist()])
        front = expected[:, 2] > 0
        uv, depth = frame.calibration.camera(IMAGE_SIZE).project(xyz)
        np.testing.assert_allclose(uv.numpy()[front], expected[front, :2], rtol=0, atol=1e-6)
        np.testing.assert_allclose(depth.numpy(), expected[:, 2], rtol=0, atol=1e-9)

    def test_feature_correspondences_by_the_rule(self, frame: object) -> None:
        projection = np.array(_hand_projection(frame.name))
        image = frame.range_image
        rows, cols = np.nonzero(image.mask.numpy())
        xyz = image.data[:3].numpy()[:, rows, cols].T.astype(np.float64)
        homogeneous = np.concatenate([xyz, np.ones((len(xyz), 1))], 1) @ projection.T
        depth = homogeneous[:, 2]
        image_xy = homogeneous[:, :2] / depth[:, None] + 0.5
        inside = (depth > 0) & (image_xy >= 0).all(1) & (image_xy[:, 0] < 1242) & (image_xy[:, 1] < 375)
        corr = frame.correspondences
        np.testing.assert_array_equal(corr.range_xy.numpy(), np.stack([cols, rows], 1) + 0.5)
        np.testing.assert_array_equal(corr.valid.numpy(), inside)
        np.testing.assert_allclose(corr.image_xy.numpy()[inside], image_xy[inside], rtol=0, atol=1e-3)
        np.testing.assert_allclose(corr.depth.numpy(), depth, rtol=1e-6, atol=1e-5)
        assert (corr.image_xy.numpy()[depth < 0] == 0).all()  # documented: zero behind the camera

    def test_feature_hflip_by_hand(self) -> None:
        calibration = _calibration("000001")
        xyz = _real_points("000001", 40, seed=2)
        projection = _hand_projection("000001")
        flipped = calibration.hflip(1242).project(xyz * np.array([1.0, -1.0, 1.0]))[0].numpy()
        expected = np.array([_hand_project(projection, point)[:2] for point in xyz.tolist()])
        np.testing.assert_allclose(flipped[:, 0], 1241 - expected[:, 0], rtol=0, atol=1e-7)
        np.testing.assert_allclose(flipped[:, 1], expected[:, 1], rtol=0, atol=1e-7)

    def test_gradcheck_points(self) -> None:
        calibration = _calibration()
        xyz = torch.from_numpy(_real_points("000000", 6, seed=3)).requires_grad_()
        assert torch.autograd.gradcheck(calibration.project, (xyz,), fast_mode=True)

    def test_gradcheck_matrices(self) -> None:
        xyz = torch.from_numpy(_real_points("000000", 5, seed=4))
        inputs = tuple(torch.from_numpy(m).requires_grad_() for m in _matrices().values())
        fn = lambda p, r, t: LidarCameraCalibration(p, r, t).project(xyz)  # noqa: E731
        assert torch.autograd.gradcheck(fn, inputs, fast_mode=True)

    def test_dynamo(self, device: torch.device, dtype: torch.dtype) -> None:
        calibration = _calibration("000001")
        torch._dynamo.reset()
        compiled = torch.compile(calibration.project, fullgraph=True, backend="aot_eager")
        xyz = torch.from_numpy(_real_points("000001", 30, seed=5)).to(device, dtype)
        for got, expected in zip(compiled(xyz), calibration.project(xyz)):
            torch.testing.assert_close(got, expected, rtol=0, atol=0)


class TestReadCalibrationFile:
    def test_smoke(self) -> None:
        entries = read_calibration_file(CALIB / "000000.txt")
        assert set(entries) == {"P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"}
        assert all(v.dtype == np.float64 and v.ndim == 1 for v in entries.values())

    def test_exception(self, tmp_path: Path) -> None:
        with pytest.raises(FileNotFoundError, match="missing.txt"):
            read_calibration_file(tmp_path / "missing.txt")
        (tmp_path / "calib_dir").mkdir()
        with pytest.raises(FileNotFoundError, match="calib_dir"):
            read_calibration_file(tmp_path / "calib_dir")
        cases = {
            "image.txt": (b"\x89PNG\r\n\x1a\n\x00\x00", "image.txt: not a text calibration file"),
            "latin.txt": (b"P2: 1 2 \xe9\n", "latin.txt: not a text calibration file"),
            "nul.txt": (b"P2: 1 2\x00 3\n", "nul.txt: not a text calibration file"),
            "nocolon.txt": (b"P2: 1 2 3\nR0_rect 1 0 0\n", r"nocolon.txt:2: expected 'key: values'"),
            "word.txt": (b"\nP2: 1 2 x\n", r"word.txt:2: values of 'P2' are not numbers"),
        }
        for name, (content, match) in cases.items():
            (tmp_path / name).write_bytes(content)
            with pytest.raises(ValueError, match=match):
                read_calibration_file(tmp_path / name)

    def test_cardinality(self, tmp_path: Path) -> None:
        path = tmp_path / "calib.txt"
        path.write_text("")
        assert read_calibration_file(path) == {}
        path.write_text("\n  \nA: 1\nB:\ncalib_time: 09-Jan-2012 13:57:47\nC: 1 2 3 4 5 6 7 8 9 10 11 12\n\n")
        entries = read_calibration_file(path)
        assert list(entries) == ["A", "B", "C"]  # the raw files' timestamp line is skipped
        assert [v.shape for v in entries.values()] == [(1,), (0,), (12,)]

    @pytest.mark.parametrize("name", samples.KITTI_OBJECT_FRAMES)
    def test_feature_against_string_splitting(self, name: str) -> None:
        entries = read_calibration_file(CALIB / f"{name}.txt")
        expected = _parse(CALIB / f"{name}.txt")
        assert list(entries) == list(expected)
        for key, values in expected.items():
            assert entries[key].tolist() == values, key

    def test_feature_number_formats(self, tmp_path: Path) -> None:
        path = tmp_path / "calib.txt"
        path.write_text("K:\t7.070493e+02  -0 .5 1E-3 +2\r\nL : inf -3\n")
        entries = read_calibration_file(path)
        assert entries["K"].tolist() == [707.0493, 0.0, 0.5, 0.001, 2.0]
        assert entries["L"][0] == math.inf and entries["L"][1] == -3.0

    def test_gradcheck_not_differentiable(self) -> None:
        # A text reader: numpy float64 arrays, no autograd graph and nothing to compile.
        entries = read_calibration_file(CALIB / "000001.txt")
        assert all(isinstance(v, np.ndarray) for v in entries.values())
