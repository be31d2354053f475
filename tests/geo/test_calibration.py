import numpy as np
import pytest
import torch

from fuseseg_geo import LidarCameraCalibration, RangeImage, RangeProjector, beam_ids_from_scan_order, samples

CORRESPONDENCES = {"000000": 19300, "000001": 17300}  # paper: 19.3k / 17.3k pixels project into the image
CALIB = samples.kitti_object_root() / "training" / "calib"


def _kitti_object_matrices(name: str) -> dict[str, np.ndarray]:
    rows = dict(line.split(":", 1) for line in (CALIB / f"{name}.txt").read_text().splitlines() if line.strip())
    return {k.strip(): np.array(v.split(), dtype=np.float64) for k, v in rows.items()}


def write_raw_calibration(name: str, folder) -> tuple:
    """The object calibration of ``name`` written in KITTI raw's two-file format."""
    m = _kitti_object_matrices(name)
    fmt = lambda a: " ".join(f"{v:.12e}" for v in a)  # noqa: E731
    cam = folder / "calib_cam_to_cam.txt"
    cam.write_text(
        "calib_time: 09-Jan-2012 13:57:47\ncorner_dist: 9.950000e-02\nS_rect_02: 1.242000e+03 3.750000e+02\n"
        f"R_rect_00: {fmt(m['R0_rect'])}\nP_rect_00: {fmt(m['P0'])}\nP_rect_02: {fmt(m['P2'])}\n"
    )
    velo = folder / "calib_velo_to_cam.txt"
    tr = m["Tr_velo_to_cam"].reshape(3, 4)
    velo.write_text(f"calib_time: 15-Mar-2012 11:37:16\nR: {fmt(tr[:, :3].ravel())}\nT: {fmt(tr[:, 3])}\n")
    return cam, velo


class TestProjection:
    def test_projection_is_p2_r0_tr(self, frame):
        m = _kitti_object_matrices(frame.name)
        r0 = np.eye(4)
        r0[:3, :3] = m["R0_rect"].reshape(3, 3)
        tr = np.eye(4)
        tr[:3] = m["Tr_velo_to_cam"].reshape(3, 4)
        expected = m["P2"].reshape(3, 4) @ r0 @ tr
        np.testing.assert_allclose(frame.calibration.projection.numpy(), expected, rtol=1e-12)

    def test_project_by_hand(self, frame):
        xyz = frame.points[:100, :3].astype(np.float64)
        uv, depth = frame.calibration.project(xyz)
        homo = np.concatenate([xyz, np.ones((100, 1))], 1) @ frame.calibration.projection.numpy().T
        np.testing.assert_allclose(uv.numpy(), homo[:, :2] / homo[:, 2:], rtol=1e-10)
        np.testing.assert_allclose(depth.numpy(), homo[:, 2], rtol=1e-10)
        batched_uv, _ = frame.calibration.project(torch.from_numpy(xyz).float()[None].expand(2, -1, -1))
        assert batched_uv.shape == (2, 100, 2) and batched_uv.dtype == torch.float32

    def test_pedestrian_box_centre_lands_in_its_2d_box(self):
        # label_2 of 000000: Pedestrian, 2D box (712.40, 143.00, 810.73, 307.92), h = 1.89, centre (1.84, 1.47, 8.41)
        calibration = LidarCameraCalibration.from_kitti_object(CALIB / "000000.txt")
        centre_rect = np.array([1.84, 1.47 - 1.89 / 2, 8.41, 1.0])
        centre_lidar = np.linalg.solve(calibration.lidar_to_rect.numpy(), centre_rect)[:3]
        ((u, v),) = calibration.project(centre_lidar[None])[0].numpy()
        assert 712.4 < u < 810.73 and 143.0 < v < 307.92

    def test_correspondence_counts_as_facts(self, frame):
        valid = int(frame.correspondences.valid.sum())
        assert valid == pytest.approx(CORRESPONDENCES[frame.name], rel=0.01)

    def test_correspondences_are_consistent(self, frame):
        corr = frame.correspondences
        image = frame.range_image
        assert corr.range_xy.shape == (int(image.mask.sum()), 2) and corr.range_xy.dtype == torch.float32
        rows, cols = torch.nonzero(image.mask, as_tuple=True)
        torch.testing.assert_close(corr.range_xy, torch.stack([cols, rows], 1).float() + 0.5)
        xyz = image.data[:3, rows, cols].T.double()
        uv, depth = frame.calibration.project(xyz)
        torch.testing.assert_close(corr.image_xy[corr.valid], (uv[corr.valid] + 0.5).float())
        inside = (depth > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] < 1241.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < 374.5)
        assert (corr.valid == inside).all()

    def test_hflip_correspondences_equal_those_of_the_flipped_data(self, frame):
        image = frame.range_image
        flipped_data = image.data.flip(-1) * torch.tensor([1.0, -1.0, 1.0, 1.0, 1.0])[:, None, None]
        flipped_image = RangeImage(flipped_data, image.mask.flip(-1), image.index.flip(-1), image.pixel)
        flipped = frame.calibration.hflip(1242).correspondences(flipped_image, (375, 1242))
        original = frame.correspondences
        # mirror the original correspondences and compare them, keyed by range pixel, with the flipped pair's
        mirrored_range = torch.stack([512 - original.range_xy[:, 0], original.range_xy[:, 1]], 1)
        mirrored_image = torch.stack([1242 - original.image_xy[:, 0], original.image_xy[:, 1]], 1)
        key = lambda xy: (xy[:, 1] * 1000 + xy[:, 0]).argsort()  # noqa: E731
        a, b = key(mirrored_range), key(flipped.range_xy)
        torch.testing.assert_close(mirrored_range[a], flipped.range_xy[b])
        assert (original.valid[a] == flipped.valid[b]).all()
        v = original.valid[a]
        torch.testing.assert_close(mirrored_image[a][v], flipped.image_xy[b][v], atol=1e-3, rtol=0)

    def test_mirrored_sweep_reprojects_to_the_mirrored_image(self, frame):
        # mirrored points sweep the other way round: their beam ids come from the original order
        mirrored = frame.points * np.array([1, -1, 1, 1], dtype=np.float32)
        image = RangeProjector()(mirrored, beam_ids=beam_ids_from_scan_order(frame.points))
        differ = image.mask != frame.range_image.mask.flip(-1)
        # only points within float round-off of a column edge (or the +-45 deg limits) may change column
        assert int(differ.sum()) <= 10


class TestFiles:
    def test_raw_equals_object(self, tmp_path):
        cam, velo = write_raw_calibration("000000", tmp_path)
        raw = LidarCameraCalibration.from_kitti_raw(cam, velo, camera=2)
        obj = LidarCameraCalibration.from_kitti_object(CALIB / "000000.txt")
        torch.testing.assert_close(raw.projection, obj.projection, rtol=1e-10, atol=1e-10)
        assert raw.image_size == (375, 1242) and obj.image_size is None

    def test_missing_file(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="nope.txt"):
            LidarCameraCalibration.from_kitti_object(tmp_path / "nope.txt")

    @pytest.mark.parametrize(
        ("text", "match"),
        [
            ("P2: 1 2 3\nR0_rect: 1 0 0 0 1 0 0 0 1\nTr_velo_to_cam: " + "0 " * 12, "'P2' must hold 12"),
            ("R0_rect: 1 0 0 0 1 0 0 0 1\nTr_velo_to_cam: " + "0 " * 12, "missing entry 'P2'"),
            ("P2: " + "1 " * 11 + "x\n", "not numbers"),
            ("this is not a calibration file\n", "expected 'key: values'"),
            ("P2: " + "1 " * 12 + "\nP2: " + "2 " * 12 + "\n", r"calib[.]txt:2: key 'P2' appears again \(first on"),
        ],
    )
    def test_malformed(self, tmp_path, text, match):
        path = tmp_path / "calib.txt"
        path.write_text(text)
        with pytest.raises(ValueError, match=match):
            LidarCameraCalibration.from_kitti_object(path)

    def test_truncated_real_file(self, tmp_path):
        path = tmp_path / "000000.txt"
        path.write_text((CALIB / "000000.txt").read_text()[:400])
        with pytest.raises(ValueError, match=str(path.name)):
            LidarCameraCalibration.from_kitti_object(path)

    def test_matrix_checks(self):
        with pytest.raises(ValueError, match="p_rect"):
            LidarCameraCalibration(np.eye(3), np.eye(3), np.zeros((3, 4)))
        with pytest.raises(ValueError, match="non-finite"):
            LidarCameraCalibration(np.full((3, 4), np.nan), np.eye(3), np.zeros((3, 4)))

    def test_bad_image_size(self, frame):
        with pytest.raises(ValueError, match="image_size"):
            frame.calibration.correspondences(frame.range_image, (375,))


def test_an_image_passed_as_calibration(tmp_path):
    import cv2

    path = tmp_path / "000000.png"
    cv2.imwrite(str(path), np.full((16, 16, 3), 255, np.uint8))
    with pytest.raises(ValueError, match=r"000000.png: not a text calibration file"):
        LidarCameraCalibration.from_kitti_object(path)


def test_the_calibration_makes_a_camera(frame):
    camera = frame.calibration.camera((375, 1242))
    # P2 = K [I | t]: the camera's intrinsics are P2's left 3 x 3, its extrinsic adds the baseline t
    torch.testing.assert_close(camera.intrinsics, frame.calibration.p_rect[:, :3])
    np.testing.assert_allclose(
        (camera.intrinsics @ camera.lidar_to_camera[:3]).numpy(),
        frame.calibration.projection.numpy(),
        rtol=1e-10,
        atol=1e-8,
    )


def test_a_non_finite_calibration_entry_names_the_file_and_key(tmp_path) -> None:
    from pathlib import Path

    source = Path(samples.kitti_object_root()) / "training" / "calib" / "000000.txt"
    lines = source.read_text().splitlines()
    lines = [("P2: nan" + line[line.index(" ", 4) :]) if line.startswith("P2:") else line for line in lines]
    broken = tmp_path / "nan_p2.txt"
    broken.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"nan_p2\.txt: entry 'P2' holds non-finite values"):
        LidarCameraCalibration.from_kitti_object(broken)
