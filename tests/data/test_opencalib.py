"""One distorted camera and a ring-column sweep (the bundled OpenCalib frames): correspondences against OpenCV's
projection with the distortion, the error of ignoring the lens, rows from the ring column, bad input."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from fuseseg.data import validate_sample
from fuseseg.data.opencalib import OpenCalibFrame, read_ring_sweep, read_single_camera_sample
from fuseseg_geo import samples


def _calib(folder: Path) -> dict[str, np.ndarray]:
    """calib.txt read independently: K (3, 3), D, T (3, 4)."""
    values = {}
    for line in (folder / "calib.txt").read_text().splitlines():
        key, _, rest = line.partition(":")
        values[key.strip()] = np.array([float(v) for v in rest.split()])
    return {"K": values["K"].reshape(3, 3), "D": values["D"], "T": values["T"].reshape(3, 4)}


@pytest.fixture(scope="module", params=samples.OPENCALIB_FRAMES)
def folder(request) -> Path:
    return samples.opencalib_frame_dir(request.param)


@pytest.fixture(scope="module")
def sample(folder):
    return read_single_camera_sample(OpenCalibFrame.from_folder(folder), range_width=512)


class TestSample:
    def test_is_a_one_camera_sample(self, folder, sample) -> None:
        # validate_sample wants labels on every valid pixel; these frames have none: check with the labels the
        # pixels would get, and that they are all IGNORE_INDEX.
        validate_sample({**sample, "labels": torch.where(sample["mask"], 0, -1)})
        assert tuple(sample["image"].shape) == (3, 1200, 1920)
        assert tuple(sample["range_image"].shape) == (5, 64, 512)
        assert sample["name"] == folder.name
        assert bool((sample["point_labels"] == -1).all())  # no labels in these frames
        assert int(sample["corr_mask"].sum()) > 5000

    def test_correspondences_equal_opencv_with_the_distortion(self, folder, sample) -> None:
        calib = _calib(folder)
        used = sample["corr_mask"]
        cols, rows = sample["corr_range_xy"][used].floor().long().unbind(-1)
        xyz = sample["range_image"][:3, rows, cols].T.double().numpy()
        rvec, _ = cv2.Rodrigues(calib["T"][:, :3])
        uv, _ = cv2.projectPoints(xyz, rvec, calib["T"][:, 3], calib["K"], calib["D"])
        error = np.abs(sample["corr_image_xy"][used].double().numpy() - (uv[:, 0] + 0.5))
        assert float(error.max()) < 0.01
        depth = xyz @ calib["T"][2, :3] + calib["T"][2, 3]
        np.testing.assert_allclose(sample["corr_depth"][used].numpy(), depth, rtol=1e-5)

    def test_ignoring_the_distortion_moves_the_points_by_pixels(self, folder, sample) -> None:
        frame = OpenCalibFrame.from_folder(folder)
        pinhole = read_single_camera_sample(frame, range_width=512, camera=frame.camera().pinhole())
        # The same range pixels, paired with undistorted positions: compare where both cameras see the pixel.
        distorted = dict(zip(map(tuple, sample["corr_range_xy"].tolist()), sample["corr_image_xy"].tolist()))
        ignored = zip(map(tuple, pinhole["corr_range_xy"].tolist()), pinhole["corr_image_xy"].tolist())
        pairs = [(q, distorted[p]) for p, q in ignored if p in distorted]
        shift = np.asarray([np.hypot(a[0] - b[0], a[1] - b[1]) for a, b in pairs])
        assert shift.size > 5000
        assert np.median(shift) > 2.0 and shift.max() > 10.0  # k1 = -0.12: tens of pixels at the image's edge

    def test_rows_follow_the_ring_column(self, folder, sample) -> None:
        """The sensor's table fitted to the ring column puts the top beam in row 0: row elevations fall."""
        points, ring = read_ring_sweep(folder / "calib.pcd")
        mask, index = sample["mask"], sample["index"]
        xyz = sample["range_image"][:3]
        elevation = torch.atan2(xyz[2], xyz[:2].norm(dim=0)).rad2deg()
        medians = torch.stack([elevation[r][mask[r]].median() for r in range(64) if mask[r].any()])
        assert bool((medians[1:] < medians[:-1]).all())
        # Each row holds one ring: rows and rings are in one-to-one correspondence.
        rings_per_row = [ring[index[r][mask[r]]].unique().numel() for r in range(64) if mask[r].any()]
        assert max(rings_per_row) == 1
        assert points.shape[0] == sample["points"].shape[0]

    def test_image_scale(self, folder, sample) -> None:
        small = read_single_camera_sample(OpenCalibFrame.from_folder(folder), range_width=512, image_scale=0.5)
        assert tuple(small["image"].shape) == (3, 600, 960)
        assert float(small["focal_px"]) == pytest.approx(0.5 * float(sample["focal_px"]), rel=1e-6)
        n = min(200, int(small["corr_mask"].sum()))
        assert torch.equal(small["corr_range_xy"][:n], sample["corr_range_xy"][:n])
        torch.testing.assert_close(small["corr_image_xy"][:n], 0.5 * sample["corr_image_xy"][:n], rtol=1e-5, atol=1e-3)


class TestBadInput:
    def test_missing_files_are_named(self, tmp_path: Path) -> None:
        (tmp_path / "calib.pcd").write_bytes(b"")
        with pytest.raises(FileNotFoundError, match=r"calib.txt.*calib.jpg"):
            OpenCalibFrame.from_folder(tmp_path)

    def test_a_sweep_without_ring_column(self, tmp_path: Path) -> None:
        kitti = samples.kitti_object_root() / "training" / "velodyne" / "000000.bin"
        with pytest.raises(ValueError, match="no ring column"):
            read_ring_sweep(kitti)

    def test_ring_outside_the_sensor(self, tmp_path: Path) -> None:
        """A 16-beam table for a 64-ring sweep: an error naming the file, not a wrong image."""
        source = samples.opencalib_frame_dir("1")
        for name in ("calib.pcd", "calib.jpg", "calib.txt"):
            shutil.copy(source / name, tmp_path / name)
        with pytest.raises(ValueError, match="calib.pcd"):
            read_single_camera_sample(OpenCalibFrame.from_folder(tmp_path), sensor="vlp16")


@pytest.mark.parametrize("module", ["fuseseg.data.nuscenes", "fuseseg.data.opencalib", "fuseseg.data.rig_sample"])
def test_docstring_examples(module: str) -> None:
    import doctest
    import importlib

    failed, attempted = doctest.testmod(importlib.import_module(module), optionflags=doctest.ELLIPSIS)
    assert attempted > 0 and failed == 0
