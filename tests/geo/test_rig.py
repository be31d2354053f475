import os
import pickle

import numpy as np
import pytest
import torch

from fuseseg_geo import Camera, CameraRig, RangeProjector, SensorSpec, read_mmdet3d_info, samples

K = np.array([[800.0, 0.0, 640.0], [0.0, 800.0, 360.0], [0.0, 0.0, 1.0]])


def _yaw_camera(yaw_deg: float, distortion=None, dtype=torch.float64) -> Camera:
    """A camera looking along azimuth ``yaw_deg`` of a KITTI-style LiDAR (x forward, y left, z up)."""
    a = np.radians(yaw_deg)
    forward, left = np.array([np.cos(a), np.sin(a), 0.0]), np.array([-np.sin(a), np.cos(a), 0.0])
    rotation = np.stack([-left, -np.array([0.0, 0.0, 1.0]), forward])  # rows: camera x (right), y (down), z
    extrinsic = np.eye(4)
    extrinsic[:3, :3] = rotation
    return Camera(torch.tensor(K, dtype=dtype), torch.tensor(extrinsic, dtype=dtype), (720, 1280), distortion)


def _nuscenes_range_image(frame):
    projector = RangeProjector(32, 1024, (-180.0, 180.0), sensor=SensorSpec.nuscenes(), azimuth_origin_deg=90.0)
    return projector(frame.points, beam_ids=frame.ring)


class TestNuScenes:
    def test_cameras_in_the_info_order(self, nuscenes):
        assert nuscenes.rig.names == list(nuscenes.info["images"])
        assert nuscenes.rig.names == list(samples.NUSCENES_CAMERAS)
        assert len(nuscenes.rig) == 6 and all(isinstance(c, Camera) for c in nuscenes.rig)
        assert nuscenes.rig["CAM_BACK"] is nuscenes.rig[3]
        assert all(c.image_size == (900, 1600) for c in nuscenes.rig)

    def test_counts_agree_with_an_independent_projection(self, nuscenes):
        xyz = nuscenes.points[:, :3].astype(np.float64)
        uv, depth = nuscenes.rig.project(xyz)
        visible = nuscenes.rig.visible(uv, depth)
        homogeneous = np.concatenate([xyz, np.ones((len(xyz), 1))], 1)
        for k, name in enumerate(nuscenes.rig.names):
            entry = nuscenes.info["images"][name]
            cam = homogeneous @ np.asarray(entry["lidar2cam"]).T
            pix = cam[:, :3] @ np.asarray(entry["cam2img"]).T
            with np.errstate(divide="ignore", invalid="ignore"):
                u, v = pix[:, 0] / pix[:, 2], pix[:, 1] / pix[:, 2]
            inside = (cam[:, 2] > 0) & (u >= -0.5) & (u < 1599.5) & (v >= -0.5) & (v < 899.5)
            assert inside.sum() > 1000, name
            assert int(visible[k].sum()) == int(inside.sum()), name
            assert (visible[k].numpy() == inside).all(), name

    def test_rig_correspondences_equal_each_camera(self, nuscenes):
        image = _nuscenes_range_image(nuscenes)
        result = nuscenes.rig.correspondences([image, image])
        assert result.target_xy.shape[:2] == (2, 6) and result.mask.shape == result.depth.shape
        for k, camera in enumerate(nuscenes.rig):
            single = camera.correspondences(image)
            n = int(single.valid.sum())
            assert int(result.counts[0, k]) == n == int(result.counts[1, k])
            for b in range(2):
                assert torch.equal(result.target_xy[b, k, :n], single.range_xy[single.valid])
                assert torch.equal(result.source_xy[b, k, :n], single.image_xy[single.valid])
                assert torch.equal(result.depth[b, k, :n], single.depth[single.valid])
                assert result.mask[b, k, :n].all() and not result.mask[b, k, n:].any()
                assert (result.target_xy[b, k, n:] == 0).all()
        seen_by = result.visible[0].sum(0)
        assert int((seen_by == 2).sum()) > 0 and int(((seen_by == 0) & image.mask).sum()) > 0
        assert int(seen_by.max()) <= 2
        assert not (result.visible[0] & ~image.mask).any()

    def test_batched_range_image_and_empty_sample(self, nuscenes):
        image = _nuscenes_range_image(nuscenes)
        empty = RangeProjector(32, 1024, (-180.0, 180.0), sensor=SensorSpec.nuscenes())(
            np.zeros((0, 4), np.float32), beam_ids=np.zeros(0, np.int64)
        )
        result = nuscenes.rig.correspondences([empty, image])
        assert (result.counts[0] == 0).all() and not result.mask[0].any()
        whole = nuscenes.rig.correspondences(image)
        torch.testing.assert_close(result.target_xy[1], whole.target_xy[0])
        assert torch.equal(result.counts[1], whole.counts[0])

    def test_info_is_loaded_without_running_code(self, tmp_path):
        marker = tmp_path / "ran"

        class Payload:
            def __reduce__(self):
                return (os.system, (f"touch {marker}",))

        path = tmp_path / "evil.pkl"
        path.write_bytes(pickle.dumps({"data_list": [Payload()]}))
        with pytest.raises(ValueError, match="evil.pkl"):
            CameraRig.from_nuscenes_info(path)
        assert not marker.exists()
        assert read_mmdet3d_info(samples.nuscenes_info_path())["metainfo"]["dataset"] == "nuscenes"

    def test_info_errors(self, tmp_path):
        path = tmp_path / "info.pkl"
        path.write_bytes(pickle.dumps({"data_list": [{"images": {"CAM_FRONT": {"cam2img": np.eye(3)}}}]}))
        with pytest.raises(ValueError, match="CAM_FRONT.*lidar2cam"):
            CameraRig.from_nuscenes_info(path)
        with pytest.raises(ValueError, match="index 3"):
            CameraRig.from_nuscenes_info(samples.nuscenes_info_path(), index=3)
        with pytest.raises(FileNotFoundError):
            CameraRig.from_nuscenes_info(tmp_path / "missing.pkl")


class TestRig:
    def test_project_equals_each_camera(self):
        rig = CameraRig([_yaw_camera(0.0), _yaw_camera(60.0, np.array([-0.2, 0.05, 1e-3, 1e-3])), _yaw_camera(180.0)])
        xyz = torch.randn(2, 500, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) * 10
        uv, depth = rig.project(xyz)
        assert uv.shape == (2, 3, 500, 2) and depth.shape == (2, 3, 500)
        for k, camera in enumerate(rig):
            single_uv, single_depth = camera.project(xyz)
            torch.testing.assert_close(uv[:, k], single_uv, rtol=0, atol=1e-9, equal_nan=True)
            torch.testing.assert_close(depth[:, k], single_depth)
            assert torch.equal(rig.visible(uv, depth)[:, k], camera.visible(single_uv, single_depth))

    def test_gradients_reach_every_extrinsic(self):
        cameras = [_yaw_camera(0.0), _yaw_camera(45.0)]
        for camera in cameras:
            camera.lidar_to_camera.requires_grad_(True)
        rig = CameraRig(cameras)
        uv, _ = rig.project(torch.tensor([[10.0, 2.0, 0.5], [8.0, 5.0, -1.0]], dtype=torch.float64))
        uv.sum().backward()
        for camera in cameras:
            assert camera.lidar_to_camera.grad is not None and float(camera.lidar_to_camera.grad.abs().sum()) > 0

    def test_container(self):
        rig = CameraRig([_yaw_camera(0.0), _yaw_camera(90.0)], names=["front", "left"])
        assert len(rig) == 2 and rig.names == ["front", "left"] and [c for c in rig] == [rig[0], rig["left"]]
        assert CameraRig([_yaw_camera(0.0)]).names == ["cam0"]
        with pytest.raises(KeyError, match="back"):
            rig["back"]

    def test_bad_rigs(self):
        with pytest.raises(ValueError, match="at least one"):
            CameraRig([])
        with pytest.raises(ValueError, match="one dtype"):
            CameraRig([_yaw_camera(0.0), _yaw_camera(90.0, dtype=torch.float32)])
        with pytest.raises(ValueError, match="one entry per camera"):
            CameraRig([_yaw_camera(0.0)], names=["a", "b"])
        with pytest.raises(ValueError, match="unique"):
            CameraRig([_yaw_camera(0.0), _yaw_camera(90.0)], names=["a", "a"])
        with pytest.raises(TypeError, match="cameras\\[1\\]"):
            CameraRig([_yaw_camera(0.0), "camera"])

    def test_range_images_of_different_sizes(self, frame):
        rig = CameraRig([frame.calibration.camera((375, 1242))])
        small = RangeProjector(64, 256)(frame.points)
        with pytest.raises(ValueError, match="one size"):
            rig.correspondences([frame.range_image, small])

    def test_kitti_rig_equals_the_calibration(self, frame):
        rig = CameraRig([frame.calibration.camera((375, 1242))])
        result = rig.correspondences(frame.range_image)
        valid = frame.correspondences.valid
        assert int(result.counts[0, 0]) == int(valid.sum())
        assert torch.equal(result.target_xy[0, 0], frame.correspondences.range_xy[valid])
        torch.testing.assert_close(result.source_xy[0, 0], frame.correspondences.image_xy[valid], rtol=0, atol=1e-4)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_rig_on_the_device(nuscenes):
    with pytest.raises(ValueError, match="one device"):
        CameraRig([nuscenes.rig[0], nuscenes.rig[1].to("cuda")])
    rig = nuscenes.rig.to("cuda")
    image = _nuscenes_range_image(nuscenes)
    cpu = nuscenes.rig.correspondences(image)
    cuda = rig.correspondences(image.to("cuda"))
    assert torch.equal(cuda.counts.cpu(), cpu.counts) and torch.equal(cuda.mask.cpu(), cpu.mask)
    torch.testing.assert_close(cuda.source_xy.cpu(), cpu.source_xy)
