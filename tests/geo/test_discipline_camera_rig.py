"""CameraRig, RigCorrespondences and read_mmdet3d_info: smoke, exceptions, shapes, references, gradients, compile.

References: ``cv2.projectPoints`` per camera (with and without distortion) for :meth:`CameraRig.project`; for
:meth:`CameraRig.correspondences`, the bundled nuScenes info's ``cam2img`` / ``lidar2cam`` (loaded with plain
``pickle``) applied in numpy to the range pixels of each sample, the visibility rule ``depth > 0`` and
``0 <= uv + 0.5 < (W, H)``, and row-major order per (sample, camera); plain ``pickle.load`` for
:func:`read_mmdet3d_info` on files this test writes itself.

:meth:`CameraRig.project` is differentiable in the points and every camera's parameters. The correspondences are
a selection (which range pixel a camera sees: piecewise constant), and so is their padding; the info reader holds
no tensors. Those cases state it.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from fuseseg_geo import (
    Camera,
    CameraRig,
    RangeImage,
    RangeProjector,
    RigCorrespondences,
    SensorSpec,
    read_mmdet3d_info,
    samples,
)

K = np.array([[600.0, 0.0, 320.5], [0.0, 610.0, 180.25], [0.0, 0.0, 1.0]])
SIZE = (360, 640)
DIST = np.array([-0.25, 0.06, 8e-4, -6e-4, 0.005])


def _yawed(yaw_deg: float) -> np.ndarray:
    """LiDAR (x forward, y left, z up) -> a camera looking along azimuth ``yaw_deg``, 0.1 m up and aside."""
    a = np.radians(yaw_deg)
    forward, left, up = np.array([np.cos(a), np.sin(a), 0.0]), np.array([-np.sin(a), np.cos(a), 0.0]), np.eye(3)[2]
    out = np.eye(4)
    out[:3, :3] = np.stack([-left, -up, forward])
    out[:3, 3] = [0.1, -0.1, 0.05]
    return out


def _rig(yaws: tuple[float, ...] = (0.0, 70.0, 180.0), distorted: tuple[bool, ...] = (False, True, False)) -> CameraRig:
    cameras = [Camera(K, _yawed(y), SIZE, DIST if d else None) for y, d in zip(yaws, distorted)]
    return CameraRig(cameras, names=[f"yaw{int(y)}" for y in yaws])


def _matrix_dtype(dtype: torch.dtype) -> torch.dtype:
    """The rig's dtype for points in ``dtype``: a half-precision camera is refused (its rounded rotation fails the
    rigidity check), and the rig projects in the points' dtype whatever its own."""
    return dtype if dtype in (torch.float32, torch.float64) else torch.float32


def _opencv(camera: Camera, xyz: np.ndarray) -> np.ndarray:
    extrinsic = camera.lidar_to_camera.double().numpy()
    local = xyz @ extrinsic[:3, :3].T + extrinsic[:3, 3]
    dist = None if camera.distortion is None else camera.distortion.double().numpy()
    uv, _ = cv2.projectPoints(local, np.zeros(3), np.zeros(3), camera.intrinsics.double().numpy(), dist)
    return uv[:, 0]


def _sweep(n: int, seed: int = 0) -> np.ndarray:
    """Points around the LiDAR at 3..30 m, within +-20 degrees of the horizon."""
    rng = np.random.default_rng(seed)
    azimuth, elevation = rng.uniform(-np.pi, np.pi, n), np.radians(rng.uniform(-20.0, 20.0, n))
    radius = rng.uniform(3.0, 30.0, n)
    horizontal = radius * np.cos(elevation)
    return np.stack([horizontal * np.cos(azimuth), horizontal * np.sin(azimuth), radius * np.sin(elevation)], 1)


def _range_images(masks: list[np.ndarray], seed: int = 0) -> RangeImage:
    """A batched range image ``(B, 5, H, W)`` showing random sweep points in the true pixels of ``masks``."""
    height, width = masks[0].shape
    data = torch.zeros(len(masks), 5, height, width)
    for b, mask in enumerate(masks):
        rows, cols = np.nonzero(mask)
        xyz = torch.from_numpy(_sweep(len(rows), seed + b)).float()
        data[b, :3, rows, cols] = xyz.T
        data[b, 3, rows, cols] = xyz.norm(dim=1)
    mask = torch.from_numpy(np.stack(masks))
    index = torch.where(mask, 0, -1)  # only data and mask take part in the correspondences
    return RangeImage(data, mask, index, torch.zeros(len(masks), 0, 2, dtype=torch.int64), torch.zeros(len(masks)))


def _reference(cameras: list[tuple], data: np.ndarray, mask: np.ndarray) -> list[list[tuple]]:
    """Per (sample, camera): range-pixel centres, image positions and depths of the pixels the camera sees.

    ``cameras``: ``(intrinsics, lidar_to_camera, distortion or None, (H, W))`` each; OpenCV places the pixels.
    """
    out = []
    for b in range(mask.shape[0]):
        rows, cols = np.nonzero(mask[b])
        xyz = data[b, :3, rows, cols].astype(np.float64)
        per_camera = []
        for intrinsics, extrinsic, distortion, (height, width) in cameras:
            local = xyz @ extrinsic[:3, :3].T + extrinsic[:3, 3]
            image_xy = np.zeros((len(xyz), 2))
            if len(xyz):
                uv, _ = cv2.projectPoints(local, np.zeros(3), np.zeros(3), intrinsics, distortion)
                image_xy = uv[:, 0] + 0.5
            seen = (local[:, 2] > 0) & (image_xy >= 0).all(1) & (image_xy[:, 0] < width) & (image_xy[:, 1] < height)
            per_camera.append((np.stack([cols, rows], 1)[seen] + 0.5, image_xy[seen], local[seen, 2], rows, cols, seen))
        out.append(per_camera)
    return out


def _matrices(rig: CameraRig) -> list[tuple]:
    numpy = lambda t: None if t is None else t.numpy()  # noqa: E731
    return [(numpy(c.intrinsics), numpy(c.lidar_to_camera), numpy(c.distortion), c.image_size) for c in rig]


def _assert_matches(result: RigCorrespondences, reference: list, shape: tuple[int, int, int, int]) -> None:
    batch, cameras, height, width = shape
    counts = np.array([[len(reference[b][k][2]) for k in range(cameras)] for b in range(batch)])
    np.testing.assert_array_equal(result.counts.numpy(), counts)
    assert result.target_xy.shape == (batch, cameras, counts.max(initial=0), 2)
    for b in range(batch):
        for k in range(cameras):
            target, source, depth, rows, cols, seen = reference[b][k]
            n = counts[b, k]
            np.testing.assert_array_equal(result.target_xy[b, k, :n].numpy(), target)
            np.testing.assert_allclose(result.source_xy[b, k, :n].numpy(), source, rtol=0, atol=2e-3)
            np.testing.assert_allclose(result.depth[b, k, :n].numpy(), depth, rtol=1e-6, atol=1e-5)
            assert result.mask[b, k, :n].all() and not result.mask[b, k, n:].any()
            for padded in (result.target_xy, result.source_xy, result.depth):
                assert (padded[b, k, n:] == 0).all()
            visible = np.zeros((height, width), bool)
            visible[rows[seen], cols[seen]] = True
            np.testing.assert_array_equal(result.visible[b, k].numpy(), visible)


@pytest.fixture(scope="module")
def nuscenes_range_image(nuscenes: object) -> RangeImage:
    projector = RangeProjector(32, 1024, (-180.0, 180.0), sensor=SensorSpec.nuscenes(), azimuth_origin_deg=90.0)
    return projector(nuscenes.points, beam_ids=nuscenes.ring)


class TestCameraRig:
    def test_smoke(self, device: torch.device, dtype: torch.dtype) -> None:
        rig = _rig().to(device, _matrix_dtype(dtype))
        uv, depth = rig.project(torch.from_numpy(_sweep(8)).to(device, dtype))
        assert uv.shape == (3, 8, 2) and depth.shape == (3, 8)
        assert uv.dtype == depth.dtype == dtype and uv.device.type == device.type
        assert rig.visible(uv, depth).shape == (3, 8)
        assert len(rig) == 3 and rig.names == ["yaw0", "yaw70", "yaw180"] and rig["yaw70"] is rig[1]
        result = rig.correspondences(_range_images([np.ones((4, 16), bool)]))
        assert isinstance(result, RigCorrespondences) and result.visible.shape == (1, 3, 4, 16)

    def test_exception_constructor(self) -> None:
        camera = Camera(K, _yawed(0.0), SIZE)
        cases = [
            (([],), ValueError, "cameras"),
            (([camera, "camera"],), TypeError, r"cameras\[1\]"),
            (([camera, camera], ["a"]), ValueError, "names"),
            (([camera, camera], ["a", "a"]), ValueError, "names"),
            (([camera, camera.to(dtype=torch.float32)],), ValueError, "dtype"),
        ]
        for args, error, match in cases:
            with pytest.raises(error, match=match):
                CameraRig(*args)
        with pytest.raises(KeyError, match="back"):
            CameraRig([camera], ["front"])["back"]

    @pytest.mark.parametrize("xyz", [np.zeros((4, 2)), np.zeros(3), [[1.0, 2.0, 3.0]]], ids=["N2", "1d", "list"])
    def test_exception_project(self, xyz: object) -> None:
        with pytest.raises((ValueError, TypeError), match="xyz"):
            _rig().project(xyz)

    def test_exception_correspondences(self) -> None:
        rig = _rig()
        image = _range_images([np.ones((4, 8), bool)])
        single = RangeImage(image.data[0], image.mask[0], image.index[0], image.pixel[0])
        other = _range_images([np.ones((4, 6), bool)])
        other_single = RangeImage(other.data[0], other.mask[0], other.index[0], other.pixel[0])
        with pytest.raises(ValueError, match="range_images"):
            rig.correspondences([])
        with pytest.raises(ValueError, match=r"range_images\[1\]"):
            rig.correspondences([single, image])
        with pytest.raises(ValueError, match="range_images must share one size"):
            rig.correspondences([single, other_single])
        with pytest.raises(ValueError, match="range_images.data"):
            rig.correspondences(RangeImage(image.data[None], image.mask, image.index, image.pixel))

    def test_exception_from_nuscenes_info(self, tmp_path: Path) -> None:
        info = samples.nuscenes_info_path()
        with pytest.raises(ValueError, match="index 1 is out of range"):
            CameraRig.from_nuscenes_info(info, index=1)
        with pytest.raises(ValueError, match="image_size"):
            CameraRig.from_nuscenes_info(info, image_size=(900,))
        good = {"cam2img": K.tolist(), "lidar2cam": _yawed(0.0).tolist()}
        bad_rotation = {"cam2img": K, "lidar2cam": np.diag([1.0, 1.0, -1.0, 1.0])}
        cases = {
            "list.pkl": ([1, 2], "data_list"),
            "nolist.pkl": ({"metainfo": {}}, "data_list"),
            "noimages.pkl": ({"data_list": [{"token": "x"}]}, "sample 0 has no 'images'"),
            "nocam2img.pkl": ({"data_list": [{"images": {"CAM_X": {"lidar2cam": np.eye(4)}}}]}, "'CAM_X'.*cam2img"),
            "reflection.pkl": (
                {"data_list": [{"images": {"A": good, "CAM_Y": bad_rotation}}]},
                "'CAM_Y' of sample 0: lidar2cam is not rigid",
            ),
            "flipped.pkl": (
                {"data_list": [{"images": {"CAM_Z": {**good, "cam2img": -K}}}]},
                "'CAM_Z' of sample 0: cam2img must be",
            ),
            "shape.pkl": (
                {"data_list": [{"images": {"CAM_W": {**good, "lidar2cam": np.eye(3)}}}]},
                r"'CAM_W' of sample 0: invalid shape for lidar2cam, expected \(4, 4\)",
            ),
        }
        for name, (content, match) in cases.items():
            (tmp_path / name).write_bytes(pickle.dumps(content))
            with pytest.raises(ValueError, match=f"{name}.*{match}"):
                CameraRig.from_nuscenes_info(tmp_path / name)

    @pytest.mark.parametrize("lead", [(), (1,), (2,), (2, 3)])
    @pytest.mark.parametrize("num", [0, 1, 11])
    @pytest.mark.parametrize("yaws", [(0.0,), (0.0, 70.0, 180.0), (0.0, 60.0, 120.0, 180.0, 240.0, 300.0)])
    def test_cardinality_project(self, lead: tuple[int, ...], num: int, yaws: tuple[float, ...]) -> None:
        rig = _rig(yaws, tuple(i % 2 == 1 for i in range(len(yaws))))
        size = int(np.prod(lead, dtype=np.int64)) * num
        uv, depth = rig.project(torch.from_numpy(_sweep(size)).reshape(*lead, num, 3).float())
        assert uv.shape == (*lead, len(yaws), num, 2) and depth.shape == (*lead, len(yaws), num)
        assert uv.dtype == torch.float32 and rig.visible(uv, depth).shape == (*lead, len(yaws), num)

    @pytest.mark.parametrize("batch", [1, 2, 3])
    @pytest.mark.parametrize("yaws", [(0.0,), (0.0, 70.0, 180.0)])
    @pytest.mark.parametrize("empty", [0, -1])
    def test_cardinality_correspondences(self, batch: int, yaws: tuple[float, ...], empty: int) -> None:
        # Degenerate but legal: a sample without any valid pixel among others (first or last) gets counts 0 and
        # all-padding rows, the others are unaffected; a batch in which no camera sees anything gets M = 0.
        rng = np.random.default_rng(batch)
        masks = [rng.random((6, 24)) < 0.5 for _ in range(batch)]
        masks[empty][:] = False
        rig = _rig(yaws, tuple(i == 1 for i in range(len(yaws))))
        images = _range_images(masks, seed=batch)
        result = rig.correspondences(images)
        cameras = len(yaws)
        size = int(result.counts.max())
        assert result.target_xy.shape == result.source_xy.shape == (batch, cameras, size, 2)
        assert result.mask.shape == result.depth.shape == (batch, cameras, size)
        assert result.counts.shape == (batch, cameras) and result.counts.dtype == torch.int64
        assert result.visible.shape == (batch, cameras, 6, 24) and result.visible.dtype == torch.bool
        assert (result.counts[empty] == 0).all() and not result.visible[empty].any()
        torch.testing.assert_close(result.mask.sum(-1), result.counts)
        _assert_matches(
            result, _reference(_matrices(rig), images.data.numpy(), images.mask.numpy()), (batch, cameras, 6, 24)
        )
        nothing = rig.correspondences(_range_images([np.zeros((6, 24), bool)] * batch))
        assert nothing.target_xy.shape == (batch, cameras, 0, 2) and (nothing.counts == 0).all()

    def test_cardinality_everything_behind_the_cameras(self) -> None:
        rig = _rig((0.0,), (True,))
        images = _range_images([np.ones((2, 5), bool)])
        images.data[:, 0] = -images.data[:, 0].abs()  # all points behind the forward camera
        result = rig.correspondences(images)
        assert result.target_xy.shape == (1, 1, 0, 2) and int(result.counts.sum()) == 0
        uv, depth = rig.project(images.data[0, :3].reshape(3, -1).T.double())
        assert (depth < 0).all() and not rig.visible(uv, depth).any()

    def test_feature_project_against_opencv(self, dtype: torch.dtype, tolerance: object) -> None:
        rig = _rig().to(dtype=_matrix_dtype(dtype))
        xyz = torch.from_numpy(_sweep(600, seed=4)).to(dtype)
        uv, depth = rig.project(xyz)
        rtol, _ = tolerance(dtype)
        atol = 1e-6 if dtype == torch.float64 else 1e4 * torch.finfo(dtype).eps  # pixels of a few hundred
        for k, camera in enumerate(_rig()):
            ahead = depth[k] > 0.5
            local = xyz.double() @ camera.lidar_to_camera[:3, :3].T + camera.lidar_to_camera[:3, 3]
            ahead &= (local[:, :2] / local[:, 2:]).norm(dim=1) < 1.0  # where the lens model is meant to be used
            assert int(ahead.sum()) > 30 and int((depth[k] < 0).sum()) > 30
            expected = torch.from_numpy(_opencv(camera, xyz.double().numpy()))
            torch.testing.assert_close(uv[k][ahead].double(), expected[ahead], rtol=rtol, atol=atol)
            torch.testing.assert_close(depth[k].double(), local[:, 2], rtol=rtol, atol=atol)

    def test_feature_correspondences_against_the_info(self, nuscenes: object, nuscenes_range_image: object) -> None:
        with samples.nuscenes_info_path().open("rb") as handle:
            images = pickle.load(handle)["data_list"][0]["images"]
        matrices = [(np.asarray(e["cam2img"]), np.asarray(e["lidar2cam"]), None, (900, 1600)) for e in images.values()]
        image = nuscenes_range_image
        data, mask = image.data[None].numpy(), image.mask[None].numpy()
        result = nuscenes.rig.correspondences(image)
        reference = _reference(matrices, data, mask)
        assert all(len(reference[0][k][2]) > 100 for k in range(6))
        _assert_matches(result, reference, (1, 6, 32, 1024))
        # neighbouring cameras overlap: some range pixels are listed for two cameras
        assert int((result.visible[0].sum(0) == 2).sum()) > 0

    def test_feature_correspondences_of_a_batch(self) -> None:
        rng = np.random.default_rng(7)
        masks = [rng.random((8, 48)) < p for p in (0.9, 0.3, 0.6)]
        # pinhole, distorted of another image size, pinhole
        middle = Camera(K, _yawed(70.0), (300, 400), DIST)
        rig = CameraRig([Camera(K, _yawed(0.0), SIZE), middle, Camera(K, _yawed(180.0), SIZE)])
        images = _range_images(masks, seed=11)
        reference = _reference(_matrices(rig), images.data.numpy(), images.mask.numpy())
        assert all(len(reference[b][k][2]) > 5 for b in range(3) for k in range(3))
        _assert_matches(rig.correspondences(images), reference, (3, 3, 8, 48))
        # the list form of the batch gives the same
        singles = [RangeImage(images.data[b], images.mask[b], images.index[b], images.pixel[b]) for b in range(3)]
        _assert_matches(rig.correspondences(singles), reference, (3, 3, 8, 48))

    def test_gradcheck_project(self) -> None:
        distortions = (None, torch.tensor(DIST, requires_grad=True))
        extrinsics = tuple(torch.tensor(_yawed(yaw), requires_grad=True) for yaw in (0.0, 40.0))
        xyz = torch.tensor([[10.0, 1.0, 0.5], [8.0, 4.0, -1.0], [12.0, 6.0, 0.2]], dtype=torch.float64)
        xyz.requires_grad_()

        def project(points: torch.Tensor, dist: torch.Tensor, *matrices: torch.Tensor) -> tuple[torch.Tensor, ...]:
            rig = CameraRig([Camera(K, matrices[0], SIZE), Camera(K, matrices[1], SIZE, dist)])
            return rig.project(points)

        inputs = (xyz, distortions[1], *extrinsics)
        assert torch.autograd.gradcheck(project, inputs, fast_mode=True)

    def test_gradcheck_correspondences_are_a_selection(self) -> None:
        # Which pixels a camera sees is piecewise constant; the positions are float32 copies of a range image.
        images = _range_images([np.ones((3, 8), bool)])
        images.data.requires_grad_()
        result = _rig().correspondences(images)
        assert not any(t.requires_grad for t in (result.mask, result.counts, result.visible, result.target_xy))

    def test_dynamo(self, device: torch.device, dtype: torch.dtype) -> None:
        rig = _rig().to(device, _matrix_dtype(dtype))
        torch._dynamo.reset()
        compiled = torch.compile(rig.project, fullgraph=True, backend="aot_eager")
        xyz = torch.from_numpy(_sweep(50, seed=9)).to(device, dtype)
        for got, expected in zip(compiled(xyz), rig.project(xyz)):
            torch.testing.assert_close(got, expected, rtol=0, atol=0, equal_nan=True)


class TestReadMmdet3dInfo:
    def test_smoke(self) -> None:
        info = read_mmdet3d_info(samples.nuscenes_info_path())
        assert info["metainfo"]["dataset"] == "nuscenes" and len(info["data_list"]) == 1
        assert list(info["data_list"][0]["images"]) == list(samples.NUSCENES_CAMERAS)

    def test_exception(self, tmp_path: Path) -> None:
        with pytest.raises(FileNotFoundError, match="absent.pkl"):
            read_mmdet3d_info(tmp_path / "absent.pkl")
        # Not pickles, a cut one, and pickles that would import code (a builtin function, torch) are refused.
        cases = {
            "text.pkl": b"not a pickle at all",
            "empty.pkl": b"",
            "cut.pkl": pickle.dumps({"data_list": list(range(100))})[:20],
            "code.pkl": pickle.dumps({"run": print}),
            "torch.pkl": pickle.dumps(torch.zeros(2)),
        }
        for name, content in cases.items():
            (tmp_path / name).write_bytes(content)
            with pytest.raises(ValueError, match=name.replace(".", r"\.")):
                read_mmdet3d_info(tmp_path / name)

    @pytest.mark.parametrize("content", [{}, [], {"data_list": []}, {"a": [1, 2.5, "x", None, (1, 2), {3}]}])
    def test_cardinality(self, content: object, tmp_path: Path) -> None:
        path = tmp_path / "info.pkl"
        path.write_bytes(pickle.dumps(content))
        assert read_mmdet3d_info(path) == content

    @pytest.mark.parametrize("protocol", [2, 4, pickle.HIGHEST_PROTOCOL])
    def test_feature_against_pickle(self, protocol: int, tmp_path: Path) -> None:
        rng = np.random.default_rng(protocol)
        content = {
            "metainfo": {"version": "v1.0-mini"},
            "data_list": [
                {
                    "images": {"CAM": {"cam2img": rng.normal(size=(3, 3)), "lidar2cam": rng.normal(size=(4, 4))}},
                    "ids": np.arange(5, dtype=np.int64),
                    "scalar": np.float32(1.5),
                    "flags": np.array([True, False]),
                }
            ],
        }
        path = tmp_path / f"info{protocol}.pkl"
        path.write_bytes(pickle.dumps(content, protocol=protocol))
        with path.open("rb") as handle:
            expected = pickle.load(handle)
        got = read_mmdet3d_info(path)
        sample, reference = got["data_list"][0], expected["data_list"][0]
        for key in ("cam2img", "lidar2cam"):
            np.testing.assert_array_equal(sample["images"]["CAM"][key], reference["images"]["CAM"][key])
        np.testing.assert_array_equal(sample["ids"], reference["ids"])
        assert sample["ids"].dtype == np.int64 and sample["scalar"] == reference["scalar"]
        assert sample["scalar"].dtype == np.float32 and sample["flags"].tolist() == [True, False]
        assert got["metainfo"] == expected["metainfo"]

    def test_feature_bundled_info_against_pickle(self) -> None:
        with samples.nuscenes_info_path().open("rb") as handle:
            expected = pickle.load(handle)
        got = read_mmdet3d_info(samples.nuscenes_info_path())
        assert got.keys() == expected.keys() and got["metainfo"] == expected["metainfo"]
        for name, entry in expected["data_list"][0]["images"].items():
            for key, value in entry.items():
                np.testing.assert_array_equal(np.asarray(got["data_list"][0]["images"][name][key]), np.asarray(value))

    def test_gradcheck_not_differentiable(self) -> None:
        # A data reader: Python and numpy objects, nothing for autograd or torch.compile.
        images = read_mmdet3d_info(samples.nuscenes_info_path())["data_list"][0]["images"]
        assert not any(isinstance(v, torch.Tensor) for entry in images.values() for v in entry.values())
