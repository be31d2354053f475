"""KittiRawDataset on a raw-layout tree built from the bundled object frames: same labels as the object loader."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from fuseseg.data import KittiObjectDataset, KittiRawDataset
from fuseseg.data.boxes import Boxes3D, read_kitti_labels
from fuseseg.data.sample import validate_sample
from fuseseg.data.tracklets import Tracklet, write_tracklets
from fuseseg_geo import LidarCameraCalibration

# object frame -> raw name (date, drive, frame); 000001's calibration is the 2011_09_26 one.
RAW_NAMES = {"000000": "2011_09_28_0002_0000000005", "000001": "2011_09_26_0001_0000000010"}


def _fmt(values) -> str:
    return " ".join(f"{v:.17g}" for v in np.asarray(values, dtype=np.float64).ravel())


def _euler_zyx(rotation: torch.Tensor) -> tuple[float, float, float]:
    """(rx, ry, rz) with rotation = Rz(rz) @ Ry(ry) @ Rx(rx)."""
    r = rotation.tolist()
    return math.atan2(r[2][1], r[2][2]), -math.asin(r[2][0]), math.atan2(r[1][0], r[0][0])


def build_raw_tree(root: Path, kitti_root: Path, image_size_override: tuple[int, int] | None = None) -> None:
    """Write the bundled object frames in KITTI raw's layout, calibration and tracklet formats."""
    training = kitti_root / "training"
    for obj, name in RAW_NAMES.items():
        date, drive, frame = name[:10], name[11:15], name[16:]
        date_dir = root / date
        drive_dir = date_dir / f"{date}_drive_{drive}_sync"
        (drive_dir / "velodyne_points" / "data").mkdir(parents=True)
        (drive_dir / "image_02" / "data").mkdir(parents=True)
        shutil.copy(training / "velodyne" / f"{obj}.bin", drive_dir / "velodyne_points" / "data" / f"{frame}.bin")
        shutil.copy(training / "image_2" / f"{obj}.png", drive_dir / "image_02" / "data" / f"{frame}.png")

        calib = LidarCameraCalibration.from_kitti_object(training / "calib" / f"{obj}.txt")
        height, width = cv2.imread(str(training / "image_2" / f"{obj}.png")).shape[:2]
        if image_size_override is not None:
            height, width = image_size_override
        (date_dir / "calib_cam_to_cam.txt").write_text(
            "calib_time: 09-Jan-2012 13:57:47\n"
            "corner_dist: 9.950000e-02\n"
            "S_02: 1.392000e+03 5.120000e+02\n"
            f"R_rect_00: {_fmt(calib.r_rect)}\n"
            f"P_rect_00: {_fmt(calib.p_rect)}\n"
            f"S_rect_02: {width:.6e} {height:.6e}\n"
            f"R_rect_02: {_fmt(torch.eye(3))}\n"
            f"P_rect_02: {_fmt(calib.p_rect)}\n"
        )
        (date_dir / "calib_velo_to_cam.txt").write_text(
            "calib_time: 15-Mar-2012 11:37:16\n"
            f"R: {_fmt(calib.velo_to_cam[:, :3])}\n"
            f"T: {_fmt(calib.velo_to_cam[:, 3])}\n"
            "delta_f: 0.000000e+00 0.000000e+00\n"
            "delta_c: 0.000000e+00 0.000000e+00\n"
        )

        # One tracklet per label_2 box, holding the box at this frame between two decoy poses 5 m off.
        labels = [lab for lab in read_kitti_labels(training / "label_2" / f"{obj}.txt") if lab.has_box]
        boxes = Boxes3D.from_camera_labels(labels, calib.lidar_to_rect)
        index = int(frame)
        tracklets = []
        for k, lab in enumerate(labels):
            pose = torch.tensor([*boxes.center[k].tolist(), *_euler_zyx(boxes.rotation[k])], dtype=torch.float64)
            decoy = pose + torch.tensor([5.0, 5.0, 0, 0, 0, 0], dtype=torch.float64)
            tracklets.append(Tracklet(lab.type, lab.dimensions, index - 2, torch.stack([decoy, decoy, pose, decoy])))
        # A car track over the pedestrian that ends just before this frame: must label nothing here.
        if labels:
            early = torch.tensor([[*boxes.center[0].tolist(), 0, 0, 0]] * 3, dtype=torch.float64)
            tracklets.append(Tracklet("Car", (2.0, 2.0, 2.0), index - 3, early))
        write_tracklets(drive_dir / "tracklet_labels.xml", tracklets)


@pytest.fixture(scope="module")
def raw_root(tmp_path_factory: pytest.TempPathFactory, kitti_root: Path) -> Path:
    root = tmp_path_factory.mktemp("kitti_raw")
    build_raw_tree(root, kitti_root)
    return root


class TestRawMatchesObject:
    def test_same_samples_as_the_object_loader(self, raw_root: Path, kitti_root: Path) -> None:
        raw = KittiRawDataset(raw_root, list(RAW_NAMES.values()))
        obj = KittiObjectDataset(kitti_root, list(RAW_NAMES))
        assert raw.names == list(RAW_NAMES.values())
        for i in range(2):
            a, b = raw[i], obj[i]
            validate_sample(a)
            assert a["name"] == RAW_NAMES[b["name"]]
            assert torch.equal(a["point_labels"], b["point_labels"])
            assert torch.equal(a["labels"], b["labels"])
            for key in ("range_image", "mask", "index", "image", "corr_range_xy", "points", "point_pixel"):
                assert torch.equal(a[key], b[key]), key
            assert torch.allclose(a["corr_image_xy"], b["corr_image_xy"], atol=1e-4)
            assert torch.allclose(a["calibration"], b["calibration"], rtol=1e-12, atol=1e-9)
        assert int((raw[0]["point_labels"] == 2).sum()) > 250  # the pedestrian is there, the decoys are not

    def test_split_selection(self, raw_root: Path) -> None:
        with pytest.raises(FileNotFoundError, match=r"of 8057 KITTI raw frames lack files.*skip_missing"):
            KittiRawDataset(raw_root, split="train")
        with pytest.warns(UserWarning, match="8056 of 8057"):
            data = KittiRawDataset(raw_root, split="train", skip_missing=True)
        assert data.names == ["2011_09_26_0001_0000000010"]
        with pytest.raises(FileNotFoundError, match="No frame is left"):
            KittiRawDataset(raw_root, split="val", skip_missing=True)

    def test_split_file(self, raw_root: Path, tmp_path: Path) -> None:
        split = tmp_path / "mine.txt"
        split.write_text("2011_09_26_0001_0000000010\n\n2011_09_28_0002_0000000005\n")
        assert len(KittiRawDataset(raw_root, split=split)) == 2
        split.write_text("2011_09_26_0001_0000000010\n2011_09_26_1_10\n")
        with pytest.raises(ValueError, match=r"mine\.txt, line 2: malformed KITTI raw frame name"):
            KittiRawDataset(raw_root, split=split)


class TestBadInput:
    def test_arguments(self, raw_root: Path) -> None:
        with pytest.raises(ValueError, match="exactly one of names"):
            KittiRawDataset(raw_root)
        with pytest.raises(ValueError, match="exactly one of names"):
            KittiRawDataset(raw_root, ["2011_09_26_0001_0000000010"], split="train")
        with pytest.raises(ValueError, match="malformed"):
            KittiRawDataset(raw_root, ["2011_09_26_drive_0001_0000000010"])
        with pytest.raises(ValueError, match="camera"):
            KittiRawDataset(raw_root, ["2011_09_26_0001_0000000010"], camera=0)
        with pytest.raises(FileNotFoundError, match="raw root"):
            KittiRawDataset(raw_root / "absent", ["2011_09_26_0001_0000000010"])

    def test_missing_files_are_named(self, raw_root: Path) -> None:
        with pytest.raises(FileNotFoundError, match=r"0000000011\.bin.*0000000011\.png"):
            KittiRawDataset(raw_root, ["2011_09_26_0001_0000000011"])

    def test_missing_tracklets_and_calibration(self, tmp_path: Path, kitti_root: Path) -> None:
        build_raw_tree(tmp_path, kitti_root)
        (tmp_path / "2011_09_26" / "2011_09_26_drive_0001_sync" / "tracklet_labels.xml").unlink()
        (tmp_path / "2011_09_28" / "calib_velo_to_cam.txt").unlink()
        with pytest.raises(FileNotFoundError, match="2 of 2 KITTI raw frames lack files") as error:
            KittiRawDataset(tmp_path, list(RAW_NAMES.values()))
        assert "drive_0001_sync/tracklet_labels.xml" in str(error.value)
        assert "2011_09_28/calib_velo_to_cam.txt" in str(error.value)

    def test_image_size_must_match_s_rect(self, tmp_path: Path, kitti_root: Path) -> None:
        build_raw_tree(tmp_path, kitti_root, image_size_override=(375, 1242))
        data = KittiRawDataset(tmp_path, list(RAW_NAMES.values()))
        assert data[1]["image"].shape == (3, 375, 1242)  # frame 000001 is 1242 x 375
        with pytest.raises(ValueError, match=r"0000000005\.png: image is 370 x 1224 .* calibration states 375 x 1242"):
            data[0]

    def test_unknown_tracklet_type(self, tmp_path: Path, kitti_root: Path) -> None:
        build_raw_tree(tmp_path, kitti_root)
        path = tmp_path / "2011_09_26" / "2011_09_26_drive_0001_sync" / "tracklet_labels.xml"
        path.write_text(path.read_text().replace("<objectType>Cyclist</objectType>", "<objectType>Bus</objectType>"))
        with pytest.raises(ValueError, match=r"\['Bus'\] in .*tracklet_labels\.xml"):
            KittiRawDataset(tmp_path, ["2011_09_26_0001_0000000010"])[0]


class TestBadFiles:
    def test_an_image_passed_as_calibration_names_the_path(self, tmp_path: Path, kitti_root: Path) -> None:
        build_raw_tree(tmp_path, kitti_root)
        calib = tmp_path / "2011_09_26" / "calib_cam_to_cam.txt"
        shutil.copy(kitti_root / "training" / "image_2" / "000001.png", calib)
        with pytest.raises(ValueError, match=r"2011_09_26.calib_cam_to_cam\.txt"):
            KittiRawDataset(tmp_path, ["2011_09_26_0001_0000000010"])[0]

    def test_a_sweep_not_in_scan_order_names_its_file(self, tmp_path: Path, kitti_root: Path) -> None:
        build_raw_tree(tmp_path, kitti_root)
        path = tmp_path / "2011_09_26" / "2011_09_26_drive_0001_sync" / "velodyne_points" / "data" / "0000000010.bin"
        points = np.fromfile(path, dtype=np.float32).reshape(-1, 4)
        np.random.default_rng(0).permutation(points).tofile(path)
        with pytest.raises(ValueError, match=r"0000000010\.bin: points do not look like a sweep in scan order"):
            KittiRawDataset(tmp_path, ["2011_09_26_0001_0000000010"])[0]

    def test_a_tracklet_with_a_bad_size_names_the_file(self, tmp_path: Path, kitti_root: Path) -> None:
        build_raw_tree(tmp_path, kitti_root)
        path = tmp_path / "2011_09_26" / "2011_09_26_drive_0001_sync" / "tracklet_labels.xml"
        text = path.read_text()
        start = text.index("<h>") + 3
        path.write_text(text[:start] + "nan" + text[text.index("</h>") :])
        with pytest.raises(ValueError, match=r"tracklet_labels\.xml, tracklet 0: box size"):
            KittiRawDataset(tmp_path, ["2011_09_26_0001_0000000010"])[0]
